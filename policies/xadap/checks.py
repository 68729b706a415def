"""Checks of configuration values: each raises ValueError naming the field, the bad value and what is allowed."""
from __future__ import annotations

import math


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def require_int(name: str, v, low: int = 1) -> None:
    """`v` an integer ≥ `low` (a bool is not an integer here)."""
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise ValueError(f"{name} must be an integer ≥ {low}, got {v!r}")


def require_number(name: str, v, low: float = 0.0, high: float = math.inf, positive: bool = False,
                   unit: str = "") -> None:
    """`v` a finite number in [`low`, `high`]; with `positive`, > 0 (`unit` is named in the message)."""
    ok = _number(v) and (v > 0 if positive else v >= low) and v <= high
    if not ok:
        allowed = ("a positive number" if positive else
                   f"a number in [{low:g}, {high:g}]" if math.isfinite(high) else f"a finite number ≥ {low:g}")
        raise ValueError(f"{name} must be {allowed}{f' ({unit})' if unit else ''}, got {v!r}")


def require_numbers(name: str, v, count: int) -> None:
    """`v` a tuple or list of `count` finite numbers ≥ 0."""
    if not (isinstance(v, (tuple, list)) and len(v) == count and all(_number(x) and x >= 0 for x in v)):
        raise ValueError(f"{name} must be {count} numbers ≥ 0, got {v!r}")


def require_widths(name: str, v) -> None:
    """`v` a non-empty tuple of layer widths, integers ≥ 1."""
    if not (isinstance(v, tuple) and v and all(isinstance(n, int) and not isinstance(n, bool) and n >= 1
                                               for n in v)):
        raise ValueError(f"{name} must be a non-empty tuple of integer widths ≥ 1, got {v!r}")
