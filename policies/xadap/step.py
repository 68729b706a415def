"""The one definition of xadap's control step, shared by training, `XAdapController` and the TorchScript export.

Per control period:
  0. `policies.xadap.outer_loop.OuterLoop`: the outer loop (drag filter, integral, tilt-prioritised law) turns
     the reference into a mass-normalised thrust and body-rate command — the same object in training
     (`TaskObserver`) and deployment (`XAdapController`).
  1. `XAdapObservation`: that command is held for `command_every` periods (refreshed on an env's first period
     after a reset), the specific force along body z goes through the `ACCEL_CUTOFF_HZ` Butterworth, and the
     15 observations are assembled (`policy_observation`, with the previous per-rotor action and the body
     rates' change ΔΩ). `QuadTask` builds its "policy" group with it (through `task_spec`), `XAdapController`
     its policy input.
  2. `XAdapStep` (an `nn.Module`, TorchScript-compatible: it is what `export_torchscript` scripts): the
     history (the adaptation encoder's per-step
     embeddings, each observation embedded once, in a ring buffer of the history length), the latent
     refreshed every `latent_every` calls (the whole batch together) and held between, the head and the action
     mix → per-rotor actions a ∈ [−1, 1] (deterministic). ω = ω_max sqrt((a + 1)/2) gives rotor speeds
     (`diffquad.envs.task.action_to_rotor_speeds`).
Both are differentiable: nothing inside runs under `no_grad`, and when gradients flow (an input or a weight
requires grad) the history is updated out of place; without them it is written in place (no copy per step),
with the same values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor, nn

from diffquad.control.filters import ButterworthLowPass
from diffquad.core.constants import GRAVITY
from diffquad.envs.spec import PolicySpec
from policies.xadap.interface import (
    ACCEL_CUTOFF_HZ,
    COMMAND_EVERY,
    NUM_ACTIONS,
    OBS_DIM,
    PRIV_DIM,
    apply_mix,
    mix_actions,
    policy_observation,
    privileged_vector,
)
from policies.xadap.network import LATENT_DIM, XAdapPolicy
from policies.xadap.outer_loop import OuterLoop, TiltPrioritizedLoop, restore_filter


class XAdapObservation:
    """Stateful builder of the 15 observations of a batch of B envs (step 1 of the module docstring); dt: the
    control period (s). `thrust_cmd` [B] (m/s²) and `rate_cmd` [B,3] (rad/s, body) are the held commands,
    `prev_omega` [B,3] the body rates of the last call. rate_change False: the ΔΩ inputs are held at 0 (the
    observation keeps its 15 columns, so one network shape serves both)."""

    def __init__(self, batch: int, dt: float, device=None, dtype=torch.float32, command_every: int = COMMAND_EVERY,
                 accel_cutoff_hz: float = ACCEL_CUTOFF_HZ, rate_change: bool = True) -> None:
        if isinstance(command_every, bool) or not isinstance(command_every, int) or command_every < 1:
            raise ValueError(f"command_every must be an integer ≥ 1 (control periods), got {command_every!r}")
        if not isinstance(rate_change, bool):
            raise ValueError(f"rate_change must be True or False, got {rate_change!r}")
        self.command_every, self.rate_change = command_every, rate_change
        self.thrust_cmd = torch.zeros(batch, device=device, dtype=dtype)
        self.rate_cmd = torch.zeros(batch, 3, device=device, dtype=dtype)
        self.prev_omega = torch.zeros(batch, 3, device=device, dtype=dtype)
        self.filter = ButterworthLowPass(accel_cutoff_hz, dt, device, dtype)

    def __call__(self, omega: Tensor, specific_force: Tensor, thrust: Tensor, rates: Tensor, prev_action: Tensor,
                 steps: Tensor, fresh: Tensor) -> Tensor:
        """Observations [B,15] from the body rates omega [B,3] (rad/s), the specific force [B,3] (m/s², body),
        the outer loop's command now (thrust [B] m/s², rates [B,3] rad/s), the previous per-rotor action [B,4],
        each env's period index since its reset `steps` [B] and `fresh` [B] bool (its first period since a
        reset: the command is taken, the filter starts at steady state and ΔΩ is 0)."""
        update = ((steps % self.command_every) == 0) | fresh
        self.thrust_cmd = torch.where(update, thrust, self.thrust_cmd)
        self.rate_cmd = torch.where(update[:, None], rates, self.rate_cmd)
        self.filter.reset(fresh)
        accel_z = self.filter(specific_force[:, 2:3])[:, 0]
        change = torch.where(fresh[:, None] | (not self.rate_change), torch.zeros_like(omega), omega - self.prev_omega)
        self.prev_omega = omega.clone()
        return policy_observation(omega, accel_z, self.rate_cmd, self.thrust_cmd, prev_action, change)

    def state(self) -> tuple:
        """The per-env state (to restore rows with `restore`)."""
        return self.thrust_cmd, self.rate_cmd, self.prev_omega, self.filter.state, self.filter._fresh

    def restore(self, saved: tuple, keep: Tensor) -> None:
        """Put back the `saved` state of the envs where the bool mask `keep` [B] is set."""
        self.thrust_cmd = torch.where(keep, saved[0], self.thrust_cmd)
        self.rate_cmd = torch.where(keep[:, None], saved[1], self.rate_cmd)
        self.prev_omega = torch.where(keep[:, None], saved[2], self.prev_omega)
        self.filter.state, self.filter._fresh = restore_filter(saved[3:], (self.filter.state, self.filter._fresh), keep)


def outer_commands(outer: OuterLoop, obs: XAdapObservation, state, ref, specific_force: Tensor, steps: Tensor,
                   fresh: Tensor) -> tuple[Tensor, Tensor]:
    """The outer loop's (thrust [B], rates [B,3]) for `obs` to hold (`XAdapObservation.__call__`'s thrust and
    rates): the loop advances its filter and integrals for every env, and on the CPU evaluates its law only for
    the envs that take a new command this period (period index `steps` [B] a multiple of the hold, or `fresh`),
    the others keeping the held command (which the observation keeps anyway); on a GPU every env (no host sync),
    the hold picks. Both give the same observation."""
    if state.pos.device.type != "cpu":
        return outer(state, ref, specific_force, fresh)
    sel = (((steps % obs.command_every) == 0) | fresh).nonzero().squeeze(-1)
    t_new, r_new = outer(state, ref, specific_force, fresh, sel)
    return obs.thrust_cmd.index_copy(0, sel, t_new), obs.rate_cmd.index_copy(0, sel, r_new)


class XAdapStep(nn.Module):
    """Step 2 of the module docstring: `forward(obs [B,15])` → per-rotor actions a [B,4] in [−1, 1] (the head's
    output u [B,4] stays in `u`, the latent [B,8] in `z`). `reset(mask)`: the envs of the bool mask [B] start
    afresh (empty history); `reset()`: every env, the latent schedule included (a new batch size does the
    same). latent_every: the latent's refresh period (calls ≥ 1)."""

    def __init__(self, policy: XAdapPolicy, latent_every: int = 1) -> None:
        super().__init__()
        if isinstance(latent_every, bool) or not isinstance(latent_every, int) or latent_every < 1:
            raise ValueError(f"latent_every must be an integer ≥ 1 (control periods), got {latent_every!r}")
        self.policy = policy
        self.history_len = policy.history
        self.latent_every = latent_every
        self.obs_dim = OBS_DIM
        # ring [B, C, H], channel-major (the adaptation encoder's Conv1d layout): slot pos is the one the next
        # step overwrites, so the window oldest first is slots pos … H−1 then 0 … pos−1 (`window`)
        self.ring = torch.zeros(0, policy.channels, policy.history)
        self.empty = torch.zeros(policy.channels)
        self.pos = 0
        self.calls = 0
        self.z = torch.zeros(0, LATENT_DIM)
        self.u = torch.zeros(0, NUM_ACTIONS)

    @torch.jit.export
    def reset(self, mask: Optional[Tensor] = None) -> None:
        if mask is None:
            self.ring = torch.zeros(0, self.ring.shape[1], self.history_len)
            self.calls = 0
            return
        if self.ring.shape[0] == mask.shape[0]:
            self.ring = torch.where(mask[:, None, None], self.empty[None, :, None], self.ring)

    @torch.jit.export
    def window(self) -> Tensor:
        """The embedded history [B, C, H], oldest step first (a copy)."""
        pos = self.pos
        return torch.cat((self.ring[:, :, pos:], self.ring[:, :, :pos]), 2)

    def forward(self, obs: Tensor) -> Tensor:
        B, H = obs.shape[0], self.history_len
        if self.ring.shape[0] != B or self.ring.dtype != obs.dtype or self.ring.device != obs.device:
            # the embedding of a zero observation: what an empty history slot holds
            self.empty = self.policy.embed(torch.zeros(1, self.obs_dim, dtype=obs.dtype, device=obs.device))[0]
            self.ring = self.empty[None, :, None].expand(B, self.empty.shape[0], H).contiguous()
            self.pos = 0
            self.calls = 0
        x = self.policy.normalizer(obs)
        e = self.policy.adaptation.embed(x)
        pos = self.pos
        if e.requires_grad or self.ring.requires_grad:  # out of place: autograd keeps every step's window
            self.ring = self.ring.index_copy(2, torch.tensor([pos], device=obs.device), e[:, :, None])
        else:
            self.ring[:, :, pos] = e
        self.pos = (pos + 1) % H
        if self.calls % self.latent_every == 0:  # the vehicle estimate from the last H steps
            self.z = self.policy.adaptation.from_embedded(self.window())
        self.calls += 1
        self.u = self.policy.output_normalized(x, self.z)
        return apply_mix(self.u, self.policy.mix)


