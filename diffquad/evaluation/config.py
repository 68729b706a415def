"""The checks at the evaluation's boundary, its input error and its seed streams.

Rule: values are checked once, when the run record is built (`diffquad.evaluation.resolve.RunConfig`, with the
`check_*` helpers here); code behind it trusts the types.

Seeds: the trajectories, the scenario and the simulator (motor noise) each get their own stream derived from
the run seed (`derive_seed`), so for one seed the trajectories are the same in every experiment. Draws are
made on the CPU, so a seed gives the same trials on every device (up to rounding).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

_STREAMS = {"trajectory": 1, "scenario": 2, "sim": 3, "worst_case": 4}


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


def check_max_tilt(value: Any) -> float | None:
    """The delay margin's tilt criterion (deg) checked: None, or a number in (0, 180]."""
    if value is None:
        return None
    v = check_float("max_tilt", value, strict=True)
    if v > 180.0:
        raise InputError(f"max_tilt must be in (0, 180] degrees, got {value!r}")
    return v


__all__ = [
    "InputError",
    "check_choice",
    "check_float",
    "check_int",
    "check_max_tilt",
    "derive_seed",
    "generator",
]
