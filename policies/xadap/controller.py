"""`XAdapController`: the deployed xadap controller (outer loop + learned rotor-speed policy with history).

Per control period (dt = the checkpoint's, 0.01 s): the tilt-prioritised outer loop turns the reference into
a mass-normalised thrust and body-rate command; the rest is xadap's one step (`policies.xadap.step`, the code
training and the TorchScript export run too): the command held for `outer_every` periods (50 Hz as in the
original), the specific force along body z through the 30 Hz Butterworth, the 12 observations, their rate
command damped by the checkpoint's `rate_damping`, the history, the adaptation latent refreshed every
`latent_every` periods (the checkpoint's; the whole batch at once, so a partial reset of some envs does not
change the schedule), the head and the action mix; the action becomes rotor speeds ω = ω_max sqrt((a + 1)/2)
with ω_max of the reference model (the only vehicle parameter it uses: everything else is adapted from the
history). Where the checkpoint's outer loop has the rate-jitter schedule
(`TiltPrioritizedLoop.tau_rp_jittery`), its roll/pitch time constant follows each env's `RateJitter`. Output
level: rotor speeds. Batched, any device; the network runs in float32 and the command is returned in the
reference model's dtype. No host syncs per step.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import ClassVar

import torch

from diffquad.control.controller import ROTOR_SPEEDS, Command, Observation, in_dtype
from diffquad.control.filters import FirstOrderLowPass
from diffquad.core.batch import env_mask
from diffquad.core.params import QuadParams
from diffquad.core.rotation import quat_rotate
from diffquad.envs.task import action_to_rotor_speeds, rotor_speeds_to_action
from policies.xadap.checkpoint import deployment_settings, load_policy
from policies.xadap.interface import COMMAND_EVERY
from policies.xadap.network import check_rate_damping
from policies.xadap.outer_loop import DEPLOYED_TAU_RP_JITTERY
from policies.xadap.step import XAdapObservation, XAdapStep

#: cut-off of the in-plane specific-force low-pass used by `drag_compensation` (Hz)
DRAG_FILTER_HZ = 5.0
#: anti-windup: the integral term's acceleration is clipped to ± this per axis (m/s²)
MAX_INTEGRAL_ACC = 3.0


class XAdapController:
    """Learned adaptive controller. checkpoint: an `xadap.pt` file (None: the shipped policy); gains: not
    used (must be None: the policy has none); dt must equal the checkpoint's control period;
    drag_compensation (None: the checkpoint's choice): subtract the in-plane specific force the accelerometer
    measures (drag, external force; rotated to world axes, 5 Hz first-order low-pass) from the outer loop's
    acceleration command — the tilt-prioritised loop has no drag model, and on a draggy vehicle it otherwise
    lags a 2.5 m/s circle by ≈ 0.26 m; integral_gain (None: the checkpoint's) k_i (1/s³, world axes): the
    outer loop also cancels k_i ∫(x_d − x) dt (each axis clipped to ± `MAX_INTEGRAL_ACC`), which removes the
    steady offset a constant force or a vehicle the policy misjudges leaves behind a PD loop; jitter_schedule
    (None: the checkpoint's outer loop; False: a fixed τ_rp; True: where the file has no schedule, the shipped
    file's, `DEPLOYED_TAU_RP_JITTERY` over the default band; a band of the policy's own:
    train/jitter_band.py): soften the roll/pitch time constant with the
    measured rate jitter (`RateJitter`, `TiltPrioritizedLoop.scheduled_tau_rp`); rate_damping (None: the
    checkpoint's; a number c ≥ 0 of control periods): the policy is given the roll/pitch rate command Ω_cmd −
    c (Ω_k − Ω_k−1), a derivative term on the body rate it does not observe (`damp_rate_command`; the first
    period after a reset sees no rate change)."""

    name = "xadap"
    registry_order: ClassVar[int] = 50
    output_level = ROTOR_SPEEDS
    accepts_checkpoint: ClassVar[bool] = True

    def __init__(self, gains=None, dt: float = 0.01, device="cpu", dtype=torch.float32,
                 checkpoint: str | os.PathLike | None = None, outer_every: int | None = None,
                 drag_compensation: bool | None = None, integral_gain=None,
                 jitter_schedule: bool | None = None, rate_damping: float | None = None) -> None:
        if gains is not None:
            raise ValueError("xadap has no gains (it is a learned policy); pass checkpoint=FILE to change it")
        self.policy, self.outer, blob = load_policy(checkpoint)
        if jitter_schedule is not None and not isinstance(jitter_schedule, bool):
            raise ValueError(f"xadap jitter_schedule must be None (the checkpoint's), True or False, got {jitter_schedule!r}")
        if jitter_schedule is False:
            self.outer = dataclasses.replace(self.outer, tau_rp_jittery=None)
        elif jitter_schedule and self.outer.tau_rp_jittery is None:
            self.outer = dataclasses.replace(self.outer, tau_rp_jittery=DEPLOYED_TAU_RP_JITTERY)
        self.checkpoint = checkpoint
        if not (isinstance(dt, (int, float)) and abs(float(dt) - float(blob["dt"])) < 1e-9):
            raise ValueError(f"xadap runs at the control period it was trained for ({blob['dt']} s), got dt={dt!r}")
        self.dt = float(dt)
        self.outer_every = COMMAND_EVERY if outer_every is None else int(outer_every)
        saved = deployment_settings(blob)
        self.latent_every = saved["latent_every"]
        self.drag_compensation = saved["drag_compensation"] if drag_compensation is None else bool(drag_compensation)
        ki = saved["integral_gain"] if integral_gain is None else integral_gain
        try:
            self.integral_gain = tuple(float(v) for v in ki)
        except (TypeError, ValueError):
            raise ValueError(f"xadap integral_gain must be three numbers ≥ 0 (1/s³), got {ki!r}") from None
        if len(self.integral_gain) != 3 or not all(0 <= v < float("inf") for v in self.integral_gain):
            raise ValueError(f"xadap integral_gain must be three numbers ≥ 0 (1/s³), got {ki!r}")
        c = saved["rate_damping"] if rate_damping is None else rate_damping
        self.rate_damping = check_rate_damping(c, "xadap rate_damping")
        self.device, self.dtype = torch.device(device), dtype
        self.policy.requires_grad_(False)  # inference builds no autograd graph (inputs that require grad still do)
        self.policy.to(self.device)
        self.step = XAdapStep(self.policy, self.latent_every, self.rate_damping)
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
            self.step.reset()
            self.prev_action = torch.zeros(B, 4, **f32)
            self.k = torch.zeros(B, dtype=torch.long, device=p.device)
            self.fresh = torch.ones(B, dtype=torch.bool, device=p.device)
            self.observation = XAdapObservation(B, self.dt, p.device, torch.float32, self.outer_every)
            self.dist_filter = FirstOrderLowPass(DRAG_FILTER_HZ, self.dt, p.device, torch.float32)
            self.ki = torch.tensor(self.integral_gain, **f32)
            self.integral_limit = MAX_INTEGRAL_ACC / self.ki.clamp_min(1e-9)  # anti-windup bound on ∫e, m s
            self.pos_integral = torch.zeros(B, 3, **f32)  # ∫(x_d − x) dt, m s
            self.jitter = RateJitter(B, self.dt, self.outer.jitter_time_constant, p.device)
            self.dtype = p.dtype
            return
        mask = env_mask(env_ids, B, p.device)
        self.omega_max = torch.where(mask, p.omega_max.to(torch.float32), self.omega_max)
        self.step.reset(mask)
        self.k = torch.where(mask, torch.zeros_like(self.k), self.k)
        self.pos_integral = torch.where(mask[:, None], torch.zeros_like(self.pos_integral), self.pos_integral)
        self.jitter.reset(mask)
        self.fresh = self.fresh | mask

    @property
    def policy_device(self) -> torch.device:
        return next(self.policy.parameters()).device

    @property
    def latent(self) -> torch.Tensor:
        """The adaptation latent [B,8] the policy flies with now."""
        return self.step.z

    def __call__(self, obs: Observation, ref) -> Command:
        if self.batch_size is None:
            raise RuntimeError("XAdapController: call reset(reference_params) before using the controller")
        f32 = torch.float32
        state32, ref32 = in_dtype(obs.state, ref, f32)
        dist = None
        if self.drag_compensation:  # the accelerometer's in-plane specific force (drag, external force), world axes
            f = obs.specific_force.to(f32)
            f_xy = torch.cat((f[:, :2], torch.zeros_like(f[:, 2:])), -1)
            dist = self.dist_filter(quat_rotate(state32.quat, f_xy))
        if any(self.integral_gain):  # integral action: removes the steady offset a misfit vehicle leaves
            lim = self.integral_limit
            self.pos_integral = (self.pos_integral + self.dt * (ref32.pos - state32.pos)).clamp(-lim, lim)
            i_acc = self.ki * self.pos_integral
            dist = -i_acc if dist is None else dist - i_acc
        tau_rp = None  # the loop's fixed roll/pitch time constant unless it is scheduled on the rate jitter
        if self.outer.tau_rp_jittery is not None:
            tau_rp = self.outer.scheduled_tau_rp(self.jitter.update(state32.omega, self.k))
        thrust, rates = self.outer(state32, ref32, dist, tau_rp)
        a0 = rotor_speeds_to_action(obs.rotor_speeds.to(f32), self.omega_max)
        self.prev_action = torch.where(self.fresh[:, None], a0, self.prev_action)
        x = self.observation(state32.omega, obs.specific_force.to(f32), thrust, rates, self.prev_action, self.k,
                             self.fresh)
        self.fresh = torch.zeros_like(self.fresh)
        a = self.step(x)
        self.prev_action = a
        self.k = self.k + 1
        return Command(rotor_speeds=action_to_rotor_speeds(a, self.omega_max).to(self.dtype))


class RateJitter:
    """Per-env RMS second difference of the roll/pitch body rate over one control period (rad/s): an
    exponential moving average (time constant `time_constant` s) of ‖Ω_xy,k − 2 Ω_xy,k−1 + Ω_xy,k−2‖², from
    the third period after an env's reset on (0 before). Smooth manoeuvres barely move it; rotor-speed noise
    that the motors' lag carries over several periods does (the figures measured per case are in
    `policies.xadap.outer_loop`'s docstring). It drives the roll/pitch time-constant schedule of
    `TiltPrioritizedLoop.scheduled_tau_rp`. No host syncs."""

    def __init__(self, batch: int, dt: float, time_constant: float, device) -> None:
        f32 = {"device": device, "dtype": torch.float32}
        self.alpha = 1.0 - math.exp(-dt / time_constant)
        self.last = torch.zeros(batch, 2, **f32)
        self.before_last = torch.zeros(batch, 2, **f32)
        self.mean_square = torch.zeros(batch, **f32)

    def reset(self, mask: torch.Tensor) -> None:
        """Forget the envs of the bool mask [B] (their jitter reads 0 again)."""
        self.mean_square = torch.where(mask, torch.zeros_like(self.mean_square), self.mean_square)

    def update(self, omega: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        """Take body rates omega [B,3] (rad/s) at the envs' period index `steps` [B] (0 at reset); the jitter [B]."""
        w = omega[:, :2].clone()
        d2 = w - 2.0 * self.last + self.before_last
        new = self.mean_square.lerp(d2.square().sum(-1), self.alpha)
        self.mean_square = torch.where(steps >= 2, new, self.mean_square)
        self.before_last, self.last = self.last, w
        return self.mean_square.sqrt()


def export_torchscript(path: str | os.PathLike, checkpoint: str | os.PathLike | None = None) -> str:
    """TorchScript file of the policy with the normaliser, the rate damping and the history inside
    (`policies.xadap.step.XAdapStep`, the step `XAdapController` runs: call it with the 12 observations [B,12] each period, `reset()` between episodes).
    Returns the path written."""
    policy, _, blob = load_policy(checkpoint)
    settings = deployment_settings(blob)
    scripted = torch.jit.script(XAdapStep(policy.cpu(), settings["latent_every"], settings["rate_damping"]))
    scripted.save(str(path))
    return str(path)


__all__ = ["XAdapController", "export_torchscript"]
