"""Fixed-step RK4 integration of the dynamics, the functional `step` and `rollout`.

The rotor speeds are part of the RK4 state. The rotor command is clipped to [ω_min, ω_max] and held over the
control period; the motor state itself is not clipped (as RotorPy does). The quaternion is renormalised
after every RK4 substep. Everything is differentiable and free of host syncs and in-place writes.

`step` and `rollout` derive a parameter set's `VehicleModel` (and read its motor time constant for the
default substeps) once and reuse it on later calls with the same `QuadParams` object, as `QuadSim` does,
unless a parameter requires grad (then every call derives it afresh, so gradients reach the parameters) or
was changed in place; absent wind / force / torque are broadcast views of one cached zero. `compile=True`
runs each RK4 substep through the simulator's compiled path (`diffquad.core.sim.compiled_or_eager`: one
`torch.compile` graph per substep, reused by every substep and call of the same shapes, eager where
compiling fails), with autograd; `compile="components"` runs them through the substep rewritten on per-env
components (`diffquad.core.fuse.compiled`), with autograd.
"""

from __future__ import annotations

import math
import weakref

import torch
from torch import Tensor

from diffquad.core.dynamics import ALL_TERMS, Terms, VehicleModel, rhs, vehicle_model
from diffquad.core.params import FIELD_SHAPES, QuadParams
from diffquad.core.rotation import _const
from diffquad.core.state import QuadState


def default_substeps(params: QuadParams, dt: float) -> int:
    """Smallest number of RK4 substeps with substep h ≤ min τ_m / 2 (the stiffest mode is the motor lag).

    With h = τ_m, RK4 gets e^{−1} of a motor transient 2 % wrong, and saturating commands (large steps)
    then move closed-loop RMSE by > 1 %; h = τ_m/2 stays within 0.2 % of a 4× finer step
    (tests/test_substeps.py). For the paper's vehicle at 100 Hz this is 2 (h = 5 ms).
    Reads a value: call at set-up only.
    """
    return substeps_for(float(params.tau_motor.min()), dt)


def substeps_for(tau: float, dt: float) -> int:
    """`default_substeps` of a vehicle whose smallest motor time constant is `tau` (s)."""
    return max(1, math.ceil(2 * dt / tau * (1 - 1e-6)))  # tolerance: τ = 0.01 is 0.0099999998 in float32


def clip_command(m: VehicleModel, command: Tensor) -> Tensor:
    """Rotor speed command clipped to the vehicle's [ω_min, ω_max] (rad/s)."""
    return torch.minimum(torch.maximum(command, m.omega_min), m.omega_max)


def rk4_substep(
    m: VehicleModel,
    x: Tensor,
    cmd: Tensor,
    h: float,
    wind: Tensor,
    force: Tensor,
    torque: Tensor,
    terms: Terms = ALL_TERMS,
) -> Tensor:
    """One classical RK4 step of length h (s) of the flat state [B,17], then quaternion renormalisation."""
    k1 = rhs(m, x, cmd, wind, force, torque, terms)
    k2 = rhs(m, x + (0.5 * h) * k1, cmd, wind, force, torque, terms)
    k3 = rhs(m, x + (0.5 * h) * k2, cmd, wind, force, torque, terms)
    k4 = rhs(m, x + h * k3, cmd, wind, force, torque, terms)
    x = x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
    q = x[:, 6:10]
    return torch.cat((x[:, :6], q / torch.linalg.vector_norm(q, dim=-1, keepdim=True), x[:, 10:]), -1)


def advance(
    m: VehicleModel,
    x: Tensor,
    command: Tensor,
    dt: float,
    substeps: int,
    wind: Tensor,
    force: Tensor,
    torque: Tensor,
    terms: Terms = ALL_TERMS,
) -> Tensor:
    """Advance a flat state [B,17] by one control period dt with `substeps` RK4 substeps (the hot path)."""
    cmd = clip_command(m, command)
    h = dt / substeps
    for _ in range(substeps):
        x = rk4_substep(m, x, cmd, h, wind, force, torque, terms)
    return x


