"""`XAdapController`: the deployed xadap controller (outer loop + learned rotor-speed policy with history).

Per control period (dt = the checkpoint's, 0.01 s): the tilt-prioritised outer loop turns the reference into
a mass-normalised thrust and body-rate command (held for `outer_every` periods: 50 Hz as in the original);
the specific force along body z goes through the 30 Hz Butterworth; the 12 observations
(`diffquad.envs.task.policy_observation`) are appended to the history; the adaptation latent is recomputed
from the history every `latent_every` periods (the checkpoint's; the whole batch at once, so a partial reset
of some envs does not change the schedule) and held in between; the policy's action becomes
rotor speeds ω = ω_max sqrt((a + 1)/2) with ω_max of the reference model (the only vehicle parameter it uses:
everything else is adapted from the history). Output level: rotor speeds. Batched, any device; the network
runs in float32 and the command is returned in the reference model's dtype. No host syncs per step.
"""

from __future__ import annotations

import os
from typing import ClassVar

import torch

from diffquad.control.controller import ROTOR_SPEEDS, Command, Observation
from diffquad.control.filters import ButterworthLowPass, FirstOrderLowPass
from diffquad.core.batch import env_mask
from diffquad.core.params import QuadParams
from diffquad.core.rotation import quat_rotate
from diffquad.core.state import QuadState

#: cut-off of the in-plane specific-force low-pass used by `drag_compensation` (Hz)
DRAG_FILTER_HZ = 5.0
from diffquad.envs.task import (
    OBS_DIM,
    TaskConfig,
    action_to_rotor_speeds,
    apply_mix,
    policy_observation,
    rotor_speeds_to_action,
)
from policies.xadap.checkpoint import load_policy


