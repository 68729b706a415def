"""Point-mass payload attached and detached on a schedule (Zhang et al. 2025, AdaptiveQuadBench).

Mass = mass_ratio × vehicle mass; attach point = offset_rel × arm length (body axes, from the body-frame
origin), each component U(−0.2, 0.2) by default. The payload is off at t = 0, attached at the first switch,
detached at the second, and so on. It is not part of `true_params`: `QuadSim` attaches it per
`Disturbances.payload_switch` (mass, COM and inertia via `attach_point_mass`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.scenarios.base import (
    Scenario,
    ScenarioSample,
    check_dt,
    expand_params,
    sample_switch_times,
    uniform,
)
from diffquad.scenarios.ranges import PayloadConfig


@dataclass(eq=False)
class PayloadSample(ScenarioSample):
    """mass_ratio [B] (payload / vehicle mass); offset_rel [B,3] (attach point / arm length, body axes);
    switch [B,K] s (+inf padded); count [B]."""

    mass_ratio: Tensor
    offset_rel: Tensor
    switch: Tensor
    count: Tensor

    def disturbances(self, nominal: QuadParams, dt: float) -> Disturbances:
        p = expand_params(nominal, self.batch)
        check_dt(dt)
        ratio = self.mass_ratio.to(p.device, p.dtype)
        offset = self.offset_rel.to(p.device, p.dtype) * p.arm_length[:, None]
        return Disturbances(
            payload_mass=ratio * p.mass, payload_offset=offset, payload_switch=self.switch.to(p.device, p.dtype)
        )

    def describe(self) -> dict[str, Tensor]:
        return {"payload_mass_ratio": self.mass_ratio, "payload_offset_rel": self.offset_rel,
                "n_switches": self.count, "switch_times": self.switch}


class PayloadScenario(Scenario):
    """Payload of U(config.mass_ratio) × vehicle mass (when2fail: exactly I × vehicle mass)."""

    name = "payload"
    config_cls = PayloadConfig

    def _sample(self, batch, g, intensity, device, dtype) -> PayloadSample:
        cfg = self.config
        if intensity is None:
            ratio = uniform(g, (batch,), *cfg.mass_ratio)
        else:
            ratio = torch.full((batch,), intensity, device=g.device, dtype=torch.float64)
        offset = uniform(g, (batch, 3), -cfg.offset, cfg.offset)
        switch, count = sample_switch_times(batch, g, cfg.switch)
        return PayloadSample(
            self.name, batch, intensity, ratio.to(device, dtype), offset.to(device, dtype),
            switch.to(device, dtype), count.to(device),
        )
