"""Disturbance and uncertainty scenarios of the evaluation suite (docs/eval.md, docs/extending.md).

`make_scenario(name, **config_overrides)` builds one of `SCENARIOS`; `scenario.sample(B, generator,
intensity)` draws a `ScenarioSample` whose `true_params`, `reference_params`, `disturbances` and `describe`
apply it to a nominal vehicle.

Each scenario is self-describing, in its own module: its config dataclass (normal-mode ranges), what a
when2fail intensity means, its default sweep, its CLI options and its plot panels (see `Scenario`). Adding
one is one new module plus one line in `SCENARIO_CLASSES`.
"""

from __future__ import annotations

from typing import Any

from diffquad.scenarios.base import (
    CliOption,
    NoScenario,
    Scenario,
    ScenarioSample,
    expand_params,
    sample_switch_times,
    uniform,
    unit_vectors,
)
from diffquad.scenarios.force_torque import (
    ForceConfig,
    ForceScenario,
    TorqueConfig,
    TorqueScenario,
    VectorSample,
)
from diffquad.scenarios.latency import LatencyConfig, LatencySample, LatencyScenario
from diffquad.scenarios.payload import PayloadConfig, PayloadSample, PayloadScenario
from diffquad.scenarios.ranges import IntensitySpec, NoConfig, SwitchConfig
from diffquad.scenarios.rotor_eff import RotorEffConfig, RotorEffSample, RotorEffScenario
from diffquad.scenarios.uncertainty import (
    UNCERTAINTY_MODES,
    UncertaintyConfig,
    UncertaintySample,
    UncertaintyScenario,
)
from diffquad.scenarios.wind import DrydenWind, WindConfig, WindSample, WindScenario, dryden_low_altitude

#: the registration: name → scenario class, in the order `--help` lists them
SCENARIO_CLASSES: dict[str, type[Scenario]] = {
    cls.name: cls
    for cls in (NoScenario, WindScenario, PayloadScenario, ForceScenario, TorqueScenario, RotorEffScenario,
                LatencyScenario, UncertaintyScenario)
}
SCENARIOS = tuple(SCENARIO_CLASSES)
#: derived views (for readers that want one table): config class / intensity meaning per scenario
CONFIGS: dict[str, type] = {n: c.config_cls for n, c in SCENARIO_CLASSES.items()}
INTENSITY: dict[str, IntensitySpec] = {n: c.intensity_spec for n, c in SCENARIO_CLASSES.items()}


def make_scenario(name: str, **config_overrides: Any) -> Scenario:
    """The scenario `name` with its config fields replaced by `config_overrides` (e.g. mode="scaled" for
    "uncertainty", delay=0.05 for "latency", mean_speed=(0, 5) for "wind"). ValueError for an unknown name
    (listing `SCENARIOS`) or config field (listing the allowed fields)."""
    return scenario_class(name)(**config_overrides)


def scenario_class(name: str) -> type[Scenario]:
    """The class registered as `name` (ValueError listing `SCENARIOS`)."""
    if name not in SCENARIO_CLASSES:
        raise ValueError(f"unknown scenario {name!r}; allowed: {SCENARIOS}")
    return SCENARIO_CLASSES[name]


def when2fail_defaults(name: str) -> tuple[float, float]:
    """(max_intensity, intensity_step) of scenario `name`'s default when2fail sweep."""
    return scenario_class(name).when2fail_default


__all__ = [
    "CONFIGS", "INTENSITY", "SCENARIOS", "SCENARIO_CLASSES", "UNCERTAINTY_MODES", "CliOption", "DrydenWind", "ForceConfig", "ForceScenario",
    "IntensitySpec", "LatencyConfig", "LatencySample", "LatencyScenario", "NoConfig", "NoScenario",
    "PayloadConfig", "PayloadSample", "PayloadScenario", "RotorEffConfig", "RotorEffSample", "RotorEffScenario",
    "Scenario", "ScenarioSample", "SwitchConfig", "TorqueConfig", "TorqueScenario", "UncertaintyConfig",
    "UncertaintySample", "UncertaintyScenario", "VectorSample", "WindConfig", "WindSample", "WindScenario",
    "dryden_low_altitude", "expand_params", "make_scenario", "scenario_class", "when2fail_defaults", "sample_switch_times", "uniform", "unit_vectors",
]
