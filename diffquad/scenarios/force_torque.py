"""Constant external force (world frame, at the COM) and torque (body frame) switched on and off.

After Zhang et al. 2025 (AdaptiveQuadBench): a constant vector, switched 1–4 times in [0.5, 4.5] s, starting
off. Unlike the paper's code (each component U(0, max), i.e. the positive octant) the direction is uniform
on the sphere and the magnitude U(0, max) (normal mode) or exactly I (when2fail).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from diffquad.core.disturbance import Disturbances, schedule_active
from diffquad.core.params import QuadParams
from diffquad.scenarios.aqb_sampling import octant_vectors
from diffquad.scenarios.base import (
    Scenario,
    ScenarioSample,
    check_dt,
    expand_params,
    sample_switch_times,
    uniform,
    unit_vectors,
)
from diffquad.scenarios.ranges import Config, IntensitySpec, Range, SwitchConfig, check_range


#: `ForceConfig.variant` / `TorqueConfig.variant` choices
VECTOR_VARIANTS = ("direction", "octant")


@dataclass(frozen=True)
class ForceConfig(Config):
    """External force at the COM, world frame: variant "direction" (default): direction uniform on the
    sphere, magnitude U(magnitude) N (when2fail: exactly I); "octant" (the paper's code): each component
    U(magnitude) N, i.e. the positive octant (when2fail: every component I)."""

    magnitude: Range = (0.0, 1.0)
    switch: SwitchConfig = field(default_factory=SwitchConfig)
    variant: str = "direction"

    def _check(self) -> None:
        self._set("magnitude", check_range(type(self).__name__, "magnitude", self.magnitude))
        if self.variant not in VECTOR_VARIANTS:
            raise ValueError(f"{type(self).__name__}.variant must be one of {VECTOR_VARIANTS}, got {self.variant!r}")


@dataclass(frozen=True)
class TorqueConfig(ForceConfig):
    """External torque, body frame: direction uniform on the sphere, magnitude U(magnitude) N m."""

    magnitude: Range = (0.0, 0.1)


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
    intensity_spec = IntensitySpec("force magnitude = exactly I N, random direction (schedule as in normal mode)")
    when2fail_default = (5.0, 1.0)
    #: the vector's unit and frame (for plots)
    unit_frame = ("N", "world")

    def _vector_and_switch(self, d: Disturbances) -> tuple[Tensor, Tensor]:
        return d.force, d.force_switch

    def plot_panels(self, a, b, view) -> None:
        """The applied vector over time (zero while switched off), and the mean rotor speed."""
        vec, sw = self._vector_and_switch(view.disturbances)
        tt = torch.as_tensor(view.t, dtype=vec.dtype, device=vec.device)
        on = schedule_active(sw[view.trial:view.trial + 1].expand(len(view.t), -1), tt)
        v = view.np(vec[view.trial])[None, :] * view.np(on)[:, None]
        unit, frame = self.unit_frame
        for i, c in enumerate("xyz"):
            a.plot(view.t, v[:, i], lw=1.2, label=f"{self.name[0]}_{c}")
        a.plot(view.t, np.linalg.norm(v, axis=-1), "k", lw=1.3, label="norm")
        view.finish(a, "t [s]", f"[{unit}]", f"external {self.name} ({frame} frame)")
        view.rotor_mean(b)

    def _sample(self, batch, g, intensity, device, dtype) -> VectorSample:
        cfg = self.config
        if cfg.variant == "octant":
            vector = (octant_vectors(g, batch, cfg.magnitude[1], cfg.magnitude[0]) if intensity is None else
                      torch.full((batch, 3), intensity, device=g.device, dtype=torch.float64))
        else:
            direction = unit_vectors(g, batch)
            if intensity is None:
                mag = uniform(g, (batch,), *cfg.magnitude)
            else:
                mag = torch.full((batch,), intensity, device=g.device, dtype=torch.float64)
            vector = direction * mag[:, None]
        switch, count = sample_switch_times(batch, g, cfg.switch)
        return VectorSample(self.name, batch, intensity, vector.to(device, dtype), switch.to(device, dtype),
                            count.to(device))


class TorqueScenario(ForceScenario):
    """External torque: direction uniform on the sphere, magnitude U(config.magnitude) N m, body frame."""

    name = "torque"
    config_cls = TorqueConfig
    intensity_spec = IntensitySpec("torque magnitude = exactly I N m, random direction (schedule as in normal mode)")
    when2fail_default = (0.5, 0.1)
    unit_frame = ("N m", "body")

    def _vector_and_switch(self, d: Disturbances) -> tuple[Tensor, Tensor]:
        return d.torque, d.torque_switch