@dataclass(frozen=True)
class CommandConfig:
    """The commands xadap trains on. command_every: the outer loop's hold (control periods); accel_cutoff_hz:
    the observation's specific-force low-pass (Hz). rate_command_*: in a share of the episodes the first
    `rate_command_s` seconds fly a random constant command instead of the outer loop's — body rates ~ N(0,
    rate_command_std) rad/s (clipped to ±2σ: at most ≈ 80° of tilt) and a mass-normalised thrust ~ N(mean,
    std) m/s² (clipped to [0.5 g, 1.5 g]); the statistics are those implied by the original xadap's
    observation normaliser — so the policy tracks rate and thrust commands beyond what trajectory following
    asks for, and learns to recover when the outer loop takes over."""

    command_every: int = COMMAND_EVERY
    accel_cutoff_hz: float = ACCEL_CUTOFF_HZ
    rate_command_share: float = 0.0
    rate_command_s: float = 0.25
    rate_command_std: tuple[float, float, float] = (2.8, 2.8, 1.3)
    rate_command_thrust: tuple[float, float] = (10.5, 3.0)
    #: ΔΩ in the observation (False: held at 0; `XAdapObservation`)
    rate_change: bool = True

    def __post_init__(self) -> None:
        v = self.command_every
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"CommandConfig.command_every must be an integer ≥ 1, got {v!r}")
        if not (0 <= self.rate_command_s < math.inf and all(v >= 0 for v in self.rate_command_std)
                and self.rate_command_thrust[1] >= 0):
            raise ValueError("CommandConfig.rate_command_s and the rate_command standard deviations must be ≥ 0")
        if not 0 <= self.rate_command_share <= 1:
            raise ValueError(f"CommandConfig.rate_command_share must be in [0, 1], got {self.rate_command_share!r}")


