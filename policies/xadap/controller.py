"""`XAdapController`: the deployed xadap controller (outer loop + learned rotor-speed policy with history).

Per control period (dt = the checkpoint's, 0.01 s): the checkpoint's outer loop (`OuterLoop`: drag filter,
integral action and the tilt-prioritised law, `policies.xadap.outer_loop`) turns the reference into a
mass-normalised thrust and body-rate command (its law evaluated, on the CPU, only for the envs that take a new
command this period, as in training: `policies.xadap.step.outer_commands`); the rest is xadap's one step (`policies.xadap.step`, the code
training and the TorchScript export run too): the command held for the checkpoint's `command_every` periods,
the specific force along body z through the Butterworth, the 15 observations, the history, the adaptation
latent refreshed every `latent_every` periods (the checkpoint's; the whole batch at once, so a partial reset of
some envs does not change the schedule), the head and the action mix; the action becomes rotor speeds ω = ω_max
sqrt((a + 1)/2) with ω_max of the reference model (the only vehicle parameter it uses: everything else is
adapted from the history). Every setting is the checkpoint's, i.e. the training's. Output level: rotor speeds.
Batched, any device; the network runs in float32 and the command is returned in the reference model's dtype.
No host syncs per step.
"""

from __future__ import annotations

import os
from typing import ClassVar

import torch

from diffquad.control.controller import ROTOR_SPEEDS, Command, Observation, in_dtype
from diffquad.core.batch import env_mask
from diffquad.core.params import QuadParams
from diffquad.envs.task import action_to_rotor_speeds, rotor_speeds_to_action
from policies.xadap.checkpoint import deployment_settings, load_policy
from policies.xadap.outer_loop import OuterLoop
from policies.xadap.step import XAdapObservation, XAdapStep, outer_commands


class XAdapController:
    """Learned adaptive controller. checkpoint: an `xadap.pt` file (None: the shipped policy); gains: not
    used (must be None: the policy has none); dt must equal the checkpoint's control period. It flies
    exactly what the checkpoint was trained with (outer loop, command hold, latent refresh)."""

    name = "xadap"
    registry_order: ClassVar[int] = 50
    output_level = ROTOR_SPEEDS
    accepts_checkpoint: ClassVar[bool] = True

    def __init__(self, gains=None, dt: float = 0.01, device="cpu", dtype=torch.float32,
                 checkpoint: str | os.PathLike | None = None) -> None:
        if gains is not None:
            raise ValueError("xadap has no gains (it is a learned policy); pass checkpoint=FILE to change it")
        self.policy, self.outer, blob = load_policy(checkpoint)
        self.checkpoint = checkpoint
        if not (isinstance(dt, (int, float)) and abs(float(dt) - float(blob["dt"])) < 1e-9):
            raise ValueError(f"xadap runs at the control period it was trained for ({blob['dt']} s), got dt={dt!r}")
        self.dt = float(dt)
        saved = deployment_settings(blob)
        self.latent_every, self.command_every = saved["latent_every"], saved["command_every"]
        self.accel_cutoff_hz, self.rate_change = saved["accel_cutoff_hz"], saved["rate_change"]
        self.device, self.dtype = torch.device(device), dtype
        self.policy.requires_grad_(False)  # inference builds no autograd graph (inputs that require grad still do)
        self.policy.to(self.device)
        self.step = XAdapStep(self.policy, self.latent_every)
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
            self.observation = XAdapObservation(B, self.dt, p.device, torch.float32, self.command_every,
                                                self.accel_cutoff_hz, self.rate_change)
            self.outer_loop = OuterLoop(self.outer, B, self.dt, p.device, torch.float32)
            self.dtype = p.dtype
            return
        mask = env_mask(env_ids, B, p.device)
        self.omega_max = torch.where(mask, p.omega_max.to(torch.float32), self.omega_max)
        self.step.reset(mask)
        self.k = torch.where(mask, torch.zeros_like(self.k), self.k)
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
        f = obs.specific_force.to(f32)
        thrust, rates = outer_commands(self.outer_loop, self.observation, state32, ref32, f, self.k, self.fresh)
        a0 = rotor_speeds_to_action(obs.rotor_speeds.to(f32), self.omega_max)
        self.prev_action = torch.where(self.fresh[:, None], a0, self.prev_action)
        x = self.observation(state32.omega, f, thrust, rates, self.prev_action, self.k, self.fresh)
        self.fresh = torch.zeros_like(self.fresh)
        a = self.step(x)
        self.prev_action = a
        self.k = self.k + 1
        return Command(rotor_speeds=action_to_rotor_speeds(a, self.omega_max).to(self.dtype))


def export_torchscript(path: str | os.PathLike, checkpoint: str | os.PathLike | None = None) -> str:
    """TorchScript file of the policy with the normaliser and the history inside (`policies.xadap.step.XAdapStep`,
    the step `XAdapController` runs: call it with the 15 observations [B,15] each period, `reset()` between
    episodes; the outer loop and the observation stay outside). Returns the path written."""
    policy, _, blob = load_policy(checkpoint)
    scripted = torch.jit.script(XAdapStep(policy.cpu(), deployment_settings(blob)["latent_every"]))
    scripted.save(str(path))
    return str(path)


__all__ = ["XAdapController", "export_torchscript"]
