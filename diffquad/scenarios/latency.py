"""Actuation latency (Zhang et al. 2025, AdaptiveQuadBench): the rotor command reaches the motors a fixed
`delay` s late (sensors undelayed); `QuadSim` delays it by latency_steps = round(delay / dt) control periods.
Normal mode: config.delay (0.02 s); when2fail: delay = I s."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.scenarios.base import CliOption, Scenario, ScenarioSample, check_dt, expand_params
from diffquad.scenarios.ranges import Config, IntensitySpec, check_number


@dataclass(frozen=True)
class LatencyConfig(Config):
    """Fixed actuation delay `delay` s (0.02 s = 2 control periods at 100 Hz by default); the simulator
    delays the rotor command by round(delay / dt) control periods."""

    delay: float = 0.02

    def _check(self) -> None:
        self._set("delay", check_number("LatencyConfig", "delay", self.delay))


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
    intensity_spec = IntensitySpec("delay = I s")
    when2fail_default = (0.2, 0.02)
    cli_options = (CliOption("--delay", "delay", float, "actuation delay for --experiment latency (default: the "
                             "scenario's 0.02 s)", metavar="SECONDS"),)

    def plot_panels(self, a, b, view) -> None:
        """Rotor 1's command against its actual speed, and the mean rotor speed."""
        lat = view.disturbances.latency_steps
        k = int(lat[view.trial]) if lat is not None else 0
        for n, rec in view.recs.items():
            line, = a.plot(view.tc, view.np(rec.command[:, view.trial, 0]), lw=1.0, ls="--", label=f"{n} commanded")
            a.plot(view.t, view.np(rec.rotor[:, view.trial, 0]), lw=1.2, color=line.get_color(), label=f"{n} actual")
        view.finish(a, "t [s]", "ω₁ [rad/s]", f"rotor 1: command vs actual (delay {k * view.dt:.3f} s)", fontsize=7)
        view.rotor_mean(b)

    def _sample(self, batch, g, intensity, device, dtype) -> LatencySample:
        delay = self.config.delay if intensity is None else intensity
        return LatencySample(self.name, batch, intensity, torch.full((batch,), delay, device=device, dtype=dtype))
