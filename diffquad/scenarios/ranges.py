"""The machinery of scenario configs: range/number validation, the shared on/off `SwitchConfig`, the
when2fail `IntensitySpec` and `build_config` (field overrides).

Each scenario's own config dataclass (its normal-mode ranges) lives in that scenario's module, beside the
scenario class that says what a when2fail intensity means (`Scenario.intensity_spec`). The normal-mode ranges follow Zhang
et al., "A Simulation Evaluation Suite for Robust Adaptive Quadcopter Control" (2025) and its code
(AdaptiveQuadBench); deviations are noted at the field. Units are SI.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

Range = tuple[float, float]


def check_range(owner: str, name: str, r: Any, lo_min: float = 0.0) -> Range:
    try:
        lo, hi = (float(v) for v in r)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}.{name} must be a (low, high) pair of numbers, got {r!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo_min <= lo <= hi):
        raise ValueError(f"{owner}.{name} must satisfy {lo_min} ≤ low ≤ high (finite), got {r!r}")
    return (lo, hi)


def check_number(owner: str, name: str, v: Any, lo: float = 0.0, hi: float = math.inf,
                  hi_open: bool = False) -> float:
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}.{name} must be a number, got {v!r}") from None
    ok = math.isfinite(v) and v >= lo and (v < hi if hi_open else v <= hi)
    if not ok:
        bound = f"{lo} ≤ {name} {'<' if hi_open else '≤'} {hi}"
        raise ValueError(f"{owner}.{name} must satisfy {bound}, got {v!r}")
    return v


class Config:
    """Shared validation hook: subclasses define `_check()`, which normalises fields (frozen: via setattr)."""

    def __post_init__(self) -> None:
        self._check()

    def _set(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)

    def _check(self) -> None:  # pragma: no cover - overridden
        pass


@dataclass(frozen=True)
class SwitchConfig(Config):
    """On/off schedule shared by payload, force and torque: `count` switches (uniform integer, inclusive),
    all inside `window` (s), at least `min_gap` (s) apart; the disturbance starts off."""

    count: tuple[int, int] = (1, 4)
    window: Range = (0.5, 4.5)
    min_gap: float = 0.5

    def _check(self) -> None:
        c = self.count
        if not (len(c) == 2 and all(isinstance(k, int) for k in c) and 0 <= c[0] <= c[1] and c[1] >= 1):
            raise ValueError(f"SwitchConfig.count must be integers 0 ≤ low ≤ high, high ≥ 1, got {c!r}")
        self._set("count", (int(c[0]), int(c[1])))
        w = check_range("SwitchConfig", "window", self.window)
        self._set("window", w)
        g = check_number("SwitchConfig", "min_gap", self.min_gap)
        self._set("min_gap", g)
        if w[1] - w[0] < (c[1] - 1) * g:
            raise ValueError(
                f"SwitchConfig: {c[1]} switches {g} s apart do not fit in the window {w!r}"
            )


@dataclass(frozen=True)
class NoConfig(Config):
    """The undisturbed scenario has nothing to configure."""


@dataclass(frozen=True)
class IntensitySpec:
    """What a when2fail intensity I means; allowed: 0 ≤ I ≤ upper (or < upper when `upper_open`)."""

    meaning: str
    upper: float = math.inf
    upper_open: bool = True

    def allowed(self) -> str:
        return f"0 ≤ I {'<' if self.upper_open else '≤'} {self.upper:g}"


def build_config(cls: type, config: Any = None, overrides: Mapping[str, Any] | None = None):
    """A `cls` instance from an optional base `config` with field `overrides` (a nested `switch` may be a
    dict). Raises `ValueError` listing the allowed fields for an unknown one."""
    base = cls() if config is None else config
    if not isinstance(base, cls):
        raise ValueError(f"config must be a {cls.__name__}, got {type(config).__name__}")  # noqa: TRY004
    overrides = dict(overrides or {})
    allowed = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(overrides) - set(allowed))
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s) {unknown}; allowed: {allowed}")
    if isinstance(overrides.get("switch"), Mapping):
        overrides["switch"] = build_config(SwitchConfig, base.switch, overrides["switch"])
    if "switch" in overrides and not isinstance(overrides["switch"], SwitchConfig):
        raise ValueError(f"switch must be a SwitchConfig or a dict, got {type(overrides['switch']).__name__}")
    for k in ("count",):
        if k in overrides and isinstance(overrides[k], list):
            overrides[k] = tuple(overrides[k])
    return dataclasses.replace(base, **overrides)
