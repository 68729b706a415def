"""Extension points: the entry-point controller registry and a scenario added with one registration."""

from dataclasses import dataclass

import pytest
import torch

from diffquad.control.controller import THRUST_MOMENTS, Command
from diffquad.control.registry import (
    available_controllers,
    controller_class,
    make_controller,
    ordered_names,
    register,
    registered,
    unregister,
)
from diffquad.core.constants import GRAVITY
from diffquad.core.disturbance import Disturbances
from diffquad.evaluation import harness
from diffquad.scenarios import SCENARIO_CLASSES, Scenario, ScenarioSample, expand_params
from diffquad.scenarios.ranges import Config, IntensitySpec, check_number


class Hover:
    """Open-loop hover thrust: a controller in a few lines (no gains)."""

    name = "hover-ff"
    output_level = THRUST_MOMENTS
    registry_order = 5

    def __init__(self, gains=None, dt=0.01, device="cpu", dtype=torch.float32):
        self.dt = dt

    def reset(self, reference_params, env_ids=None):
        self.weight = reference_params.mass * GRAVITY

    def __call__(self, obs, ref):
        return Command(thrust=self.weight, moments=torch.zeros(self.weight.shape[0], 3, dtype=self.weight.dtype))


def test_entry_points_declare_the_classical_controllers_in_order():
    names = registered()
    assert {"geo", "geo-a", "l1geo", "indi-a", "mpc", "l1mpc"} <= set(names)
    order = [n for n in ordered_names() if n in ("geo", "geo-a", "l1geo", "indi-a", "mpc", "l1mpc")]
    assert order == ["geo", "geo-a", "l1geo", "indi-a", "mpc", "l1mpc"]
    assert controller_class("geo").__name__ == "GeoController"
    with pytest.raises(ValueError, match="unknown controller 'zeppelin'; allowed: .*geo"):
        controller_class("zeppelin")


def test_register_adds_a_controller_everywhere_then_unregister_removes_it():
    register("hover-ff", Hover)
    try:
        assert available_controllers()[0] == "hover-ff"  # registry_order 5 < geo's 10
        c = make_controller("hover-ff", dt=0.01)
        res = harness.evaluate({"hover-ff": lambda: make_controller("hover-ff")}, setting="clean", experiment="no",
                               trajectory="hover", num_trials=2, duration=0.5)
        assert res.controllers["hover-ff"].summary["success_rate"] == 1.0
        assert isinstance(c, Hover)
    finally:
        unregister("hover-ff")
    assert "hover-ff" not in registered()
    with pytest.raises(ValueError, match="target"):
        register("bad", "no_colon_here")


@dataclass(frozen=True)
class UpdraftConfig(Config):
    """A constant vertical force (N, world) of `strength` on every env."""

    strength: float = 0.5

    def _check(self) -> None:
        self._set("strength", check_number("UpdraftConfig", "strength", self.strength))


@dataclass(eq=False)
class UpdraftSample(ScenarioSample):
    force_z: torch.Tensor

    def disturbances(self, nominal, dt):
        p = expand_params(nominal, self.batch)
        f = torch.zeros(self.batch, 3, device=p.device, dtype=p.dtype)
        f[:, 2] = self.force_z.to(p.device, p.dtype)
        return Disturbances(force=f)

    def describe(self):
        return {"force_z": self.force_z}


class UpdraftScenario(Scenario):
    name = "updraft"
    config_cls = UpdraftConfig
    intensity_spec = IntensitySpec("upward force = I N")
    when2fail_default = (2.0, 1.0)

    def _sample(self, batch, g, intensity, device, dtype):
        s = self.config.strength if intensity is None else intensity
        return UpdraftSample(self.name, batch, intensity, torch.full((batch,), s, device=device, dtype=dtype))


def test_a_scenario_is_one_class_plus_one_registration():
    SCENARIO_CLASSES["updraft"] = UpdraftScenario
    try:
        ctl = {"geo": lambda: make_controller("geo")}
        res = harness.evaluate(ctl, setting="clean", experiment="updraft", trajectory="hover", num_trials=2, duration=1.0)
        assert torch.allclose(res.scenario_values()["force_z"], torch.full((2,), 0.5))
        sweep = harness.when2fail(ctl, setting="clean", experiment="updraft", trajectory="hover", num_trials=2, duration=0.5)
        assert sweep.intensities == [0.0, 1.0, 2.0]  # the class's own default sweep
        with pytest.raises(ValueError, match="upward force"):
            harness.evaluate(ctl, setting="clean", experiment="updraft", trajectory="hover", num_trials=1, duration=0.1,
                             intensity=-1.0)
    finally:
        del SCENARIO_CLASSES["updraft"]
