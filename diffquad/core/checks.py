"""Argument checks shared by the public constructors of the simulator, filters, scenarios and controllers (each
value is checked once, where it enters: inside, the types are trusted)."""

from __future__ import annotations

import math
from typing import Any


def check_dt(dt: Any, name: str = "dt") -> float:
    """`dt` as a float, or `ValueError`: a time step must be a finite number of seconds > 0 (bools refused)."""
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not (0 < dt < math.inf):
        raise ValueError(f"{name} must be a positive number of seconds, got {dt!r}")
    return float(dt)


def first_line(e: BaseException, limit: int = 300) -> str:
    """`ExcType: first line of its message` (at most `limit` characters of the line): how a warning or a wrapping
    error names the failure of a compiler or an export, whose messages run to many lines."""
    return f"{type(e).__name__}: {(str(e).strip().splitlines() or [''])[0][:limit]}"


__all__ = ["check_dt"]
