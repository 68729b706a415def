"""The controller protocol every controller (classical, MPC, learned) implements (docs/extending.md: a new controller).

A controller is batched over B envs. `reset(reference_params, env_ids)` (re)initialises it with the
**reference** model it is built on (possibly perturbed by model uncertainty, never the true vehicle) for all
envs or a subset; `__call__(obs, ref)` maps what the sensors give and the trajectory's flat outputs at this
instant to a `Command` at the level the controller declares in `output_level`. The harness turns a
thrust/moment command into rotor speeds with `diffquad.control.allocation` using the same reference model.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from torch import Tensor

from diffquad.core.params import QuadParams
from diffquad.core.state import QuadState

#: output levels a controller may declare
ROTOR_SPEEDS = "rotor_speeds"
THRUST_MOMENTS = "thrust_moments"
OUTPUT_LEVELS = (ROTOR_SPEEDS, THRUST_MOMENTS)


@dataclass
class Observation:
    """What the sensors give at one control instant (undelayed).

    state: the true `QuadState` [B] (pos/vel world, quat body→world, body rates, rotor speeds);
    specific_force [B,3] m/s² body axes (accelerometer at the body-frame origin, Rᵀ(a − g));
    rotor_speeds [B,4] rad/s measured rotor speeds; t [B] s time since each env's reset.
    """

    state: QuadState
    specific_force: Tensor
    rotor_speeds: Tensor
    t: Tensor


@dataclass
class Command:
    """A controller's output. At `THRUST_MOMENTS` level: thrust [B] N (collective, along body z) and
    moments [B,3] N m (body axes, about the COM). At `ROTOR_SPEEDS` level: rotor_speeds [B,4] rad/s."""

    thrust: Tensor | None = None
    moments: Tensor | None = None
    rotor_speeds: Tensor | None = None


def in_dtype(state: QuadState, ref, dtype) -> tuple[QuadState, object]:
    """The state and the reference flat outputs (a `FlatRef`) in `dtype` (the same objects where they already
    are), for a controller whose network or filters run in one precision whatever the simulator's."""
    if state.pos.dtype != dtype:
        state = QuadState.unchecked(*(t.to(dtype) for t in state.as_tuple()))
    if ref.pos.dtype != dtype:
        ref = ref.map(lambda t: t.to(dtype))
    return state, ref


@runtime_checkable
class Controller(Protocol):
    """Batched controller. Attributes: `name` (registry name), `output_level` (one of OUTPUT_LEVELS),
    `dt` (control period, s). Constructor: `(gains=None, dt=0.01, device="cpu", dtype=torch.float32,
    **options)`.

    What the class declares about itself (all optional; `diffquad.control.registry.info` reads them):
    `gains_class` (its `diffquad.control.gains.Gains` subclass); `gain_sets` (set name → gains mapping, e.g.
    {"paper": {...}}; "default" is always the class defaults); `option_sets` (set name → constructor keyword
    arguments; a setting names the set it flies, e.g. "paper"); `tuned_gains` (the gains tuned by default) and
    `gain_transforms` (gain → transform of `diffquad.optim.params` where log space is wrong, e.g.
    `Logit(0, 1)`); `differentiable` (default True; False: gradient-free tuning only); `accepts_workers`,
    `accepts_checkpoint` (it takes `workers=` / `checkpoint=`); `registry_order` (place in `--controller
    all`)."""

    name: str
    output_level: str
    dt: float

    def reset(self, reference_params: QuadParams, env_ids: Tensor | None = None) -> None: ...

    def __call__(self, obs: Observation, ref) -> Command: ...
