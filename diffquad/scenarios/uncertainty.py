"""Model uncertainty: the controller's reference model differs from the (nominal) true vehicle.

After Zhang et al. 2025 (AdaptiveQuadBench), two modes, both relative to the true vehicle:
  uniform: every reference parameter × (1 + U(−r, r)), r = 0.1 (when2fail r = I < 1).
  scaled:  c ~ U(−c_max, c_max) (c_max = 0.3; when2fail c_max = I < 1), a vehicle "scaled" by 1 + c:
           arm × (1+c), mass × (1+c)³, inertia × (1+c)⁵, linear drag × (1+c)², k_t × exp(4.73 c),
           k_τ/k_t × (1+c), ω_max × (1+c), τ_m × (1+c), rotor drag × (1+c); then every parameter × (1 +
           U(−noise, noise)), noise = 0.2. The paper's code fits k_t = 5.385e-8 · exp(4.73 c) as an absolute
           value (≈ 140× off for its own vehicle): we keep the exponent and apply it relative to the true k_t.
Perturbed parameters: mass, inertia diagonal (J_ref,ij = J_ij sqrt(f_i f_j): symmetric, positive definite,
diagonal entries × f_i), arm_length, k_thrust, k_torque, tau_motor, omega_max, drag [3], rotor_drag [3]
(rotor_drag is 0 for the paper's vehicle). Everything else (COM, motor_eff, lift terms) stays nominal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from diffquad.core.params import QuadParams
from diffquad.scenarios.base import CliOption, Scenario, ScenarioSample, expand_params, uniform
from diffquad.scenarios.ranges import Config, IntensitySpec, check_number

#: perturbed parameters and their number of independent factors (drawn in this order)
PERTURBED: dict[str, int] = {
    "mass": 1, "inertia": 3, "arm_length": 1, "k_thrust": 1, "k_torque": 1, "tau_motor": 1, "omega_max": 1,
    "drag": 3, "rotor_drag": 3,
}


UNCERTAINTY_MODES = ("uniform", "scaled")
#: the reference/true ratios drawn in the uncertainty polar chart: (label, field, index or None)
RATIO_FIELDS = (("mass", "mass", None), ("Jxx", "inertia", (0, 0)), ("Jyy", "inertia", (1, 1)),
                ("Jzz", "inertia", (2, 2)), ("arm", "arm_length", None), ("k_t", "k_thrust", None),
                ("k_τ", "k_torque", None), ("τ_m", "tau_motor", None), ("ω_max", "omega_max", None),
                ("k_d,x", "drag", (0,)), ("k_d,y", "drag", (1,)), ("k_d,z", "drag", (2,)))


@dataclass(frozen=True)
class UncertaintyConfig(Config):
    """Model uncertainty of the controller's reference model (the true vehicle stays nominal).

    mode "uniform": every reference parameter × (1 + U(−uniform_range, uniform_range)).
    mode "scaled": scale c ~ U(−c_max, c_max), physical scaling laws (see `uncertainty.py`), then every
    parameter × (1 + U(−noise, noise)); kt_exponent: k_t,ref = k_t,true · exp(kt_exponent · c).
    """

    mode: str = "uniform"
    uniform_range: float = 0.1
    c_max: float = 0.3
    noise: float = 0.2
    kt_exponent: float = 4.73

    def _check(self) -> None:
        if self.mode not in UNCERTAINTY_MODES:
            raise ValueError(f"UncertaintyConfig.mode must be one of {UNCERTAINTY_MODES}, got {self.mode!r}")
        for name in ("uniform_range", "c_max", "noise"):
            self._set(name, check_number("UncertaintyConfig", name, getattr(self, name), hi=1.0, hi_open=True))
        self._set("kt_exponent", check_number("UncertaintyConfig", "kt_exponent", self.kt_exponent, lo=-math.inf))


@dataclass(eq=False)
class UncertaintySample(ScenarioSample):
    """factors: reference / true ratio per parameter ([B] or [B,3]; inertia: of the diagonal entries);
    c [B] the scale (zeros in uniform mode); mode "uniform" | "scaled"."""

    factors: dict[str, Tensor]
    c: Tensor
    mode: str

    def reference_params(self, nominal: QuadParams) -> QuadParams:
        p = expand_params(nominal, self.batch)
        f = {k: v.to(p.device, p.dtype) for k, v in self.factors.items()}
        changes = {k: getattr(p, k) * f[k] for k in PERTURBED if k != "inertia"}
        s = f["inertia"].sqrt()
        changes["inertia"] = p.inertia * s[:, :, None] * s[:, None, :]
        return p.replace(**changes)

    def describe(self) -> dict[str, Tensor]:
        out = {f"ref_ratio_{k}": v for k, v in self.factors.items()}
        out["c"] = self.c
        return out


class UncertaintyScenario(Scenario):
    """Reference-model uncertainty (mode "uniform" or "scaled", see the module docstring)."""

    name = "uncertainty"
    config_cls = UncertaintyConfig
    intensity_spec = IntensitySpec("uniform: range r = I; scaled: c_max = I", upper=1.0, upper_open=True)
    when2fail_default = (0.9, 0.1)
    cli_options = (CliOption("--uncertainty", "mode", str, "model-uncertainty mode for --experiment uncertainty "
                             "(default: uniform)", choices=UNCERTAINTY_MODES),)
    panel_projection = "polar"

    def plot_panels(self, a, b, view) -> None:
        """The mean rotor speed, and a polar chart of reference / true parameter ratios of the trial."""
        tr, trial = view.trials, view.trial
        labels, vals = [], []
        for lab, fld, idx in RATIO_FIELDS:
            true = getattr(tr.true_params, fld)[trial]
            refv = getattr(tr.reference_params, fld)[trial]
            if idx is not None:
                true, refv = true[idx], refv[idx]
            if float(true) != 0:
                labels.append(lab)
                vals.append(float(refv / true))
        ang = np.linspace(0, 2 * math.pi, len(vals), endpoint=False)
        closed = np.r_[ang, ang[:1]]
        b.plot(closed, np.r_[vals, vals[:1]], "C3-o", lw=1.5, ms=3, label="reference / true")
        b.plot(closed, np.ones_like(closed), "k--", lw=1.0, label="true")
        b.set_ylim(0, max(1.2, 1.1 * max(vals)))
        b.set_yticks([0.5, 1.0])
        b.set_xticks(ang)
        b.set_xticklabels(labels, fontsize=8)
        b.set_title("reference model / true parameters", fontsize=10)
        b.legend(fontsize=7, loc="lower left", bbox_to_anchor=(-0.15, -0.15))
        view.rotor_mean(a)

    def _sample(self, batch, g, intensity, device, dtype) -> UncertaintySample:
        cfg = self.config
        shape = lambda k: (batch,) if PERTURBED[k] == 1 else (batch, PERTURBED[k])
        if cfg.mode == "uniform":
            r = cfg.uniform_range if intensity is None else intensity
            c = torch.zeros(batch, device=g.device, dtype=torch.float64)
            factors = {k: 1.0 + uniform(g, shape(k), -r, r) for k in PERTURBED}
        else:
            c_max = cfg.c_max if intensity is None else intensity
            c = uniform(g, (batch,), -c_max, c_max)
            s = 1.0 + c
            e = torch.exp(cfg.kt_exponent * c)
            law = {
                "mass": s**3, "inertia": s[:, None].expand(batch, 3) ** 5, "arm_length": s, "k_thrust": e,
                "k_torque": e * s, "tau_motor": s, "omega_max": s, "drag": s[:, None].expand(batch, 3) ** 2,
                "rotor_drag": s[:, None].expand(batch, 3),
            }
            n = cfg.noise
            factors = {k: law[k] * (1.0 + uniform(g, shape(k), -n, n)) for k in PERTURBED}
        factors = {k: v.to(device, dtype) for k, v in factors.items()}
        return UncertaintySample(self.name, batch, intensity, factors, c.to(device, dtype), cfg.mode)
