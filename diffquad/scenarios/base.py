"""Scenario base classes, shared samplers and the undisturbed "no" scenario (docs/extending.md: a new scenario).

A `Scenario` draws a `ScenarioSample` for B envs at once from a `torch.Generator`. Every draw is made in
float64 on the generator's device and then cast, so one seed gives the same sample for any target
device/dtype (up to rounding). A sample holds relative quantities only; `true_params`, `reference_params`
and `disturbances` apply it to a nominal vehicle (batch 1, broadcast, or batch B).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

from diffquad.core.checks import check_dt
from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.scenarios.ranges import IntensitySpec, NoConfig, SwitchConfig, build_config

_F64 = torch.float64


# ---------------------------------------------------------------------- helpers
def expand_params(nominal: QuadParams, batch: int) -> QuadParams:
    """`nominal` broadcast to `batch` envs (batch 1 → view) or returned as is (batch B); else ValueError."""
    if not isinstance(nominal, QuadParams):
        raise ValueError(f"nominal must be a QuadParams, got {type(nominal).__name__}")  # noqa: TRY004
    if nominal.batch_size not in (1, batch):
        raise ValueError(f"nominal params have batch {nominal.batch_size}; expected 1 or {batch}")
    return nominal.expand(batch)


def uniform(generator: torch.Generator, shape: tuple[int, ...], lo: float | Tensor, hi: float | Tensor) -> Tensor:
    """U(lo, hi) float64 samples of `shape` on the generator's device."""
    u = torch.rand(shape, generator=generator, device=generator.device, dtype=_F64)
    return lo + (hi - lo) * u


def unit_vectors(generator: torch.Generator, batch: int) -> Tensor:
    """[B,3] directions uniform on the unit sphere (normalised isotropic Gaussians), float64."""
    v = torch.randn((batch, 3), generator=generator, device=generator.device, dtype=_F64)
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def sample_switch_times(batch: int, generator: torch.Generator, cfg: SwitchConfig) -> tuple[Tensor, Tensor]:
    """On/off switching times for `batch` envs: returns (times [B, count_max] s, sorted, +inf padded;
    count [B] int64). K ~ uniform integer in cfg.count; the K times are uniform over the set of sorted times
    in cfg.window with gaps ≥ cfg.min_gap ("stars and bars": K sorted uniforms in [0, span − (K−1)·gap],
    the i-th shifted by i·gap, a volume-preserving bijection onto that set). Float64, no loops over envs."""
    k_lo, k_hi = cfg.count
    t0, t1 = cfg.window
    gap = cfg.min_gap
    count = torch.randint(k_lo, k_hi + 1, (batch,), generator=generator, device=generator.device)
    free = (t1 - t0) - (count.clamp_min(1) - 1).to(_F64) * gap  # [B] ≥ 0 by SwitchConfig's check
    u = torch.rand((batch, k_hi), generator=generator, device=generator.device, dtype=_F64) * free[:, None]
    idx = torch.arange(k_hi, device=generator.device)
    u = torch.where(idx < count[:, None], u, torch.full_like(u, math.inf))
    u = u.sort(dim=-1).values
    return t0 + u + idx.to(_F64) * gap, count


# ---------------------------------------------------------------------- sample and scenario
@dataclass(eq=False)
class ScenarioSample:
    """A drawn scenario for `batch` envs (the base class is the undisturbed sample: nominal true and
    reference vehicle, no disturbances). `intensity` None = normal mode, else the when2fail intensity."""

    name: str
    batch: int
    intensity: float | None

    def true_params(self, nominal: QuadParams) -> QuadParams:
        """The vehicle the simulator flies (payload excluded: it is scheduled through `disturbances`)."""
        return expand_params(nominal, self.batch)

    def reference_params(self, nominal: QuadParams) -> QuadParams:
        """The model the controller is built with."""
        return expand_params(nominal, self.batch)

    def disturbances(self, nominal: QuadParams, dt: float) -> Disturbances:
        """The `Disturbances` for a `QuadSim` of this batch with control period dt (s)."""
        expand_params(nominal, self.batch)
        check_dt(dt)
        return Disturbances()

    def describe(self) -> dict[str, Tensor]:
        """Per-env sampled values (each [B] or [B,k]) for plots and CSV files."""
        return {}