class XAdapController:
    """Learned adaptive controller. checkpoint: an `xadap.pt` file (None: the shipped policy); gains: not
    used (must be None: the policy has none); dt must equal the checkpoint's control period;
    drag_compensation (None: the checkpoint's choice): subtract the in-plane specific force the accelerometer
    measures (drag, external force; rotated to world axes, 5 Hz first-order low-pass) from the outer loop's
    acceleration command — the tilt-prioritised loop has no drag model, and on a draggy vehicle it otherwise
    lags a 2.5 m/s circle by ≈ 0.26 m."""

    name = "xadap"
    registry_order: ClassVar[int] = 50
    output_level = ROTOR_SPEEDS
    accepts_checkpoint: ClassVar[bool] = True

    def __init__(self, gains=None, dt: float = 0.01, device="cpu", dtype=torch.float32,
                 checkpoint: str | os.PathLike | None = None, outer_every: int | None = None,
                 drag_compensation: bool | None = None) -> None:
        if gains is not None:
            raise ValueError("xadap has no gains (it is a learned policy); pass checkpoint=FILE to change it")
        self.policy, self.outer, blob = load_policy(checkpoint)
        self.checkpoint = checkpoint
        if not (isinstance(dt, (int, float)) and abs(float(dt) - float(blob["dt"])) < 1e-9):
            raise ValueError(f"xadap runs at the control period it was trained for ({blob['dt']} s), got dt={dt!r}")
        self.dt = float(dt)
        self.outer_every = TaskConfig().command_every if outer_every is None else int(outer_every)
        self.latent_every = int(blob.get("latent_every", 1))
        self.drag_compensation = bool(blob.get("drag_compensation", False)) if drag_compensation is None \
            else bool(drag_compensation)
        self.device, self.dtype = torch.device(device), dtype
        self.policy.to(self.device)
        self.history_len = self.policy.history
        self.batch_size: int | None = None

    def reset(self, reference_params: QuadParams, env_ids=None) -> None:
        """(Re)start the given envs (None: all) with the reference model (only its ω_max is used)."""
        p = reference_params
        B = p.batch_size
        if self.batch_size != B or env_ids is None or self.policy_device != p.device:
            self.device = p.device
            self.policy.to(p.device)
            self.batch_size = B
            f32 = {"device": p.device, "dtype": torch.float32}
            self.omega_max = p.omega_max.to(**f32)
            self.history = torch.zeros(B, self.history_len, OBS_DIM, **f32)
            self.prev_action = torch.zeros(B, 4, **f32)
            self.thrust_cmd = torch.zeros(B, **f32)
            self.rate_cmd = torch.zeros(B, 3, **f32)
            self.k = torch.zeros(B, dtype=torch.long, device=p.device)
            self.fresh = torch.ones(B, dtype=torch.bool, device=p.device)
            self.filter = ButterworthLowPass(TaskConfig().accel_cutoff_hz, self.dt, p.device, torch.float32)
            self.latent, self.k_all = None, 0
            self.dist_filter = FirstOrderLowPass(DRAG_FILTER_HZ, self.dt, p.device, torch.float32)
            self.dtype = p.dtype
            return
        mask = env_mask(env_ids, B, p.device)
        self.omega_max = torch.where(mask, p.omega_max.to(torch.float32), self.omega_max)
        self.history = torch.where(mask[:, None, None], torch.zeros_like(self.history), self.history)
        self.k = torch.where(mask, torch.zeros_like(self.k), self.k)
        self.fresh = self.fresh | mask
        self.filter.reset(mask)

    @property
    def policy_device(self) -> torch.device:
        return next(self.policy.parameters()).device

    def __call__(self, obs: Observation, ref) -> Command:
        if self.batch_size is None:
            raise RuntimeError("XAdapController: call reset(reference_params) before using the controller")
        f32 = torch.float32
        s = obs.state
        state32 = s if s.pos.dtype == f32 else QuadState.unchecked(*(t.to(f32) for t in s.as_tuple()))
        ref32 = _ref_to(ref, f32)
        dist = None
        if self.drag_compensation:  # the accelerometer's in-plane specific force (drag, external force), world axes
            f = obs.specific_force.to(f32)
            f_xy = torch.cat((f[:, :2], torch.zeros_like(f[:, 2:])), -1)
            dist = self.dist_filter(quat_rotate(state32.quat, f_xy))
        thrust, rates = self.outer(state32, ref32, dist)
        update = ((self.k % self.outer_every) == 0) | self.fresh
        self.thrust_cmd = torch.where(update, thrust, self.thrust_cmd)
        self.rate_cmd = torch.where(update[:, None], rates, self.rate_cmd)
        a0 = rotor_speeds_to_action(obs.rotor_speeds.to(f32), self.omega_max)
        self.prev_action = torch.where(self.fresh[:, None], a0, self.prev_action)
        self.fresh = torch.zeros_like(self.fresh)
        accel_z = self.filter(obs.specific_force[:, 2:3].to(f32))[:, 0]
        x = policy_observation(state32.omega, accel_z, self.rate_cmd, self.thrust_cmd, self.prev_action)
        self.history = torch.cat((self.history[:, 1:], x[:, None]), 1)
        with torch.no_grad():
            if self.latent is None or bool(self.k_all % self.latent_every == 0):
                self.latent = self.policy.latent(self.history)  # the vehicle estimate: refreshed every few periods
            a = apply_mix(self.policy.output(x, self.latent), self.policy.mix)
        self.k_all += 1
        self.prev_action = a
        self.k = self.k + 1
        return Command(rotor_speeds=action_to_rotor_speeds(a, self.omega_max).to(self.dtype))


def _ref_to(ref, dtype):
    """The reference flat outputs (a `FlatRef`) in `dtype`."""
    if ref.pos.dtype == dtype:
        return ref
    return ref.map(lambda t: t.to(dtype))


def export_torchscript(path: str | os.PathLike, checkpoint: str | os.PathLike | None = None) -> str:
    """TorchScript file of the policy with the normaliser and the history inside (`StatefulXAdap`: call it with
    the 12 observations [B,12] each period, `reset()` between episodes). Returns the path written."""
    from policies.xadap.network import StatefulXAdap

    policy, _, blob = load_policy(checkpoint)
    scripted = torch.jit.script(StatefulXAdap(policy.cpu(), int(blob.get("latent_every", 1))))
    scripted.save(str(path))
    return str(path)


__all__ = ["XAdapController", "export_torchscript"]
