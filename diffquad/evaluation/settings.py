"""Named evaluation settings: everything a run takes for granted besides the controllers and the experiment.

A `Setting` bundles the true vehicle, the reference model the controllers are built on, the gain set, the
motor noise, what the trajectory name "random" means, the scenario variants and the when2fail / delay-margin
conventions. Two exist:

* ``paper`` (the default, `DEFAULT_SETTING`): the setup of the paper's code (github valmik/AdaptiveQuadBench
  with its simulator fork Dz298/rotorpy), i.e. the setting that produced the paper's Table II, with the
  original's bugs left fixed (docs/reproduction.md lists both).
* ``clean``: this project's setup before settings existed (Table I vehicle with planar drag fed forward,
  no motor noise, the random primitive chain, uniform-direction force/torque, stationary horizontal Dryden
  wind): every value resolves to the behaviour of that time exactly.

A setting names no controller: what "paper" means for one is declared by its class. Explicit values override
the setting's (`diffquad.evaluation.resolve.resolve`). docs/eval.md tabulates every value of both settings; the
results files record `as_dict()` of the setting and the resolved values.

Field meanings (units SI):
  vehicle            true-vehicle preset (`diffquad.core.vehicles.PRESETS`)
  reference_vehicle  preset the controllers are built on: what the designer knew (for `paper` the same
                     preset: no controller reads its rotor-drag terms, so the rotor drag stays unmodelled)
  gains              gain set every controller flies (a name each controller class declares in its
                     `gain_sets`; "default": the gains classes' defaults; a controller lacking the set flies those)
  options            constructor option set every controller is built with (a name in each class's
                     `option_sets`, e.g. "paper": the original's design choices; "default": none)
  motor_noise        std of the Gaussian noise added to the rotor speeds every control period, rad/s
  motor_noise_clip   clip the noisy rotor speeds to [omega_min, omega_max] (the original does)
  trajectory         what the trajectory name "random" means: "primitive" (one min-jerk primitive, the paper's
                     Table II) or "random" (this project's random primitive chain, also named "chain")
  initial_rotors     "hover" (rotors start at hover speed) or "zero" (at 0 rad/s, as the original)
  seed               default seed
  scenario_options   experiment → scenario config overrides in every mode (`make_scenario`), e.g. the
                     paper's wind {"variant": "aqb"} (3-D mean direction v/‖v‖, v ~ U(−1, 1)³, the original's
                     Dryden filter from zero) and force/torque {"variant": "octant"} (each component U(0, max))
  when2fail_options  experiment → further overrides for when2fail only (paper: uncertainty in "scaled" mode)
  when2fail_fresh_draws   draw the scenario afresh at every intensity (paper) instead of reusing one stream
  when2fail_stop     "below": a controller stops after an intensity whose success rate is below
                     `fail_threshold` (clean, 0.1); "at_or_below": at or below it (paper: 0.0, i.e. 0 %)
  max_intensity, intensity_step   when2fail grid (None: the experiment's own defaults)
  e_th               delay-margin error threshold, m
  hover_offset       delay-margin hover start offset from the hover point, m
  circle_ramp_s      ramp-up time of the circle's phase, s (0: the circle starts at full speed)
  delay_margin_motor_noise   whether the delay-margin flights have the motor noise
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from diffquad.core.constants import PAPER_MOTOR_NOISE

#: which sampler the trajectory name "random" means
RANDOM_SAMPLERS = ("primitive", "random")
WHEN2FAIL_STOPS = ("below", "at_or_below")
INITIAL_ROTORS = ("hover", "zero")


def _frozen(d: Mapping[str, Mapping[str, Any]]) -> Mapping[str, Mapping[str, Any]]:
    return MappingProxyType({k: MappingProxyType(dict(v)) for k, v in d.items()})


@dataclass(frozen=True)
class Setting:
    """One named evaluation setting (see the module docstring for every field)."""

    name: str
    description: str
    vehicle: str
    reference_vehicle: str
    gains: str
    motor_noise: float
    motor_noise_clip: bool
    trajectory: str
    initial_rotors: str
    seed: int
    when2fail_fresh_draws: bool
    when2fail_stop: str
    fail_threshold: float
    max_intensity: float | None
    intensity_step: float | None
    e_th: float
    hover_offset: float
    circle_ramp_s: float
    delay_margin_motor_noise: bool
    options: str = "default"
    scenario_options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    when2fail_options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for fname, allowed in (("trajectory", RANDOM_SAMPLERS), ("when2fail_stop", WHEN2FAIL_STOPS),
                               ("initial_rotors", INITIAL_ROTORS)):
            if getattr(self, fname) not in allowed:
                raise ValueError(f"Setting {self.name!r}: {fname} must be one of {allowed}, "
                                 f"got {getattr(self, fname)!r}")
        for name in ("gains", "options"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ValueError(f"Setting {self.name!r}: {name} must name a set, got {getattr(self, name)!r}")
        for name in ("scenario_options", "when2fail_options"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))

    def scenario_options_for(self, experiment: str, when2fail: bool = False) -> dict[str, Any]:
        """Scenario config overrides of `experiment` in this setting (when2fail ones on top if `when2fail`)."""
        out = dict(self.scenario_options.get(experiment, {}))
        if when2fail:
            out.update(self.when2fail_options.get(experiment, {}))
        return out

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-able values of every field."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for name in ("scenario_options", "when2fail_options"):
            out[name] = {k: dict(v) for k, v in getattr(self, name).items()}
        return out


#: every setting by name
SETTINGS: dict[str, Setting] = {
    "paper": Setting(
        name="paper",
        description="the paper's code (valmik/AdaptiveQuadBench on Dz298/rotorpy), its bugs left fixed",
        vehicle="aqb_quad",
        reference_vehicle="aqb_quad",
        gains="paper",
        motor_noise=PAPER_MOTOR_NOISE,
        motor_noise_clip=True,
        trajectory="primitive",
        initial_rotors="zero",
        seed=42,
        when2fail_fresh_draws=True,
        when2fail_stop="at_or_below",
        fail_threshold=0.0,
        max_intensity=10.0,
        intensity_step=1.0,
        e_th=1.0,
        hover_offset=0.0,
        circle_ramp_s=0.0,
        delay_margin_motor_noise=True,
        options="paper",
        scenario_options={
            "wind": {"variant": "aqb"},
            "force": {"variant": "octant"},
            "torque": {"variant": "octant"},
            "rotoreff": {"max_delta": 0.6},
            "payload": {"max_ratio": 2.0},
        },
        when2fail_options={"uncertainty": {"mode": "scaled"}},
    ),
    "clean": Setting(
        name="clean",
        description="this project's setup: Table I vehicle, planar drag known to the controllers, no noise",
        vehicle="large_quad",
        reference_vehicle="large_quad",
        gains="default",
        motor_noise=0.0,
        motor_noise_clip=False,
        trajectory="random",
        initial_rotors="hover",
        seed=42,
        when2fail_fresh_draws=False,
        when2fail_stop="below",
        fail_threshold=0.1,
        max_intensity=None,
        intensity_step=None,
        e_th=0.5,
        hover_offset=0.2,
        circle_ramp_s=1.5,
        delay_margin_motor_noise=False,
        options="default",
    ),
}

#: the setting a run uses unless told otherwise (the CLIs and `diffquad.evaluation.resolve.resolve`)
DEFAULT_SETTING = "paper"


def get_setting(name: str | Setting | None = None) -> Setting:
    """The setting `name` (None: `DEFAULT_SETTING`; a `Setting` is returned as is). Unknown name →
    `ValueError` listing the allowed names."""
    if isinstance(name, Setting):
        return name
    if name is None:
        name = DEFAULT_SETTING
    if name not in SETTINGS:
        raise ValueError(f"unknown setting {name!r}; allowed: {', '.join(SETTINGS)}")
    return SETTINGS[name]


__all__ = ["DEFAULT_SETTING", "SETTINGS", "Setting", "get_setting"]
