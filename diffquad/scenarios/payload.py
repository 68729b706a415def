"""Point-mass payload attached and detached on a schedule (Zhang et al. 2025, AdaptiveQuadBench).

Mass = mass_ratio × vehicle mass; attach point = offset_rel × arm length (body axes, from the body-frame
origin), each component U(−0.2, 0.2) by default. The payload is off at t = 0, attached at the first switch,
detached at the second, and so on. It is not part of `true_params`: `QuadSim` attaches it per
`Disturbances.payload_switch` (mass, COM and inertia via `attach_point_mass`).
"""

from __future__ import annotations

import math

from dataclasses import dataclass, field

import torch
from torch import Tensor

from diffquad.core.disturbance import Disturbances, schedule_active
from diffquad.core.params import QuadParams
from diffquad.scenarios.base import (
    Scenario,
    ScenarioSample,
    check_dt,
    expand_params,
    sample_switch_times,
    uniform,
)
from diffquad.scenarios.ranges import Config, IntensitySpec, Range, SwitchConfig, check_number, check_range


@dataclass(frozen=True)
class PayloadConfig(Config):
    """Point-mass payload: mass_ratio × vehicle mass (kg/kg); offset: each body-axis component of the attach
    point U(−offset, offset) × arm length (from the body-frame origin); switch: attach/detach schedule;
    max_ratio caps the when2fail ratio, min(I, max_ratio) (default no cap; the paper's code caps it at 2)."""

    mass_ratio: Range = (0.0, 0.5)
    offset: float = 0.2
    switch: SwitchConfig = field(default_factory=SwitchConfig)
    max_ratio: float = math.inf

    def _check(self) -> None:
        self._set("mass_ratio", check_range("PayloadConfig", "mass_ratio", self.mass_ratio))
        self._set("offset", check_number("PayloadConfig", "offset", self.offset))
        if not (float(self.max_ratio) >= 0):
            raise ValueError(f"PayloadConfig.max_ratio must be ≥ 0, got {self.max_ratio!r}")
        self._set("max_ratio", float(self.max_ratio))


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
    intensity_spec = IntensitySpec("payload mass ratio = min(I, max_ratio) (offset and schedule as in normal "
                                   "mode)")
    when2fail_default = (2.0, 0.5)

    def plot_panels(self, a, b, view) -> None:
        """Top view of the payload's attach point on the airframe, and its mass ratio over time."""
        tr, d, trial = view.trials, view.disturbances, view.trial
        hubs = view.np(tr.nominal.rotor_positions()[0])
        for i in range(4):
            a.plot([0, hubs[i, 0]], [0, hubs[i, 1]], "k-", lw=2)
            a.add_patch(view.circle(hubs[i, :2], 0.35 * float(tr.nominal.arm_length[0])))
        off = view.np(d.payload_offset[trial])
        ratio = float(d.payload_mass[trial] / tr.nominal.mass[0])
        a.plot([off[0]], [off[1]], "o", color="C3", ms=6 + 20 * min(ratio, 1.0),
               label=f"payload at ({off[0]:.3f}, {off[1]:.3f}, {off[2]:.3f}) m")
        a.set(xlabel="x_body [m]", ylabel="y_body [m]", title="payload location (body frame, top view)")
        a.set_aspect("equal", adjustable="datalim")
        a.legend(fontsize=8, loc="lower right")
        a.grid(True, alpha=0.3)
        tt = torch.as_tensor(view.t, dtype=d.payload_switch.dtype, device=d.payload_switch.device)
        on = view.np(schedule_active(d.payload_switch[trial:trial + 1].expand(len(view.t), -1), tt))
        b.step(view.t, ratio * on, where="post", color="C3", lw=1.5)
        b.set(xlabel="t [s]", ylabel="m_payload / m", title="payload mass ratio", ylim=(-0.02, max(ratio, 0.05) * 1.2))
        b.grid(True, alpha=0.3)

    def _sample(self, batch, g, intensity, device, dtype) -> PayloadSample:
        cfg = self.config
        if intensity is None:
            ratio = uniform(g, (batch,), *cfg.mass_ratio)
        else:
            ratio = torch.full((batch,), min(intensity, cfg.max_ratio), device=g.device, dtype=torch.float64)
        offset = uniform(g, (batch, 3), -cfg.offset, cfg.offset)
        switch, count = sample_switch_times(batch, g, cfg.switch)
        return PayloadSample(
            self.name, batch, intensity, ratio.to(device, dtype), offset.to(device, dtype),
            switch.to(device, dtype), count.to(device),
        )
