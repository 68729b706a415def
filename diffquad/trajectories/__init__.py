"""Batched reference trajectories (flat outputs up to snap, world frame, SI units) and their factory."""

from __future__ import annotations

import warnings

import torch

from diffquad.trajectories.analytic import Circle, Hover, Lemniscate, smooth_phase
from diffquad.trajectories.base import (
    FlatRef,
    Trajectory,
    check_feasibility,
    peak_thrust_and_rate,
    thrust_and_body_rate,
)
from diffquad.trajectories.min_jerk import min_jerk_coeffs, min_jerk_eval
from diffquad.trajectories.primitives import Primitive, RandomPrimitiveConfig, RandomPrimitives, SegmentChain

#: "random" is the primitive chain here; `eval/run.py` maps it to its setting's sampler ("chain" always names
#: the chain, "primitive" the single primitive)
TRAJECTORIES = ("random", "chain", "primitive", "circle", "hover", "lemniscate")

_SAMPLED = {"random": RandomPrimitives, "chain": RandomPrimitives, "primitive": Primitive}
_ANALYTIC = {"circle": Circle, "hover": Hover, "lemniscate": Lemniscate}


def make_trajectory(name: str, batch: int, *, generator: torch.Generator | None = None, device="cpu",
                    dtype=torch.float32, duration: float = 5.0, max_accel=None, max_rate=None,
                    **options) -> Trajectory:
    """Build trajectory `name` (one of TRAJECTORIES) for `batch` envs; `options` go to its class.

    Sampled ones ("random", "primitive") resample envs violating `max_accel` (m/s², max mass-normalised
    thrust) / `max_rate` (rad/s). Analytic ones ignore `generator`; if they violate a given limit a
    RuntimeWarning is issued (they cannot be resampled).
    """
    if name in _SAMPLED:
        return _SAMPLED[name](batch, generator=generator, device=device, dtype=dtype, duration=duration,
                              max_accel=max_accel, max_rate=max_rate, **options)
    if name in _ANALYTIC:
        traj = _ANALYTIC[name](batch, device=device, dtype=dtype, duration=duration, **options)
        if max_accel is not None or max_rate is not None:
            ok = check_feasibility(traj[:1].to(dtype=torch.float64), max_accel, max_rate)
            if not bool(ok.all()):
                f, w = peak_thrust_and_rate(traj[:1].to(dtype=torch.float64))
                warnings.warn(
                    f"trajectory {name!r} exceeds the vehicle limits (peak thrust {float(f[0]):.2f} m/s^2 vs "
                    f"max_accel={max_accel}, peak rate {float(w[0]):.2f} rad/s vs max_rate={max_rate})",
                    RuntimeWarning,
                    stacklevel=2,
                )
        return traj
    raise ValueError(f"unknown trajectory {name!r}; expected one of {TRAJECTORIES}")


__all__ = [
    "TRAJECTORIES",
    "Circle",
    "FlatRef",
    "Hover",
    "Lemniscate",
    "Primitive",
    "RandomPrimitiveConfig",
    "RandomPrimitives",
    "SegmentChain",
    "Trajectory",
    "check_feasibility",
    "make_trajectory",
    "min_jerk_coeffs",
    "min_jerk_eval",
    "peak_thrust_and_rate",
    "smooth_phase",
    "thrust_and_body_rate",
]
