"""What one evaluation run is: `RunConfig` (validated once, here), seed streams and the input errors.

Rule: values are checked at this boundary (the CLI builds a `RunConfig`; the harness functions build one from
keyword arguments); code behind it trusts the types.

Seeds: the trajectories, the scenario and the simulator (motor noise) each get their own stream derived from
the run seed (`derive_seed`), so for one seed the trajectories are the same in every experiment. Draws are
made on the CPU, so a seed gives the same trials on every device (up to rounding).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from diffquad.core.vehicles import VEHICLES
from diffquad.evaluation.metrics import E_MAX
from diffquad.evaluation.settings import INITIAL_ROTORS, SETTINGS
from diffquad.scenarios import SCENARIO_CLASSES
from diffquad.trajectories import TRAJECTORIES

_STREAMS = {"trajectory": 1, "scenario": 2, "sim": 3, "worst_case": 4}
#: the setting whose values are `RunConfig`'s defaults (the Python API's; the CLIs and `resolve` default to
#: `settings.DEFAULT_SETTING`)
API_SETTING = "clean"
_API = SETTINGS[API_SETTING]


class InputError(ValueError):
    """A bad argument of a harness entry point (a name, a value, a scenario option, a trajectory that cannot
    be sampled within the vehicle's limits). A `ValueError`; the CLI turns exactly these into exit status 2."""


def derive_seed(seed: int, stream: str, offset: int = 0) -> int:
    """An independent 63-bit seed for `stream` ("trajectory", "scenario", "sim") of the run seed; `offset` ≠ 0
    gives further independent streams (e.g. one per when2fail intensity)."""
    key = [int(seed) & 0xFFFFFFFF, (int(seed) >> 32) & 0xFFFFFFFF, _STREAMS[stream]] + ([int(offset)] if offset else [])
    ss = np.random.SeedSequence(key)
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def generator(seed: int, stream: str, device: torch.device | str = "cpu", offset: int = 0) -> torch.Generator:
    """A `torch.Generator` on `device` seeded with `derive_seed(seed, stream, offset)`."""
    g = torch.Generator(device=device)
    g.manual_seed(derive_seed(seed, stream, offset))
    return g


# ---------------------------------------------------------------------- boundary checks
def check_choice(kind: str, value: Any, allowed: Sequence[str]) -> str:
    """`value` if it is one of `allowed`, else `InputError` listing them."""
    if not isinstance(value, str) or value not in allowed:
        raise InputError(f"unknown {kind} {value!r}; allowed: {', '.join(allowed)}")
    return value


def check_int(name: str, value: Any, lo: int) -> int:
    """`value` as an int ≥ `lo` (bools refused)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        rule = "a positive integer" if lo == 1 else f"an integer ≥ {lo}"
        raise InputError(f"{name} must be {rule}, got {value!r}")
    return int(value)


def check_float(name: str, value: Any, lo: float = 0.0, strict: bool = False) -> float:
    """`value` as a finite float ≥ `lo` (> `lo` when `strict`)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(v) or v < lo or (strict and v == lo):
        raise InputError(f"{name} must be a finite number {'>' if strict else '≥'} {lo:g}, got {value!r}")
    return v


# ---------------------------------------------------------------------- the run configuration
@dataclass(frozen=True)
class RunConfig:
    """One evaluation run: scenario `experiment` (with `scenario_options` for `make_scenario`, e.g.
    mode="scaled", delay=0.05) at `intensity` (None: normal mode; a number: the when2fail intensity),
    `num_trials` paired trials of `trajectory` (with `trajectory_options`) on `vehicle`, `duration` s at control
    period `dt` s, seed `seed`, rotor-speed noise `motor_noise` (rad/s std per control period, every scenario;
    `motor_noise_clip`: clip the noisy speeds to the motor range), failure threshold `e_max` (m), on `device`
    / `dtype`; `stack`: fly all controllers in one batch; `compile`: the compiled closed loop (default: eager).
    `reference_vehicle`: the preset the controllers'
    reference model is built from (None: `vehicle`; the scenario's model perturbations apply to it);
    `initial_rotors`: "hover" (rotors start at hover speed) or "zero" (at 0 rad/s). The defaults are read from
    the `API_SETTING` ("clean") setting (`diffquad.evaluation.settings`); `diffquad.evaluation.resolve`
    turns any setting and overrides into these (`Resolved.run_config`).

    Validated at construction (`InputError`); use `RunConfig.build(base, **fields)` to start from keyword
    arguments, where names that are not fields go to `scenario_options`."""

    experiment: str = "no"
    trajectory: str = _API.trajectory
    num_trials: int = 100
    seed: int = _API.seed
    intensity: float | None = None
    vehicle: str = _API.vehicle
    dt: float = 0.01
    duration: float = 5.0
    motor_noise: float = _API.motor_noise
    motor_noise_clip: bool = _API.motor_noise_clip
    reference_vehicle: str | None = None
    initial_rotors: str = _API.initial_rotors
    e_max: float = E_MAX
    stack: bool = True
    compile: bool = False
    device: torch.device | str = "cpu"
    dtype: torch.dtype = torch.float32
    trajectory_options: Mapping[str, Any] = field(default_factory=dict)
    scenario_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_choice("experiment", self.experiment, tuple(SCENARIO_CLASSES))  # live: register() works
        check_choice("trajectory", self.trajectory, TRAJECTORIES)
        check_choice("vehicle", self.vehicle, VEHICLES)
        if self.reference_vehicle is not None:
            check_choice("reference vehicle", self.reference_vehicle, VEHICLES)
        check_choice("initial_rotors", self.initial_rotors, INITIAL_ROTORS)
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen: normalise in place)
        set_("num_trials", check_int("num_trials", self.num_trials, 1))
        set_("seed", check_int("seed", self.seed, 0))
        set_("dt", check_float("dt", self.dt, strict=True))
        set_("duration", check_float("duration", self.duration, strict=True))
        set_("motor_noise", check_float("motor_noise", self.motor_noise))
        set_("motor_noise_clip", bool(self.motor_noise_clip))
        set_("compile", bool(self.compile))
        set_("e_max", check_float("e_max", self.e_max, strict=True))
        try:
            set_("device", torch.device(self.device))
        except (RuntimeError, TypeError) as e:
            raise InputError(f"bad device {self.device!r}: {e}") from None
        set_("trajectory_options", dict(self.trajectory_options or {}))
        set_("scenario_options", dict(self.scenario_options or {}))

    @classmethod
    def build(cls, base: RunConfig | None = None, **fields_: Any) -> RunConfig:
        """`base` (default: all defaults) with `fields_` replaced; names that are not fields of `RunConfig` are
        scenario options (merged over `base.scenario_options`)."""
        names = {f.name for f in dataclasses.fields(cls)}
        known = {k: v for k, v in fields_.items() if k in names}
        extra = {k: v for k, v in fields_.items() if k not in names}
        base = cls() if base is None else base
        if extra:
            known["scenario_options"] = {**base.scenario_options, **known.get("scenario_options", {}), **extra}
        return dataclasses.replace(base, **known)

    def replace(self, **fields_: Any) -> RunConfig:
        """A copy with `fields_` replaced (validated again)."""
        return dataclasses.replace(self, **fields_)


__all__ = [
    "API_SETTING",
    "InputError",
    "RunConfig",
    "check_choice",
    "check_float",
    "check_int",
    "derive_seed",
    "generator",
]
