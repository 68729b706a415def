"""Rotor effectiveness loss/gain (Zhang et al. 2025, AdaptiveQuadBench): each rotor's thrust and drag torque
scale by k_eff,i = 1 + U(−δ, δ) (δ = 0.3 normal; when2fail δ = min(I, max_delta) < 1). Applied to the true
vehicle's `motor_eff` (multiplying the nominal one); the controller's reference model stays nominal."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from torch import Tensor

from diffquad.core.params import QuadParams
from diffquad.scenarios.base import Scenario, ScenarioSample, expand_params, uniform
from diffquad.scenarios.ranges import Config, IntensitySpec, check_number


@dataclass(frozen=True)
class RotorEffConfig(Config):
    """Rotor thrust effectiveness k_eff,i = 1 + U(−delta, delta), independent per rotor; max_delta caps the
    when2fail delta below 1 so every rotor keeps some thrust."""

    delta: float = 0.3
    max_delta: float = 0.99

    def _check(self) -> None:
        self._set("max_delta", check_number("RotorEffConfig", "max_delta", self.max_delta, hi=1.0, hi_open=True))
        self._set("delta", check_number("RotorEffConfig", "delta", self.delta, hi=self.max_delta))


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
    intensity_spec = IntensitySpec("delta = min(I, max_delta): k_eff,i = 1 + U(−delta, delta)")
    when2fail_default = (0.9, 0.1)

    def plot_panels(self, a, b, view) -> None:
        """The trial's rotor effectiveness bars, and every rotor's speed (line style = controller)."""
        k = view.np(view.trials.true_params.motor_eff[view.trial])
        bars = a.bar(np.arange(1, 5), k, color=["C0", "C1", "C2", "C3"])
        a.axhline(1.0, color="k", lw=0.8, ls="--")
        a.bar_label(bars, fmt="%.2f", fontsize=8)
        a.set(xlabel="rotor", ylabel="k_eff", title="rotor effectiveness", xticks=[1, 2, 3, 4])
        styles = ["-", "--", ":", "-."]
        many = len(view.recs) > 2
        for j, (n, rec) in enumerate(view.recs.items()):
            r = view.np(rec.rotor[:, view.trial])
            for i in range(4):
                label = (f"rotor {i + 1}" if j == 0 else None) if many else f"{n} rotor {i + 1}"
                b.plot(view.t, r[:, i], color=f"C{i}", ls=styles[j % 4], lw=1.0, label=label)
        title = "rotor speeds" + (" (line style = controller order)" if many else "")
        view.finish(b, "t [s]", "ω [rad/s]", title, fontsize=7, ncol=2)

    def _sample(self, batch, g, intensity, device, dtype) -> RotorEffSample:
        cfg = self.config
        delta = cfg.delta if intensity is None else min(intensity, cfg.max_delta)
        k = 1.0 + uniform(g, (batch, 4), -delta, delta)
        return RotorEffSample(self.name, batch, intensity, k.to(device, dtype), delta)
