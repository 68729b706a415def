"""Constant external force (world frame, at the COM) and torque (body frame) switched on and off.

After Zhang et al. 2025 (AdaptiveQuadBench): a constant vector, switched 1–4 times in [0.5, 4.5] s, starting
off. Unlike the paper's code (each component U(0, max), i.e. the positive octant) the direction is uniform
on the sphere and the magnitude U(0, max) (normal mode) or exactly I (when2fail).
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
    unit_vectors,
)
from diffquad.scenarios.ranges import ForceConfig, TorqueConfig


@dataclass(eq=False)
class VectorSample(ScenarioSample):
    """vector [B,3] (N world for "force", N m body for "torque"); switch [B,K] s (+inf padded);
    count [B] number of switches."""

    vector: Tensor
    switch: Tensor
    count: Tensor

    def disturbances(self, nominal: QuadParams, dt: float) -> Disturbances:
        p = expand_params(nominal, self.batch)
        check_dt(dt)
        v = self.vector.to(p.device, p.dtype)
        sw = self.switch.to(p.device, p.dtype)
        if self.name == "force":
            return Disturbances(force=v, force_switch=sw)
        return Disturbances(torque=v, torque_switch=sw)

    def describe(self) -> dict[str, Tensor]:
        n = self.name
        return {n: self.vector, f"{n}_magnitude": self.vector.norm(dim=-1), "n_switches": self.count,
                "switch_times": self.switch}


class ForceScenario(Scenario):
    """External force: direction uniform on the sphere, magnitude U(config.magnitude) N, world frame."""

    name = "force"
    config_cls = ForceConfig

    def _sample(self, batch, g, intensity, device, dtype) -> VectorSample:
        cfg = self.config
        direction = unit_vectors(g, batch)
        if intensity is None:
            mag = uniform(g, (batch,), *cfg.magnitude)
        else:
            mag = torch.full((batch,), intensity, device=g.device, dtype=torch.float64)
        switch, count = sample_switch_times(batch, g, cfg.switch)
        return VectorSample(
            self.name, batch, intensity, (direction * mag[:, None]).to(device, dtype),
            switch.to(device, dtype), count.to(device),
        )


class TorqueScenario(ForceScenario):
    """External torque: direction uniform on the sphere, magnitude U(config.magnitude) N m, body frame."""

    name = "torque"
    config_cls = TorqueConfig
