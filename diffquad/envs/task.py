"""`QuadTask`: the framework-free RL task of a low-level (rotor-speed) policy under an outer position loop.

Each env flies one randomised vehicle (`randomization.VehicleFamily`, `DisturbanceMix`) along a reference
(a random min-jerk primitive chain from a pool, or hover at the origin), starting from a perturbed state. An
outer loop (`commander(state, ref) -> (thrust [B] m/s², body rates [B,3] rad/s)`, supplied by the policy
package, e.g. the tilt-prioritised loop of `policies.xadap`) turns the reference into a mass-normalised
thrust and body-rate command every `command_every` steps; the policy maps its observation to four actions
u = (collective, roll, pitch, yaw), mixed by a fixed X-layout sign pattern into per-rotor actions
a ∈ [−1, 1] (`mix_actions`), rotor speed ω = ω_max sqrt((a + 1)/2) (thrust linear in a: −1 none, 1 full).

Observation groups (`observations()`, each [B, d]):
  "policy" (12): body rates Ω (3, rad/s), specific force along body z through a 2nd-order Butterworth at
      `accel_cutoff_hz` (1, m/s²), commanded body rates (3), commanded mass-normalised thrust (1), previous
      action (4) — `policy_observation` is the one builder (the deployed controller uses it too);
  "priv" (29): the true vehicle and disturbances (see `privileged_vector`), for the critic and the phase-1
      latent;
  "critic" (13): position and velocity error to the reference (6), body z axis in world (3), rotor speeds /
      ω_max (4);
  "history" (history × 12, only if `history` > 0): the last `history` "policy" observations, oldest first,
      zeros before the episode start.
Reward per step = Σ of `RewardWeights` terms (`last_reward_terms`); termination: position error above
`max_pos_error`, body z pointing down, or a diverged state; truncation at `episode_s`. Finished envs are reset
(re-randomised) inside `step`, without host syncs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import Tensor

from diffquad.control.filters import ButterworthLowPass
from diffquad.core.constants import GRAVITY
from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams, attach_point_mass
from diffquad.core.rotation import quat_from_axis_angle, quat_mul, quat_to_rotmat
from diffquad.core.sim import QuadSim
from diffquad.core.state import QuadState
from diffquad.envs.randomization import DisturbanceMix, EpisodeWind, VehicleFamily
from diffquad.scenarios.base import unit_vectors
from diffquad.trajectories import FlatRef, RandomPrimitives

OBS_DIM = 12
PRIV_DIM = 29
CRITIC_DIM = 13
NUM_ACTIONS = 4

Commander = Callable[[QuadState, FlatRef], tuple[Tensor, Tensor]]


#: policy output u (collective, roll, pitch, yaw) → per-rotor action a = MIX u (X layout: rotor 1 front-left,
#: 2 front-right, 3 back-right, 4 back-left; yaw reaction signs +, −, +, −); differential parts at half scale
MIX = ((1.0, 0.5, -0.5, 0.5), (1.0, -0.5, -0.5, -0.5), (1.0, -0.5, 0.5, 0.5), (1.0, 0.5, 0.5, -0.5))


def mix_actions(u: Tensor) -> Tensor:
    """Per-rotor actions a [B,4] in [−1, 1] from the policy output u [B,4] = (collective, roll, pitch, yaw):
    a fixed sign pattern of the X layout (no vehicle parameter), so exploration noise on one axis does not
    disturb the others."""
    return apply_mix(u, torch.tensor(MIX, dtype=u.dtype, device=u.device))


def apply_mix(u: Tensor, mix: Tensor) -> Tensor:
    """`mix_actions` with the matrix `mix` [4,4] given (a module buffer in TorchScript)."""
    return (u @ mix.T).clamp(-1.0, 1.0)


def action_to_rotor_speeds(action: Tensor, omega_max: Tensor) -> Tensor:
    """Rotor speed commands [B,4] rad/s from per-rotor actions [B,4] (clipped to [−1, 1]): ω = ω_max sqrt((a+1)/2)."""
    a = action.clamp(-1.0, 1.0)
    return omega_max[:, None] * torch.sqrt(0.5 * (a + 1.0))


def rotor_speeds_to_action(rotor: Tensor, omega_max: Tensor) -> Tensor:
    """Inverse of `action_to_rotor_speeds` (clipped to [−1, 1])."""
    return (2.0 * (rotor / omega_max[:, None]) ** 2 - 1.0).clamp(-1.0, 1.0)


#: where `policy_observation` puts the body rates Ω (3 columns from here) and the commanded body rates Ω_cmd
OBS_RATES_AT = 0
OBS_RATE_CMD_AT = 4


def policy_observation(omega: Tensor, accel_z: Tensor, rate_cmd: Tensor, thrust_cmd: Tensor,
                       prev_action: Tensor) -> Tensor:
    """The 12 policy inputs [B,12]: Ω (3), filtered specific force z (1), Ω_cmd (3), thrust_cmd (1), a_prev (4)."""
    return torch.cat((omega, accel_z[:, None], rate_cmd, thrust_cmd[:, None], prev_action), -1)


def privileged_vector(true: QuadParams, d: Disturbances, wind: Tensor | None = None) -> Tensor:
    """[B,29] what the vehicle really is (payload attached): log mass, log arm, log inertia diagonal (3), COM /
    arm (3), log κ = k_τ/k_t, log k_t, log ω_max, log τ_m, motor effectiveness (4), log thrust-to-weight,
    latency (periods), external force / weight (3, world), external torque / (weight · arm) (3, body),
    linear drag / mass (1, x axis, 1/s), rotor drag rate 4 k_d ω_hover / m (1, 1/s), steady wind velocity
    `wind` [B,3] (m/s, world; None: no wind)."""
    p = attach_point_mass(true, d.payload_mass, d.payload_offset) if d.payload_mass is not None else true
    weight = p.mass * GRAVITY
    zeros3 = torch.zeros_like(p.com)
    force = d.force if d.force is not None else zeros3
    torque = d.torque if d.torque is not None else zeros3
    lat = d.latency_steps.to(p.dtype) if d.latency_steps is not None else torch.zeros_like(p.mass)
    w_hover = torch.sqrt(weight / (4 * true.k_thrust))
    cols = [
        p.mass.log()[:, None], p.arm_length.log()[:, None], p.inertia.diagonal(dim1=-2, dim2=-1).log(),
        p.com / p.arm_length[:, None], (p.k_torque / p.k_thrust).log()[:, None], p.k_thrust.log()[:, None],
        p.omega_max.log()[:, None], p.tau_motor.log()[:, None], p.motor_eff, (p.max_thrust() / weight).log()[:, None],
        lat[:, None], force / weight[:, None], torque / (weight * p.arm_length)[:, None],
        (p.drag[:, 0] / p.mass)[:, None], (4 * p.rotor_drag[:, 0] * w_hover / p.mass)[:, None],
        wind if wind is not None else zeros3,
    ]
    return torch.cat(cols, -1)


@dataclass(frozen=True)
class RewardWeights:
    """Reward terms per step: alive; rate · exp(−‖Ω − Ω_cmd‖ / rate_scale) (rad/s); yaw_rate · exp(−|Ω_z −
    Ω_z,cmd| / yaw_rate_scale) (the yaw rate is small next to the roll/pitch rates in the norm; without this term
    the heading drifts); thrust · exp(−|f_z −
    thrust_cmd| / thrust_scale) (m/s²); position · exp(−‖p − p_ref‖ / position_scale) (m); − smooth · ‖a −
    a_prev‖²; − crash on termination."""

    alive: float = 0.2
    rate: float = 0.4
    rate_scale: float = 6.0
    yaw_rate: float = 0.15
    yaw_rate_scale: float = 0.5
    thrust: float = 0.2
    thrust_scale: float = 6.0
    position: float = 0.2
    position_scale: float = 1.0
    smooth: float = 0.05
    crash: float = 5.0


@dataclass(frozen=True)
class TaskConfig:
    """Task settings (SI units). substeps: RK4 substeps per period (2 = 5 ms at 100 Hz, h = τ_m for the
    fastest motors of the family: a training-speed choice; evaluation uses the simulator's default rule).
    rate_command_*: in a share of the episodes the first `rate_command_s` seconds fly a random constant
    command instead of the outer loop's — body rates ~ N(0, rate_command_std) rad/s (clipped to ±2σ: at most
    ≈ 80° of tilt) and a mass-normalised thrust ~ N(mean, std) m/s² (clipped to [0.5 g, 1.5 g]); the statistics are those implied
    by the original xadap's observation normaliser — so the policy tracks rate and thrust commands beyond
    what trajectory following asks for, and learns to recover when the outer loop takes over. compile: step the
    simulator through `torch.compile` (`QuadSim(compile=True)`; eager where compiling fails)."""

    num_envs: int = 1024
    dt: float = 0.01
    substeps: int = 2
    episode_s: float = 5.0
    command_every: int = 2
    history: int = 0
    accel_cutoff_hz: float = 30.0
    hover_share: float = 0.25
    trajectory_pool: int = 512
    init_pos: float = 0.3
    init_vel: float = 0.3
    init_tilt: float = 0.3
    init_yaw: float = 0.3
    init_rate: float = 0.5
    zero_rotor_share: float = 0.25
    rate_command_share: float = 0.0
    rate_command_s: float = 0.25
    rate_command_std: tuple[float, float, float] = (2.8, 2.8, 1.3)
    rate_command_thrust: tuple[float, float] = (10.5, 3.0)
    max_pos_error: float = 2.0
    seed: int = 0
    device: str = "cpu"
    compile: bool = False
    vehicles: VehicleFamily = field(default_factory=VehicleFamily)
    disturbances: DisturbanceMix = field(default_factory=DisturbanceMix)
    rewards: RewardWeights = field(default_factory=RewardWeights)

    def __post_init__(self) -> None:
        for name in ("num_envs", "substeps", "command_every", "trajectory_pool"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"TaskConfig.{name} must be an integer ≥ 1, got {v!r}")
        if isinstance(self.history, bool) or not isinstance(self.history, int) or self.history < 0:
            raise ValueError(f"TaskConfig.history must be an integer ≥ 0, got {self.history!r}")
        for name in ("dt", "episode_s", "max_pos_error"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v < math.inf):
                raise ValueError(f"TaskConfig.{name} must be a positive number, got {v!r}")
        if not (0 <= self.rate_command_s < math.inf and all(v >= 0 for v in self.rate_command_std)
                and self.rate_command_thrust[1] >= 0):
            raise ValueError("TaskConfig.rate_command_s and the rate_command standard deviations must be ≥ 0")
        for name in ("hover_share", "zero_rotor_share", "rate_command_share"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"TaskConfig.{name} must be in [0, 1], got {getattr(self, name)!r}")

    @property
    def max_episode_length(self) -> int:
        return int(round(self.episode_s / self.dt))


class QuadTask:
    """Batched task (see the module docstring). `step(actions)` → (observations, reward [B], terminated [B],
    truncated [B]); finished envs are reset and re-randomised in place (with `auto_reset`; otherwise the caller
    resets them with `reset_envs(mask)`, as torchrl does); `reset()` restarts every env."""

    def __init__(self, config: TaskConfig, commander: Commander, auto_reset: bool = True) -> None:
        if not isinstance(config, TaskConfig):
            raise ValueError(f"config must be a TaskConfig, got {type(config).__name__}")
        if not callable(commander):
            raise ValueError("commander must be callable: (QuadState, FlatRef) -> (thrust [B], rates [B,3])")
        self.cfg, self.commander, self.auto_reset = config, commander, bool(auto_reset)
        self.num_envs = B = config.num_envs
        self.device = torch.device(config.device)
        self.dtype = torch.float32
        self.max_episode_length = config.max_episode_length
        self.generator = torch.Generator(self.device).manual_seed(config.seed)
        noise_gen = torch.Generator(self.device).manual_seed(config.seed + 1)
        pool_gen = torch.Generator().manual_seed(config.seed + 2)
        true, dist = self._draw(B)
        self.wind = EpisodeWind(B, config.disturbances.wind_prob, self.generator, self.device, self.dtype,
                                gusts=config.disturbances.wind_gusts, dt=config.dt,
                                gust_generator=torch.Generator(self.device).manual_seed(config.seed + 3))
        dist.wind = self.wind
        self.sim = QuadSim(true, dt=config.dt, substeps=config.substeps, disturbances=dist, generator=noise_gen,
                           compile=config.compile, max_latency_steps=config.disturbances.latency_steps[1])
        self.pool = RandomPrimitives(config.trajectory_pool, generator=pool_gen,
                                     duration=max(config.episode_s, 5.0)).to(
            self.device, self.dtype)
        self.traj = self.pool[torch.zeros(B, dtype=torch.long)]
        self.accel_filter = ButterworthLowPass(config.accel_cutoff_hz, config.dt, self.device, self.dtype)
        z = lambda *s: torch.zeros(B, *s, device=self.device, dtype=self.dtype)
        self.priv, self.prev_action, self.thrust_cmd, self.rate_cmd = z(PRIV_DIM), z(NUM_ACTIONS), z(), z(3)
        self.random_thrust, self.random_rates = z(), z(3)
        self.random_command = torch.zeros(B, dtype=torch.bool, device=self.device)
        # per-env motor-noise multiplier, drawn per episode only when the mix asks for a range (not (1, 1))
        self.noise_gain = z() if tuple(config.disturbances.motor_noise_gain) != (1.0, 1.0) else None
        self.history = z(config.history, OBS_DIM) if config.history else None
        self.episode_length_buf = torch.zeros(B, dtype=torch.long, device=self.device)
        self.last_reward_terms: dict[str, Tensor] = {}
        self.last_errors: dict[str, Tensor] = {}
        self.reset()

    # ------------------------------------------------------------------ randomisation
    def _draw(self, n: int) -> tuple[QuadParams, Disturbances]:
        c = self.cfg
        vehicles = c.vehicles.sample(n, self.generator, self.device, self.dtype)
        return c.disturbances.sample(vehicles, self.generator, c.dt)

    def _initial_state(self, true: QuadParams) -> QuadState:
        c, n, g = self.cfg, true.batch_size, self.generator

        def u(shape, half):
            return ((2 * torch.rand(shape, generator=g, device=self.device) - 1) * half).to(self.dtype)

        tilt_axis = unit_vectors(g, n).to(self.device, self.dtype) * torch.tensor((1.0, 1.0, 0.0), device=self.device)
        tilt_axis = tilt_axis / tilt_axis.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        q_tilt = quat_from_axis_angle(tilt_axis, u((n,), c.init_tilt))
        q_yaw = quat_from_axis_angle(torch.tensor((0.0, 0.0, 1.0), device=self.device).expand(n, 3),
                                     u((n,), c.init_yaw))
        spinning = (torch.rand((n,), generator=g, device=self.device) >= c.zero_rotor_share).to(self.dtype)
        return QuadState.unchecked(u((n, 3), c.init_pos), u((n, 3), c.init_vel), quat_mul(q_yaw, q_tilt),
                                   u((n, 3), c.init_rate), true.hover_rotor_speeds() * spinning[:, None])

    def _reset_envs(self, mask: Tensor | None) -> None:
        """Re-randomise and restart the envs in `mask` (None: all). On a GPU every env is drawn and merged
        with `torch.where` (no host sync); on the CPU, where reading a value costs no device sync, only the
        finished rows are drawn and scattered in (cost ∝ their number)."""
        B, g = self.num_envs, self.generator
        if mask is None:
            sel, n = None, B
        elif self.device.type == "cpu":
            sel = mask.nonzero().squeeze(-1)
            n = sel.numel()
            if n == 0:
                return
        else:
            sel, n = mask, B

        def put(full: Tensor, new: Tensor) -> Tensor:
            if sel is None:
                return new
            if sel.dtype == torch.bool:
                return torch.where(sel.reshape(B, *([1] * (new.dim() - 1))), new, full)
            return full.index_copy(0, sel, new)

        true, dist = self._draw(n)
        start = self._initial_state(true)
        self.sim.reset(sel, state=start, params=true, disturbances=dist)
        idx = torch.randint(self.pool.batch_size, (n,), generator=g, device=self.device)
        hover = torch.rand((n,), generator=g, device=self.device) < self.cfg.hover_share
        self.traj.coef = put(self.traj.coef, self.pool.coef[idx] * (~hover).to(self.dtype)[:, None, None])
        self.traj.n_seg = put(self.traj.n_seg, self.pool.n_seg[idx])
        loaded_dist = dist if sel is None or sel.dtype != torch.bool else self.sim.disturbances
        loaded_true = true if sel is None or sel.dtype != torch.bool else self.sim.params
        wind = self.wind.velocity if sel is None or sel.dtype == torch.bool else self.wind.velocity[sel]
        self.priv = put(self.priv, privileged_vector(loaded_true, loaded_dist, wind))
        c = self.cfg
        self.random_command = put(self.random_command,
                                  torch.rand((n,), generator=g, device=self.device) < c.rate_command_share)
        std = torch.tensor(c.rate_command_std, device=self.device, dtype=self.dtype)
        rates = torch.randn((n, 3), generator=g, device=self.device).to(self.dtype).clamp(-2.0, 2.0) * std
        thrust = c.rate_command_thrust[0] + c.rate_command_thrust[1] * torch.randn(
            (n,), generator=g, device=self.device).to(self.dtype)
        self.random_rates = put(self.random_rates, rates)
        self.random_thrust = put(self.random_thrust, thrust.clamp(0.5 * GRAVITY, 1.5 * GRAVITY))
        if self.noise_gain is not None:  # drawn last: the draws above stay those of a run without it
            lo, hi = c.disturbances.motor_noise_gain
            gain = lo + (hi - lo) * torch.rand((n,), generator=g, device=self.device).to(self.dtype)
            self.noise_gain = put(self.noise_gain, gain)
            self.sim.set_motor_noise_gain(self.noise_gain)
        omega_max = true.omega_max if sel is None or sel.dtype != torch.bool else self.sim.params.omega_max
        self.prev_action = put(self.prev_action, rotor_speeds_to_action(start.rotor, omega_max))
        self.episode_length_buf = put(self.episode_length_buf, torch.zeros(n, dtype=torch.long, device=self.device))
        if self.history is not None:
            self.history = put(self.history, torch.zeros(n, *self.history.shape[1:], device=self.device,
                                                         dtype=self.dtype))
        fresh = torch.ones(B, dtype=torch.bool, device=self.device) if sel is None else put(
            torch.zeros(B, dtype=torch.bool, device=self.device), torch.ones(n, dtype=torch.bool, device=self.device))
        self.accel_filter.reset(None if sel is None else fresh)
        self._fresh = fresh if sel is None else (self._fresh | fresh)

    def reset(self) -> dict[str, Tensor]:
        """Restart (and re-randomise) every env; returns the observations."""
        self._fresh = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        self._reset_envs(None)
        return self._observe()

    def reset_envs(self, mask: Tensor) -> dict[str, Tensor]:
        """Restart the envs of the bool mask [B] only; returns the observations of the whole batch."""
        self._reset_envs(mask)
        return self._observe()

    # ------------------------------------------------------------------ observation
    def _observe(self) -> dict[str, Tensor]:
        sim, c = self.sim, self.cfg
        s = sim.state
        ref = self.traj(sim.t)
        thrust, rates = self.commander(s, ref)
        if c.rate_command_share > 0:  # a config constant: no per-step work when the random commands are off
            random = self.random_command & (self.episode_length_buf * c.dt < c.rate_command_s)
            thrust = torch.where(random, self.random_thrust, thrust)
            rates = torch.where(random[:, None], self.random_rates, rates)
        update = ((self.episode_length_buf % c.command_every) == 0) | self._fresh
        self.thrust_cmd = torch.where(update, thrust, self.thrust_cmd)
        self.rate_cmd = torch.where(update[:, None], rates, self.rate_cmd)
        self._fresh = torch.zeros_like(self._fresh)
        accel_z = self.accel_filter(sim.specific_force()[:, 2:3])[:, 0]
        obs = policy_observation(s.omega, accel_z, self.rate_cmd, self.thrust_cmd, self.prev_action)
        R = quat_to_rotmat(s.quat)
        critic = torch.cat((s.pos - ref.pos, s.vel - ref.vel, R[..., :, 2], s.rotor / sim.params.omega_max[:, None]), -1)
        out = {"policy": obs, "priv": self.priv, "critic": critic}
        if self.history is not None:
            self.history = torch.cat((self.history[:, 1:], obs[:, None]), 1)
            out["history"] = self.history.reshape(self.num_envs, -1)
        self._obs = out
        return out

    def observations(self) -> dict[str, Tensor]:
        """The observation groups after the last step or reset."""
        return self._obs

    # ------------------------------------------------------------------ stepping
    def step(self, actions: Tensor) -> tuple[dict[str, Tensor], Tensor, Tensor, Tensor]:
        """Apply policy outputs u [B,4] (see `mix_actions`) for one period; returns (observations, reward [B], terminated [B], truncated [B])."""
        sim, w = self.sim, self.cfg.rewards
        a = mix_actions(actions.to(self.device, self.dtype))
        sim.step(action_to_rotor_speeds(a, sim.params.omega_max))
        s = sim.state
        ref = self.traj(sim.t)
        e_rate = (s.omega - self.rate_cmd).norm(dim=-1)
        e_yaw = (s.omega[:, 2] - self.rate_cmd[:, 2]).abs()
        e_thrust = (sim.specific_force()[:, 2] - self.thrust_cmd).abs()
        e_pos = (s.pos - ref.pos).norm(dim=-1)
        upright = quat_to_rotmat(s.quat)[:, 2, 2]
        terminated = sim.diverged | (e_pos > self.cfg.max_pos_error) | (upright < 0) | ~torch.isfinite(e_pos)
        self.episode_length_buf = self.episode_length_buf + 1
        truncated = (self.episode_length_buf >= self.max_episode_length) & ~terminated
        terms = {
            "alive": torch.full_like(e_pos, w.alive),
            "rate": w.rate * torch.exp(-e_rate.nan_to_num(1e3) / w.rate_scale),
            "yaw_rate": w.yaw_rate * torch.exp(-e_yaw.nan_to_num(1e3) / w.yaw_rate_scale),
            "thrust": w.thrust * torch.exp(-e_thrust.nan_to_num(1e3) / w.thrust_scale),
            "position": w.position * torch.exp(-e_pos.nan_to_num(1e3) / w.position_scale),
            "smooth": -w.smooth * ((a - self.prev_action) ** 2).sum(-1),
            "crash": -w.crash * terminated.to(self.dtype),
        }
        reward = sum(terms.values())
        self.last_reward_terms = terms
        self.last_errors = {"rate_error": e_rate, "yaw_rate_error": e_yaw, "thrust_error": e_thrust,
                            "position_error": e_pos}
        self.prev_action = a
        if self.auto_reset:
            self._reset_envs(terminated | truncated)
        return self._observe(), reward, terminated, truncated


__all__ = [
    "CRITIC_DIM", "NUM_ACTIONS", "OBS_DIM", "PRIV_DIM", "QuadTask", "RewardWeights", "TaskConfig",
    "MIX", "OBS_RATES_AT", "OBS_RATE_CMD_AT", "action_to_rotor_speeds", "apply_mix", "mix_actions", "policy_observation", "privileged_vector", "rotor_speeds_to_action",
]
