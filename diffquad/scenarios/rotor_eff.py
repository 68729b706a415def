"""Rotor effectiveness loss/gain (Zhang et al. 2025, AdaptiveQuadBench): each rotor's thrust and drag torque
scale by k_eff,i = 1 + U(−δ, δ) (δ = 0.3 normal; when2fail δ = min(I, max_delta) < 1). Applied to the true
vehicle's `motor_eff` (multiplying the nominal one); the controller's reference model stays nominal."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from diffquad.core.params import QuadParams
from diffquad.scenarios.base import Scenario, ScenarioSample, expand_params, uniform
from diffquad.scenarios.ranges import RotorEffConfig


@dataclass(eq=False)
class RotorEffSample(ScenarioSample):
    """k_eff [B,4] thrust effectiveness factor of rotors 1–4; delta the half-width it was drawn with."""

    k_eff: Tensor
    delta: float

    def true_params(self, nominal: QuadParams) -> QuadParams:
        p = expand_params(nominal, self.batch)
        return p.replace(motor_eff=p.motor_eff * self.k_eff.to(p.device, p.dtype))

    def describe(self) -> dict[str, Tensor]:
        return {"k_eff": self.k_eff, "k_eff_min": self.k_eff.min(-1).values}


class RotorEffScenario(Scenario):
    """k_eff,i = 1 + U(−δ, δ) per rotor."""

    name = "rotoreff"
    config_cls = RotorEffConfig

    def _sample(self, batch, g, intensity, device, dtype) -> RotorEffSample:
        cfg = self.config
        delta = cfg.delta if intensity is None else min(intensity, cfg.max_delta)
        k = 1.0 + uniform(g, (batch, 4), -delta, delta)
        return RotorEffSample(self.name, batch, intensity, k.to(device, dtype), delta)
