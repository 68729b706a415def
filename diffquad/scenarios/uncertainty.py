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

from dataclasses import dataclass

import torch
from torch import Tensor

from diffquad.core.params import QuadParams
from diffquad.scenarios.base import Scenario, ScenarioSample, expand_params, uniform
from diffquad.scenarios.ranges import UncertaintyConfig

#: perturbed parameters and their number of independent factors (drawn in this order)
PERTURBED: dict[str, int] = {
    "mass": 1, "inertia": 3, "arm_length": 1, "k_thrust": 1, "k_torque": 1, "tau_motor": 1, "omega_max": 1,
    "drag": 3, "rotor_drag": 3,
}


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
