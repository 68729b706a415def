"""Actuation latency (Zhang et al. 2025, AdaptiveQuadBench): the rotor command reaches the motors a fixed
`delay` s late (sensors undelayed); `QuadSim` delays it by latency_steps = round(delay / dt) control periods.
Normal mode: config.delay (0.02 s); when2fail: delay = I s."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.scenarios.base import Scenario, ScenarioSample, check_dt, expand_params
from diffquad.scenarios.ranges import LatencyConfig


@dataclass(eq=False)
class LatencySample(ScenarioSample):
    """delay [B] s of actuation latency."""

    delay: Tensor

    def latency_steps(self, dt: float) -> Tensor:
        """[B] int64 control periods of delay: round(delay / dt)."""
        return torch.round(self.delay.to(torch.float64) / check_dt(dt)).to(torch.long)

    def disturbances(self, nominal: QuadParams, dt: float) -> Disturbances:
        p = expand_params(nominal, self.batch)
        return Disturbances(latency_steps=self.latency_steps(dt).to(p.device))

    def describe(self) -> dict[str, Tensor]:
        return {"delay": self.delay}


class LatencyScenario(Scenario):
    """Fixed delay for every env (config.delay s, or I s in when2fail)."""

    name = "latency"
    config_cls = LatencyConfig

    def _sample(self, batch, g, intensity, device, dtype) -> LatencySample:
        delay = self.config.delay if intensity is None else intensity
        return LatencySample(self.name, batch, intensity, torch.full((batch,), delay, device=device, dtype=dtype))
