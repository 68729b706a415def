"""`QuadTask`: the framework-free RL task of a low-level (rotor-speed) policy, for any policy (`PolicySpec`).

Each env flies one randomised vehicle (`randomization.VehicleFamily`, `DisturbanceMix`) along a reference
(a random min-jerk primitive chain from a pool, or hover at the origin), starting from a perturbed state. The
policy's spec (`diffquad.envs.spec.PolicySpec`) builds its observation (e.g. xadap's runs an outer position
loop and observes its commands: `policies.xadap.step.task_spec`) and maps its output u to per-rotor actions
a ∈ [−1, 1], rotor speed ω = ω_max sqrt((a + 1)/2) (thrust linear in a: −1 none, 1 full).

Observation groups (`observations()`, each [B, d]):
  "policy" (the spec's obs_dim): the spec's observer;
  "priv" (the spec's priv_dim, if any): the true vehicle and disturbances (the spec's `privileged`), for the
      critic or a teacher;
  "critic" (13): position and velocity error to the reference (6), body z axis in world (3), rotor speeds /
      ω_max (4);
  "history" (history × obs_dim, only if `history` > 0): the last `history` "policy" observations, oldest
      first, zeros before the episode start.
Reward per step = Σ of `RewardWeights` terms (`last_reward_terms`; the rate and thrust terms where the observer
reports tracking errors); termination: position error above `max_pos_error`, body z pointing down, or a
diverged state; truncation at `episode_s`. Finished envs are reset (re-randomised) inside `step`, without
host syncs.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.core.rotation import quat_from_axis_angle, quat_mul, quat_to_rotmat
from diffquad.core.sim import QuadSim
from diffquad.core.state import QuadState
from diffquad.envs.randomization import DisturbanceMix, EpisodeWind, VehicleFamily
from diffquad.envs.spec import PolicySpec
from diffquad.scenarios.base import unit_vectors
from diffquad.trajectories import FlatRef, RandomPrimitives

CRITIC_DIM = 13


#: the thrust share x = (a + 1)/2 below which the square root's derivative is held at its value here
SQRT_GRAD_FLOOR = 1e-4


class _SqrtBoundedGrad(torch.autograd.Function):
    """sqrt(x) (x ≥ 0); its derivative 1/(2 sqrt(max(x, SQRT_GRAD_FLOOR))): finite at zero thrust, where the
    exact one is infinite (and a clipped action's zero times it would be NaN)."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        ctx.save_for_backward(x)
        return torch.sqrt(x)

    @staticmethod
    def backward(ctx, g: Tensor) -> Tensor:
        (x,) = ctx.saved_tensors
        return g * 0.5 / torch.sqrt(x.clamp_min(SQRT_GRAD_FLOOR))


class _ExpNegFloor(torch.autograd.Function):
    """exp(−x), with the derivative's magnitude held at ≥ `floor` (`RewardWeights.grad_floor`)."""

    @staticmethod
    def forward(ctx, x: Tensor, floor: float) -> Tensor:
        y = torch.exp(-x)
        ctx.save_for_backward(y)
        ctx.floor = floor
        return y

    @staticmethod
    def backward(ctx, g: Tensor):
        (y,) = ctx.saved_tensors
        return -g * y.clamp_min(ctx.floor), None


def reward_kernel(x: Tensor, floor: float = 0.0) -> Tensor:
    """exp(−x) of a reward term (x ≥ 0: an error over its scale); `floor` > 0 bounds its derivative's magnitude
    below by `floor` where gradients flow."""
    if floor > 0 and torch.is_grad_enabled() and x.requires_grad:
        return _ExpNegFloor.apply(x, floor)
    return torch.exp(-x)


def action_to_rotor_speeds(action: Tensor, omega_max: Tensor) -> Tensor:
    """Rotor speed commands [B,4] rad/s from per-rotor actions [B,4] (clipped to [−1, 1]): ω = ω_max sqrt((a+1)/2).
    Differentiable: the clip's derivative is 0 outside [−1, 1]; the square root's is bounded near a = −1
    (`SQRT_GRAD_FLOOR`)."""
    a = action.clamp(-1.0, 1.0)
    x = 0.5 * (a + 1.0)
    root = _SqrtBoundedGrad.apply(x) if torch.is_grad_enabled() and x.requires_grad else torch.sqrt(x)
    return omega_max[:, None] * root


def rotor_speeds_to_action(rotor: Tensor, omega_max: Tensor) -> Tensor:
    """Inverse of `action_to_rotor_speeds` (clipped to [−1, 1])."""
    return (2.0 * (rotor / omega_max[:, None]) ** 2 - 1.0).clamp(-1.0, 1.0)


@dataclass(frozen=True)
class RewardWeights:
    """Reward terms per step: alive; rate · exp(−‖Ω − Ω_cmd‖ / rate_scale) (rad/s); yaw_rate · exp(−|Ω_z −
    Ω_z,cmd| / yaw_rate_scale) (the yaw rate is small next to the roll/pitch rates in the norm; without this term
    the heading drifts); thrust · exp(−|f_z −
    thrust_cmd| / thrust_scale) (m/s²); position · exp(−‖p − p_ref‖ / position_scale) (m); − smooth · ‖a −
    a_prev‖²; − crash on termination. The rate, yaw-rate and thrust terms apply where the policy's observer
    reports those tracking errors (`Observer.tracking_errors`; xadap's does, the example's does not).
    grad_floor: for back-propagation through the task only (the values are unchanged): the derivative of each
    exp(−e/scale) is held at ≥ grad_floor of its value at e = 0, so an error far off (a yaw spinning away) still
    has a gradient back; 0: the exact derivative, which vanishes as exp(−e/scale)."""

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
    grad_floor: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.grad_floor <= 1:
            raise ValueError(f"RewardWeights.grad_floor must be in [0, 1], got {self.grad_floor!r}")


@dataclass(frozen=True)
class TaskConfig:
    """Task settings (SI units). substeps: RK4 substeps per period (2 = 5 ms at 100 Hz, h = τ_m for the
    fastest motors of the family: a training-speed choice; evaluation uses the simulator's default rule).
    compile: step the simulator through `torch.compile` (`QuadSim(compile=True)`; eager where compiling
    fails). What the policy observes and how its commands are made is its spec's (`PolicySpec`)."""

    num_envs: int = 1024
    dt: float = 0.01
    substeps: int = 2
    episode_s: float = 5.0
    history: int = 0
    hover_share: float = 0.25
    trajectory_pool: int = 512
    init_pos: float = 0.3
    init_vel: float = 0.3
    init_tilt: float = 0.3
    init_yaw: float = 0.3
    init_rate: float = 0.5
    zero_rotor_share: float = 0.25
    max_pos_error: float = 2.0
    seed: int = 0
    device: str = "cpu"
    compile: bool = False
    vehicles: VehicleFamily = field(default_factory=VehicleFamily)
    disturbances: DisturbanceMix = field(default_factory=DisturbanceMix)
    rewards: RewardWeights = field(default_factory=RewardWeights)

    def __post_init__(self) -> None:
        for name in ("num_envs", "substeps", "trajectory_pool"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"TaskConfig.{name} must be an integer ≥ 1, got {v!r}")
        if isinstance(self.history, bool) or not isinstance(self.history, int) or self.history < 0:
            raise ValueError(f"TaskConfig.history must be an integer ≥ 0, got {self.history!r}")
        for name in ("dt", "episode_s", "max_pos_error"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v < math.inf):
                raise ValueError(f"TaskConfig.{name} must be a positive number, got {v!r}")
        for name in ("hover_share", "zero_rotor_share"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"TaskConfig.{name} must be in [0, 1], got {getattr(self, name)!r}")

    @property
    def max_episode_length(self) -> int:
        return int(round(self.episode_s / self.dt))


class QuadTask:
    """Batched task (see the module docstring) of the policy `spec` (a `PolicySpec`). `step(actions)` →
    (observations, reward [B], terminated [B], truncated [B]); finished envs are reset and re-randomised in
    place (with `auto_reset`; otherwise the caller resets them with `reset_envs(mask)`, as torchrl does);
    `reset()` restarts every env. `prev_action` [B,4]: the last per-rotor actions (at a reset: those of the
    start's rotor speeds); `fresh` [B] bool: envs not observed since their reset; `state_hook`: None, or a
    function QuadState → QuadState applied to the simulator's state after each period, before anything reads
    it (gradient shaping: `diffquad.optim.rollout.decay_grad`)."""

    def __init__(self, config: TaskConfig, spec: PolicySpec, auto_reset: bool = True) -> None:
        if not isinstance(config, TaskConfig):
            raise ValueError(f"config must be a TaskConfig, got {type(config).__name__}")
        if not isinstance(spec, PolicySpec):
            raise ValueError(f"spec must be a diffquad.envs.spec.PolicySpec (e.g. policies.xadap.step.task_spec()), "
                             f"got {type(spec).__name__}")
        self.cfg, self.spec, self.auto_reset = config, spec, bool(auto_reset)
        self.num_envs = B = config.num_envs
        self.num_actions = spec.num_actions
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
        z = lambda *s: torch.zeros(B, *s, device=self.device, dtype=self.dtype)
        self.priv = z(spec.priv_dim) if spec.priv_dim else None
        self.prev_action = z(4)
        # per-env motor-noise multiplier, drawn per episode only when the mix asks for a range (not (1, 1))
        self.noise_gain = z() if tuple(config.disturbances.motor_noise_gain) != (1.0, 1.0) else None
        self.history = z(config.history, spec.obs_dim) if config.history else None
        self.episode_length_buf = torch.zeros(B, dtype=torch.long, device=self.device)
        self.fresh = torch.ones(B, dtype=torch.bool, device=self.device)
        self.last_reward_terms: dict[str, Tensor] = {}
        self.last_errors: dict[str, Tensor] = {}
        self.state_hook = None
        self.observer = spec.observer(self)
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

    def _reset_envs(self, mask: Tensor | None) -> Tensor | None:
        """Re-randomise and restart the envs in `mask` (None: all). On a GPU every env is drawn and merged
        with `torch.where` (no host sync); on the CPU, where reading a value costs no device sync, only the
        finished rows are drawn and scattered in (cost ∝ their number). Returns the rows restarted: None
        (all), their indices (CPU) or the mask (GPU)."""
        B, g = self.num_envs, self.generator
        if mask is None:
            sel, n = None, B
        elif self.device.type == "cpu":
            sel = mask.nonzero().squeeze(-1)
            n = sel.numel()
            if n == 0:
                return sel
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
        if self.priv is not None:
            loaded_dist = dist if sel is None or sel.dtype != torch.bool else self.sim.disturbances
            loaded_true = true if sel is None or sel.dtype != torch.bool else self.sim.params
            wind = self.wind.velocity if sel is None or sel.dtype == torch.bool else self.wind.velocity[sel]
            self.priv = put(self.priv, self.spec.privileged(loaded_true, loaded_dist, wind))
        self.observer.reset(put, n, g)
        c = self.cfg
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
        self.fresh = fresh if sel is None else (self.fresh | fresh)
        return sel

    def reset(self) -> dict[str, Tensor]:
        """Restart (and re-randomise) every env; returns the observations."""
        self._reset_envs(None)
        return self._observe()

    def reset_envs(self, mask: Tensor) -> dict[str, Tensor]:
        """Restart the envs of the bool mask [B] only; returns the observations of the whole batch (those of the
        other envs as after the last step: their observer state and history do not advance)."""
        self._reset_envs(mask)
        return self._observe(rows=mask)

    # ------------------------------------------------------------------ observation
    def _observe(self, after_step: tuple[FlatRef, Tensor, Tensor | None] | None = None,
                 rows: Tensor | None = None) -> dict[str, Tensor]:
        """after_step: (reference, rotation matrix, rows reset since) of `step`'s post-step state: only the rows
        reset since (an index tensor: the CPU) are evaluated again. rows (bool [B]): only those envs get a new
        "policy" observation and history entry (a partial reset between steps); the others keep theirs."""
        sim = self.sim
        s = sim.state
        if after_step is not None and after_step[2] is not None and after_step[2].dtype != torch.bool:
            ref, R, sel = after_step
            if sel.numel():
                ref = _put_rows(ref, sel, self.traj[sel](sim.t[sel]))
                R = R.index_copy(0, sel, quat_to_rotmat(s.quat[sel]))
        else:
            ref = self.traj(sim.t)
            R = quat_to_rotmat(s.quat)
        if rows is None:
            obs = self.observer(self, ref)
        else:
            obs = torch.where(rows[:, None], self.observer(self, ref, rows), self._obs["policy"])
        self.fresh = torch.zeros_like(self.fresh)
        critic = torch.cat((s.pos - ref.pos, s.vel - ref.vel, R[..., :, 2], s.rotor / sim.params.omega_max[:, None]), -1)
        out = {"policy": obs}
        if self.priv is not None:
            out["priv"] = self.priv
        out["critic"] = critic
        if self.history is not None:
            pushed = torch.cat((self.history[:, 1:], obs[:, None]), 1)
            self.history = pushed if rows is None else torch.where(rows[:, None, None], pushed, self.history)
            out["history"] = self.history.reshape(self.num_envs, -1)
        self._obs = out
        return out

    def observations(self) -> dict[str, Tensor]:
        """The observation groups after the last step or reset."""
        return self._obs

    def detach_(self) -> QuadTask:
        """Cut the autograd history that the task carries from one step to the next (the simulator's episode,
        the previous action, the observations, the observer's state through its `detach_()` if it has one):
        truncated back-propagation through the closed loop starts a new window here. Values are unchanged."""
        self.sim.detach_()
        self.prev_action = self.prev_action.detach()
        if self.history is not None:
            self.history = self.history.detach()
        if self.priv is not None:
            self.priv = self.priv.detach()
        self._obs = {k: v.detach() for k, v in self._obs.items()}
        detach = getattr(self.observer, "detach_", None)
        if detach is not None:
            detach()
        return self

    # ------------------------------------------------------------------ stepping
    def step(self, actions: Tensor) -> tuple[dict[str, Tensor], Tensor, Tensor, Tensor]:
        """Apply policy outputs u [B, num_actions] (the spec's `action_map` makes them per-rotor actions) for one
        period; returns (observations, reward [B], terminated [B], truncated [B])."""
        sim, w = self.sim, self.cfg.rewards
        a = self.spec.action_map(actions.to(self.device, self.dtype))
        sim.step(action_to_rotor_speeds(a, sim.params.omega_max))
        if self.state_hook is not None:
            sim.state = self.state_hook(sim.state)
        s = sim.state
        ref = self.traj(sim.t)
        errors = self.observer.tracking_errors(self, sim.specific_force())
        e_pos = (s.pos - ref.pos).norm(dim=-1)
        R = quat_to_rotmat(s.quat)
        upright = R[:, 2, 2]
        terminated = sim.diverged | (e_pos > self.cfg.max_pos_error) | (upright < 0) | ~torch.isfinite(e_pos)
        self.episode_length_buf = self.episode_length_buf + 1
        truncated = (self.episode_length_buf >= self.max_episode_length) & ~terminated
        terms = {"alive": torch.full_like(e_pos, w.alive)}
        f = w.grad_floor
        if "rate_error" in errors:
            terms["rate"] = w.rate * reward_kernel(errors["rate_error"].nan_to_num(1e3) / w.rate_scale, f)
        if "yaw_rate_error" in errors:
            terms["yaw_rate"] = w.yaw_rate * reward_kernel(errors["yaw_rate_error"].nan_to_num(1e3) / w.yaw_rate_scale, f)
        if "thrust_error" in errors:
            terms["thrust"] = w.thrust * reward_kernel(errors["thrust_error"].nan_to_num(1e3) / w.thrust_scale, f)
        terms["position"] = w.position * reward_kernel(e_pos.nan_to_num(1e3) / w.position_scale, f)
        terms["smooth"] = -w.smooth * ((a - self.prev_action) ** 2).sum(-1)
        terms["crash"] = -w.crash * terminated.to(self.dtype)
        reward = sum(terms.values())
        self.last_reward_terms = terms
        self.last_errors = {**errors, "position_error": e_pos}
        self.prev_action = a
        reset = self._reset_envs(terminated | truncated) if self.auto_reset else s.pos.new_zeros(0, dtype=torch.long)
        return self._observe((ref, R, reset)), reward, terminated, truncated


def _put_rows(ref: FlatRef, sel: Tensor, new: FlatRef) -> FlatRef:
    """`ref` with the rows `sel` (index tensor) replaced by those of `new`."""
    out = {}
    for f in dataclasses.fields(ref):
        v = getattr(ref, f.name)
        out[f.name] = v.index_copy(0, sel, getattr(new, f.name)) if isinstance(v, Tensor) else v
    return dataclasses.replace(ref, **out)


__all__ = ["CRITIC_DIM", "SQRT_GRAD_FLOOR", "QuadTask", "RewardWeights", "TaskConfig", "action_to_rotor_speeds", "reward_kernel",
           "rotor_speeds_to_action"]