@dataclass(frozen=True)
class CliOption:
    """A command-line flag of a scenario: `--flag VALUE` sets config field `field` (type `type`, one of
    `choices` if given); `help` for `--help`."""

    flag: str
    field: str
    type: type
    help: str
    choices: tuple[str, ...] | None = None
    metavar: str | None = None


class Scenario:
    """Base class of a self-describing scenario. A subclass sets, in its own module:

    - `name` (registry name) and `config_cls` (its frozen config dataclass: the normal-mode ranges);
    - `intensity_spec` (`IntensitySpec`: what a when2fail intensity I means and which values are allowed) and
      `when2fail_default` ((max_intensity, intensity_step) of a default sweep);
    - `cli_options` (flags of `eval/run.py` that set config fields) and `panel_projection` (None or "polar",
      for the second plot panel);
    - `_sample` (the draw) and, optionally, `plot_panels(a, b, view)` (its two panels of the rollout figure).

    Registering it is one line in `diffquad.scenarios.SCENARIO_CLASSES`. `config` is the config dataclass;
    keyword overrides replace its fields."""

    name: ClassVar[str] = ""
    config_cls: ClassVar[type] = NoConfig
    intensity_spec: ClassVar[IntensitySpec] = IntensitySpec("ignored (no disturbance)")
    when2fail_default: ClassVar[tuple[float, float]] = (0.0, 1.0)
    cli_options: ClassVar[tuple[CliOption, ...]] = ()
    panel_projection: ClassVar[str | None] = None

    def __init__(self, config: Any = None, **overrides: Any) -> None:
        self.config = build_config(self.config_cls, config, overrides)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.config!r})"

    def check_intensity(self, intensity: Any) -> float | None:
        """None, or the when2fail intensity as a float; ValueError naming the value and the allowed range."""
        if intensity is None:
            return None
        spec = self.intensity_spec
        try:
            val = float(intensity)
        except (TypeError, ValueError):
            val = math.nan
        ok = math.isfinite(val) and val >= 0 and (val < spec.upper if spec.upper_open else val <= spec.upper)
        if isinstance(intensity, bool) or not ok:
            raise ValueError(
                f"{self.name!r} scenario intensity must be None (normal mode) or a finite number with "
                f"{spec.allowed()} ({spec.meaning}), got {intensity!r}"
            )
        return val

    def sample(
        self,
        batch: int,
        generator: torch.Generator,
        intensity: float | None = None,
        *,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> ScenarioSample:
        """Draw the scenario for `batch` envs from `generator` (same seed → same sample). intensity None =
        normal mode; a number = when2fail intensity (see the class's `intensity_spec`)."""
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch must be an integer ≥ 1, got {batch!r}")
        if not isinstance(generator, torch.Generator):
            raise ValueError(f"generator must be a torch.Generator, got {type(generator).__name__}")  # noqa: TRY004
        if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise ValueError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        val = self.check_intensity(intensity)
        return self._sample(batch, generator, val, torch.device(device), dtype)

    def _sample(self, batch: int, g: torch.Generator, intensity: float | None, device: torch.device,
                dtype: torch.dtype) -> ScenarioSample:
        raise NotImplementedError

    def plot_panels(self, a, b, view) -> None:
        """Draw this scenario's two panels of the rollout figure on axes `a` and `b`; `view` is a
        `diffquad.evaluation.plots.PanelView` (time bases, recordings, the trial, disturbances, helpers).
        Default: the rotor-speed spread and the mean rotor speed."""
        for n, x in view.rotor_np().items():
            a.plot(view.t, x.max(-1) - x.min(-1), lw=1.2, label=n)
        view.finish(a, "t [s]", "[rad/s]", "rotor speed spread (max − min)")
        view.rotor_mean(b)


class NoScenario(Scenario):
    """No disturbance: nominal true and reference vehicle, empty `Disturbances`."""

    name = "no"
    config_cls = NoConfig

    def _sample(self, batch, g, intensity, device, dtype) -> ScenarioSample:
        return ScenarioSample(self.name, batch, intensity)