class TaskObserver:
    """xadap's `Observer` of a `QuadTask`: the `OuterLoop` of `loop` on the true state, the reference and the
    specific force (its law evaluated, on the CPU, only for the envs whose held command is renewed this
    period), the random commands of `CommandConfig`, then `XAdapObservation`; the reward's tracking errors
    are those of the held commands: ‖Ω − Ω_cmd‖, |Ω_z − Ω_z,cmd| (rad/s), |f_z − thrust_cmd| (m/s²)."""

    def __init__(self, task, loop: TiltPrioritizedLoop, config: CommandConfig) -> None:
        B, dev, dt = task.num_envs, task.device, task.dtype
        self.cfg, self.dt = config, task.cfg.dt
        self.outer = OuterLoop(loop, B, task.cfg.dt, dev, dt)
        self.obs = XAdapObservation(B, task.cfg.dt, dev, dt, config.command_every, config.accel_cutoff_hz,
                                    config.rate_change)
        self.random_command = torch.zeros(B, dtype=torch.bool, device=dev)
        self.random_thrust = torch.zeros(B, device=dev, dtype=dt)
        self.random_rates = torch.zeros(B, 3, device=dev, dtype=dt)

    @property
    def thrust_cmd(self) -> Tensor:
        return self.obs.thrust_cmd

    @property
    def rate_cmd(self) -> Tensor:
        return self.obs.rate_cmd

    def reset(self, put, n: int, g: torch.Generator) -> None:
        c, dev, dt = self.cfg, self.random_rates.device, self.random_rates.dtype
        self.random_command = put(self.random_command, torch.rand((n,), generator=g, device=dev) < c.rate_command_share)
        std = torch.tensor(c.rate_command_std, device=dev, dtype=dt)
        rates = torch.randn((n, 3), generator=g, device=dev).to(dt).clamp(-2.0, 2.0) * std
        thrust = c.rate_command_thrust[0] + c.rate_command_thrust[1] * torch.randn((n,), generator=g, device=dev).to(dt)
        self.random_rates = put(self.random_rates, rates)
        self.random_thrust = put(self.random_thrust, thrust.clamp(0.5 * GRAVITY, 1.5 * GRAVITY))

    def __call__(self, task, ref, rows: Tensor | None = None) -> Tensor:
        """The observations [B,15] now; with `rows` (bool [B]) only those envs advance (the others keep their
        state: their rows of the result are not new)."""
        saved = (self.outer.state(), self.obs.state()) if rows is not None else None
        s, c, f = task.sim.state, self.cfg, task.sim.specific_force()
        thrust, rates = outer_commands(self.outer, self.obs, s, ref, f, task.episode_length_buf, task.fresh)
        if c.rate_command_share > 0:  # a config constant: no per-step work when the random commands are off
            random = self.random_command & (task.episode_length_buf * self.dt < c.rate_command_s)
            thrust = torch.where(random, self.random_thrust, thrust)
            rates = torch.where(random[:, None], self.random_rates, rates)
        out = self.obs(s.omega, f, thrust, rates, task.prev_action, task.episode_length_buf, task.fresh)
        if saved is not None:
            self.outer.restore(saved[0], ~rows)
            self.obs.restore(saved[1], ~rows)
        return out

    def detach_(self) -> None:
        """Cut the autograd history of the held commands, the previous rates, the filters and the outer loop's
        integral (a new back-propagation window)."""
        self.obs.thrust_cmd = self.obs.thrust_cmd.detach()
        self.obs.rate_cmd = self.obs.rate_cmd.detach()
        self.obs.prev_omega = self.obs.prev_omega.detach()
        self.obs.filter.detach_()
        self.outer.detach_()

    def tracking_errors(self, task, specific_force: Tensor) -> dict[str, Tensor]:
        omega = task.sim.state.omega
        return {"rate_error": (omega - self.rate_cmd).norm(dim=-1),
                "yaw_rate_error": (omega[:, 2] - self.rate_cmd[:, 2]).abs(),
                "thrust_error": (specific_force[:, 2] - self.thrust_cmd).abs()}


def task_spec(loop: TiltPrioritizedLoop | None = None, commands: CommandConfig | None = None) -> PolicySpec:
    """xadap's `PolicySpec` for `diffquad.envs.QuadTask`: 15 observations (`XAdapObservation` of the commands
    of `loop`'s `OuterLoop`; None: `TiltPrioritizedLoop()`), 4 outputs mixed by `mix_actions`, the 29-value
    `privileged_vector`."""
    loop = TiltPrioritizedLoop() if loop is None else loop
    if not isinstance(loop, TiltPrioritizedLoop):
        raise ValueError(f"loop must be a policies.xadap.outer_loop.TiltPrioritizedLoop, got {type(loop).__name__}")
    commands = CommandConfig() if commands is None else commands
    if not isinstance(commands, CommandConfig):
        raise ValueError(f"commands must be a CommandConfig, got {type(commands).__name__}")
    return PolicySpec(obs_dim=OBS_DIM, num_actions=NUM_ACTIONS, action_map=mix_actions,
                      observer=lambda task: TaskObserver(task, loop, commands), priv_dim=PRIV_DIM,
                      privileged=privileged_vector)


__all__ = ["CommandConfig", "TaskObserver", "XAdapObservation", "XAdapStep", "outer_commands", "task_spec"]