def clipped_substep(m: VehicleModel, x: Tensor, command: Tensor, h: float, wind: Tensor, force: Tensor,
                    torque: Tensor, terms: Terms) -> Tensor:
    """One RK4 substep with the command clipped: the unit `advance_compiled` compiles."""
    return rk4_substep(m, x, clip_command(m, command), h, wind, force, torque, terms)


_FAST: list = []  # the compiled `clipped_substep` of this process, made on first use


def advance_compiled(m: VehicleModel, x: Tensor, command: Tensor, dt: float, substeps: int, wind: Tensor,
                     force: Tensor, torque: Tensor, terms: Terms = ALL_TERMS) -> Tensor:
    """`advance` with every substep through one compiled graph (`diffquad.core.sim.compiled_or_eager`: the
    first call of a shape, term set and grad mode compiles, 10–80 s on a CPU; eager where compiling fails).
    The same period to float32 round-off; differentiable."""
    if not _FAST:
        from diffquad.core.sim import compiled_or_eager  # sim imports this module: resolved at first use

        _FAST.append(compiled_or_eager(clipped_substep))
    h = dt / substeps
    for _ in range(substeps):
        x = _FAST[0](m, x, command, h, wind, force, torque, terms)
    return x


_COMPONENTS: list = []  # the `clipped_substep` of this process compiled on per-env components


def advance_components(m: VehicleModel, x: Tensor, command: Tensor, dt: float, substeps: int, wind: Tensor,
                       force: Tensor, torque: Tensor, terms: Terms = ALL_TERMS) -> Tensor:
    """`advance` with every substep through one graph compiled on per-env components
    (`diffquad.core.fuse.compiled`: one fused loop along the batch; batches of 64 envs or fewer take
    `advance_compiled`'s graph), the state taken batch-major and returned so, the vehicle model taken
    batch-major (a copy, kept while the same model comes back: `fuse.compiled.model_arranger`). The same period to float32
    round-off; differentiable (AOT autograd of the rewritten graph)."""
    if not _COMPONENTS:
        from diffquad.core.fuse.compiled import components_compiled, model_arranger

        if not _FAST:
            from diffquad.core.sim import compiled_or_eager

            _FAST.append(compiled_or_eager(clipped_substep))
        _COMPONENTS.append(components_compiled(clipped_substep, small=_FAST[0]))
        _COMPONENTS.append(model_arranger())
    from diffquad.core.fuse.compiled import batch_major

    x, m = batch_major(x), _COMPONENTS[1](m)
    h = dt / substeps
    for _ in range(substeps):
        x = _COMPONENTS[0](m, x, command, h, wind, force, torque, terms)
    return x


#: `step` / `rollout`'s `compile`: what advances a period
_ADVANCE = {False: advance, True: advance_compiled, "components": advance_components}


def _advance_of(compile) -> object:
    adv = _ADVANCE.get(compile) if isinstance(compile, (bool, str)) else None
    if adv is None:
        raise ValueError(f"compile must be one of False, True, 'components', got {compile!r}")
    return adv


# QuadParams → (key, vehicle model, min τ_m or None): what `step` / `rollout` derive once per parameter set
_PREPARED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def prepared(params: QuadParams, need_tau: bool) -> tuple[VehicleModel, float | None]:
    """The vehicle model of `params` and (if `need_tau`) its smallest motor time constant (s), reused from an
    earlier call on the same object while no field requires grad, none was written in place (version
    counters) and the inference mode is the same; else derived afresh (and kept where it can be)."""
    fields = [getattr(params, f) for f in FIELD_SHAPES]
    if any(t.requires_grad or t.is_inference() for t in fields):
        return vehicle_model(params), float(params.tau_motor.min()) if need_tau else None
    key = (tuple(t._version for t in fields), torch.is_inference_mode_enabled())
    hit = _PREPARED.get(params)
    if hit is None or hit[0] != key:
        hit = (key, vehicle_model(params), None)
    if need_tau and hit[2] is None:
        hit = (key, hit[1], float(params.tau_motor.min()))
    _PREPARED[params] = hit
    return hit[1], hit[2]


def _zeros3(state: QuadState, v: Tensor | None, name: str) -> Tensor:
    if v is None:  # a broadcast view of a cached zero (no allocation); one per input, so no two alias
        return _const(name, (0.0, 0.0, 0.0), state.pos).expand_as(state.pos)
    return v.to(dtype=state.dtype, device=state.device).expand_as(state.pos)


def step(
    params: QuadParams,
    state: QuadState,
    command: Tensor,
    dt: float,
    substeps: int | None = None,
    wind: Tensor | None = None,
    force: Tensor | None = None,
    torque: Tensor | None = None,
    terms: Terms = ALL_TERMS,
    compile: bool | str = False,
) -> QuadState:
    """Advance every env by one control period.

    params: the true vehicle; state: `QuadState` [B]; command [B,4] rotor speeds (rad/s, clipped and held);
    dt (s): control period; substeps: RK4 substeps per period (None: `default_substeps`, read once per
    parameter set, module docstring); wind [B,3] m/s world, force [B,3] N world (at the COM), torque [B,3]
    N m body — each held over the period, zero when None. `terms` may drop groups of terms the vehicle does
    not have (`diffquad.core.dynamics.terms_for`); the default evaluates all. compile: every substep through
    one `torch.compile` graph (`advance_compiled`; the first call of a batch size, term set and grad mode
    compiles), with autograd; the eager result to float32 round-off. compile="components": every substep
    through one graph on per-env components (`advance_components`: one fused loop along the batch; the
    returned state's fields are views of a batch-major [B,17] tensor), with autograd.
    """
    m, tau = prepared(params, substeps is None)
    substeps = substeps_for(tau, dt) if substeps is None else substeps
    adv = _advance_of(compile)
    x = adv(m, state.flat(), command, dt, substeps, _zeros3(state, wind, "zero-wind"),
            _zeros3(state, force, "zero-force"), _zeros3(state, torque, "zero-torque"), terms)
    return QuadState.from_flat(x)


def rollout(
    params: QuadParams,
    state0: QuadState,
    commands: Tensor,
    dt: float,
    substeps: int | None = None,
    wind: Tensor | None = None,
    force: Tensor | None = None,
    torque: Tensor | None = None,
    terms: Terms = ALL_TERMS,
    compile: bool | str = False,
) -> QuadState:
    """Open-loop rollout of commands [T,B,4] from state0; returns a `QuadState` with leading dim T+1
    (state0 first). wind/force/torque may be [B,3] (constant) or [T,B,3] (per period). substeps None:
    `default_substeps` (read once per parameter set). compile: as `step`'s (one graph serves every period)."""
    if commands.dim() != 3 or commands.shape[-1] != 4 or commands.shape[1] != state0.batch_size:
        raise ValueError(
            f"commands must have shape (T, {state0.batch_size}, 4), got {tuple(commands.shape)}"
        )
    m, tau = prepared(params, substeps is None)
    substeps = substeps_for(tau, dt) if substeps is None else substeps
    adv = _advance_of(compile)
    T = commands.shape[0]

    def at(v: Tensor | None, k: int, name: str) -> Tensor:
        return _zeros3(state0, v[k] if v is not None and v.dim() == 3 else v, name)

    x = state0.flat()
    traj = [x]
    for k in range(T):
        x = adv(m, x, commands[k], dt, substeps, at(wind, k, "zero-wind"), at(force, k, "zero-force"),
                at(torque, k, "zero-torque"), terms)
        traj.append(x)
    return QuadState.from_flat(torch.stack(traj, 0))
