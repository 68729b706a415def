"""Analytic policy gradients through the differentiable task: SHAC-style short windows with a critic.

`APGTrainer` trains the deterministic actor of any policy of `diffquad.envs.QuadTask` (any `PolicySpec`) by
gradient ascent on the return computed through the closed loop (Xu et al. 2022, "Accelerated Policy Learning
with Parallel Differentiable Simulation"). One iteration:

1. window: from the task's current state, whose autograd history is cut (`QuadTask.detach_`), the actor acts
   for `horizon` periods (W) with its gradient kept through the simulator, the observer and the reward;
2. actor loss  L = −1/(W·B) Σ_envs Σ_pieces [ Σ_k γ^(k−k0) r_k + γ^(k1−k0) V'(o_k1) ],
   a piece being the stretch of one episode inside the window (k0 its first period): it ends at the window's
   end (bootstrapped with the target critic V' of the last observation, gradient through that observation),
   at a termination (no bootstrap: a crashed episode's value is its rewards) or at a truncation (bootstrapped
   with V' of the last observation before the reset: the task resets an env inside its step, so the state
   it reached is never observed; the previous one stands in, an error of one period of reward);
   the gradient is norm-clipped (`clip`) and Adam steps the actor;
3. critic: the TD(λ) targets of the window's (detached) rewards and target values, regressed for
   `critic_epochs` passes of `critic_minibatches` minibatches (Adam); the target critic follows by Polyak
   averaging (V' ← α V' + (1 − α) V);
4. `observe` (if given) sees the window's observations after the updates (running normalisers are updated
   there, not inside the window: their statistics are saved by autograd).

Gradient shaping is `diffquad.optim.rollout`'s: the window is its truncation (the state is detached between
windows), `decay` its per-period state-gradient decay γ_g (`decay_grad`, `GradConfig`), applied through the
task's `state_hook`.
`critic=None` runs short-horizon back-propagation without a value beyond the window (the loss is then the
windows' rewards only: a policy that is myopic beyond W).
`inputs` (optional) maps each observation of the window before the actor and the target critic read it, with
the same values: where an input's gradient path is to be cut or scaled (`scale_grad`), e.g. a finite
difference of the state whose normalised derivative would dominate the back-propagated gradient.
`penalty` (optional) maps the actor's outputs u [B, A] of each period to a cost [B] subtracted from that
period's reward in the actor loss only (the critic's targets and every reported reward are the task's): a
gradient where the task's clips pass none, e.g. out of the rotors' dead zone at a = −1.

Non-differentiable corners (what the gradient sees there):
  resets: a reset env's new state, vehicle, reference and observer state are data (written into the batch
      with `index_copy`/`torch.where`); no gradient crosses a reset, and the return restarts there;
  terminations and the crash penalty: indicators, gradient 0 (the position reward exp(−‖e‖/s) falls off
      before the position limit and carries the gradient that keeps an env away from it);
  the action map ω = ω_max sqrt((a + 1)/2): its derivative is infinite at a = −1; the task bounds it
      (`diffquad.envs.task.SQRT_GRAD_FLOOR`); the clips to a ∈ [−1, 1] and to [ω_min, ω_max] pass no gradient
      where they bind (a saturated rotor is not pushed back by the gradient);
  motor noise: drawn from the simulator's generator independently of the actions, so it is data (the
      gradient is that of the noise sequence drawn);
  ‖·‖ at 0 in the tracking errors: torch's subgradient 0; `nan_to_num` of a diverged env: gradient 0.
The reward terms are the task's own (`RewardWeights`: smooth where they are not indicators); their exp(−e/s)
kernels' gradient vanishes far from the command, which `RewardWeights.grad_floor` bounds below for training
through the task without changing any reward value.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from diffquad.core.rotation import yaw_from_quat
from diffquad.optim.rollout import GradConfig, decay_grad

Obs = dict[str, Tensor]


@dataclass(frozen=True)
class APGConfig:
    """SHAC settings: horizon W (periods per window), γ, λ (TD(λ) of the critic targets), Adam learning rates
    and betas, gradient-norm clip of the actor (and of the critic), per-period state-gradient decay, critic
    passes per window, the target critic's Polyak α, `random_start`: spread the envs' episode clocks over an
    episode at the start (as PPO's runner does), so that resets do not come in one wave; `linear_lr`: both
    learning rates fall linearly to 0 over the run (`APGTrainer.step(total)`), as SHAC's do."""

    horizon: int = 32
    gamma: float = 0.99
    lam: float = 0.95
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    betas: tuple[float, float] = (0.7, 0.95)
    clip: float = 1.0
    decay: float = 1.0
    critic_epochs: int = 4
    critic_minibatches: int = 4
    target_alpha: float = 0.2
    random_start: bool = True
    linear_lr: bool = False

    def __post_init__(self) -> None:
        for name in ("horizon", "critic_epochs", "critic_minibatches"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"APGConfig.{name} must be an integer ≥ 1, got {v!r}")
        for name in ("gamma", "lam", "target_alpha"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v <= 1):
                raise ValueError(f"APGConfig.{name} must be in [0, 1], got {v!r}")
        for name in ("actor_lr", "critic_lr", "clip"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v < math.inf):
                raise ValueError(f"APGConfig.{name} must be a positive number, got {v!r}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"APGConfig.betas must be two numbers in [0, 1), got {self.betas!r}")
        GradConfig(decay=self.decay)  # its check: (0, 1]


def _value(critic: nn.Module, obs: Obs) -> Tensor:
    v = critic(obs)
    return v.squeeze(-1) if v.dim() > 1 else v


class APGTrainer:
    """See the module docstring. task: a `QuadTask` (auto-reset); actor: observation groups → the spec's
    outputs u [B, num_actions] (deterministic, differentiable, a function of the current observations); critic:
    observation groups → value [B] or [B,1] (or None); observe: called with each window step's observations
    (detached) after the updates; inputs: the map of the window's observations, penalty: the cost of the
    actions in the actor loss (module docstring)."""

    def __init__(self, task, actor: nn.Module, critic: nn.Module | None, cfg: APGConfig | None = None,
                 observe: Callable[[Obs], None] | None = None, inputs: Callable[[Obs], Obs] | None = None,
                 penalty: Callable[[Tensor], Tensor] | None = None) -> None:
        self.task, self.actor, self.critic = task, actor, critic
        self.penalty = penalty
        self.inputs = (lambda obs: obs) if inputs is None else inputs
        self.cfg = cfg = APGConfig() if cfg is None else cfg
        if not isinstance(cfg, APGConfig):
            raise ValueError(f"cfg must be an APGConfig, got {type(cfg).__name__}")
        self.observe = observe
        self.actor_opt = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr, betas=cfg.betas)
        self.target = None
        if critic is not None:
            self.target = copy.deepcopy(critic)
            for p in self.target.parameters():
                p.requires_grad_(False)
            self.critic_opt = torch.optim.Adam(critic.parameters(), lr=cfg.critic_lr, betas=cfg.betas)
        if cfg.decay < 1.0:  # before the step's observation and reward read the state
            task.state_hook = lambda state: decay_grad(state, cfg.decay)
        self.iteration = 0
        self.env_steps = 0
        if cfg.random_start:
            g = task.generator
            task.episode_length_buf = torch.randint(task.max_episode_length, (task.num_envs,), generator=g,
                                                    device=task.device)

    # ------------------------------------------------------------------ one window
    def _rollout(self) -> tuple[Tensor, dict]:
        """The window's actor loss (with its graph) and what the critic update needs."""
        cfg, task = self.cfg, self.task
        task.detach_()
        obs = self.inputs(task.observations())
        B, W = task.num_envs, cfg.horizon
        acc = disc = total = None  # discounted rewards of the current piece, γ^(k − k0), the sum of the pieces
        seen, rewards, terms, truncs = [], [], [], []
        for _ in range(W):
            u = self.actor(obs)
            nxt, r, term, trunc = task.step(u)
            if acc is None:  # in the rewards' dtype
                acc, disc, total = torch.zeros_like(r), torch.ones_like(r), r.new_zeros(())
            seen.append({k: v.detach() for k, v in obs.items()})
            rewards.append(r.detach())
            terms.append(term)
            truncs.append(trunc)
            acc = acc + disc * (r if self.penalty is None else r - self.penalty(u))
            done = term | trunc
            if self.target is not None and bool(trunc.any()):
                acc = acc + torch.where(trunc, disc * cfg.gamma * _value(self.target, obs), torch.zeros_like(acc))
            total = total + torch.where(done, acc, torch.zeros_like(acc)).sum()
            acc = torch.where(done, torch.zeros_like(acc), acc)
            disc = torch.where(done, torch.ones_like(disc), disc * cfg.gamma)
            obs = self.inputs(nxt)
        if self.target is not None:
            acc = acc + disc * _value(self.target, obs)
        total = total + acc.sum()
        seen.append({k: v.detach() for k, v in obs.items()})
        self.env_steps += W * B
        return -total / (W * B), {"obs": seen, "reward": torch.stack(rewards), "term": torch.stack(terms),
                                  "trunc": torch.stack(truncs)}

    def _actor_step(self, loss: Tensor) -> float:
        self.actor_opt.zero_grad()
        if self.critic is not None:
            self.critic.zero_grad()
        loss.backward()
        params = [p for g in self.actor_opt.param_groups for p in g["params"] if p.grad is not None]
        norm = float(torch.nn.utils.clip_grad_norm_(params, self.cfg.clip)) if params else 0.0
        if math.isfinite(norm):  # a non-finite gradient (a diverged env's corner) skips the step
            self.actor_opt.step()
        return norm

    @torch.no_grad()
    def _targets(self, data: dict) -> tuple[Obs, Tensor]:
        """TD(λ) targets [W·B] of the window (target critic values) and the observations they belong to."""
        cfg, obs = self.cfg, data["obs"]
        W = len(obs) - 1
        values = torch.stack([_value(self.target, o) for o in obs])  # [W+1, B]
        g = values[W]
        out = []
        for k in reversed(range(W)):
            r, term, trunc = data["reward"][k], data["term"][k], data["trunc"][k]
            cont = r + cfg.gamma * ((1 - cfg.lam) * values[k + 1] + cfg.lam * g)
            g = torch.where(term, r, torch.where(trunc, r + cfg.gamma * values[k], cont))
            out.append(g)
        targets = torch.stack(out[::-1]).reshape(-1)
        flat = {key: torch.cat([o[key] for o in obs[:W]]) for key in obs[0]}
        return flat, targets

    def _critic_step(self, data: dict) -> float:
        cfg = self.cfg
        flat, targets = self._targets(data)
        n = targets.shape[0]
        size = max(1, n // cfg.critic_minibatches)
        losses = []
        for _ in range(cfg.critic_epochs):
            perm = torch.randperm(n, device=targets.device)
            for i in range(0, n - size + 1, size):
                idx = perm[i:i + size]
                loss = ((_value(self.critic, {k: v[idx] for k, v in flat.items()}) - targets[idx]) ** 2).mean()
                self.critic_opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.clip)
                self.critic_opt.step()
                losses.append(float(loss.detach()))
        with torch.no_grad():
            a = cfg.target_alpha
            for pt, p in zip(self.target.parameters(), self.critic.parameters(), strict=True):
                pt.mul_(a).add_(p, alpha=1 - a)
            for bt, b in zip(self.target.buffers(), self.critic.buffers(), strict=True):
                bt.copy_(b)
        return sum(losses) / len(losses)

    def _set_lr(self, total: int | None) -> None:
        if not self.cfg.linear_lr or total is None:
            return
        f = max(0.0, 1.0 - self.iteration / max(total, 1))
        for opt, lr in ((self.actor_opt, self.cfg.actor_lr), (getattr(self, "critic_opt", None), self.cfg.critic_lr)):
            if opt is not None:
                for g in opt.param_groups:
                    g["lr"] = lr * f

    def step(self, total: int | None = None) -> dict:
        """One iteration (window, actor step, critic step, `observe`) of a run of `total` iterations (what
        `linear_lr` decays over); returns its numbers."""
        self._set_lr(total)
        t0 = time.time()
        loss, data = self._rollout()
        t1 = time.time()
        norm = self._actor_step(loss)
        t2 = time.time()
        critic_loss = self._critic_step(data) if self.critic is not None else None
        if self.observe is not None:
            for o in data["obs"][:-1]:
                self.observe(o)
        self.iteration += 1
        return {"iteration": self.iteration, "actor_loss": float(loss.detach()), "grad_norm": norm,
                "critic_loss": critic_loss, "mean_reward": float(data["reward"].mean()),
                "terminations": int(data["term"].sum()), "forward_s": t1 - t0, "backward_s": t2 - t1,
                "wall_s": time.time() - t0, "env_steps": self.env_steps}

    # ------------------------------------------------------------------ resumption
    def state_dict(self) -> dict:
        st = {"actor_optimizer": self.actor_opt.state_dict(), "iteration": self.iteration,
              "env_steps": self.env_steps}
        if self.critic is not None:
            st["target"] = self.target.state_dict()
            st["critic_optimizer"] = self.critic_opt.state_dict()
        return st

    def load_state_dict(self, st: dict) -> None:
        """Continue from `state_dict()` (the actor's and critic's weights are the caller's to load)."""
        self.actor_opt.load_state_dict(st["actor_optimizer"])
        if self.critic is not None:
            self.target.load_state_dict(st["target"])
            self.critic_opt.load_state_dict(st["critic_optimizer"])
        self.iteration, self.env_steps = int(st["iteration"]), int(st["env_steps"])


def scale_grad(x: Tensor, factor: float) -> Tensor:
    """x with its value unchanged and its backward gradient multiplied by `factor` (0: x held as data)."""
    if factor == 1.0:
        return x
    d = x.detach()
    return d if factor == 0.0 else d + factor * (x - d)


@torch.no_grad()
def validate(task, actor: Callable[[Obs], Tensor], steps: int | None = None) -> dict:
    """Deterministic flight of `actor` on `task` (a fresh task from a validation seed) for `steps` periods
    (default one episode): mean return per env (undiscounted rewards; an env that terminates is reset and flies
    on), mean position RMSE (m, per env over its periods, a diverged period counting the task's position
    limit), mean heading RMSE (deg, the same way) and the share of envs never terminated."""
    steps = task.max_episode_length if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"validation steps must be ≥ 1, got {steps!r}")
    obs = task.observations()
    ret = torch.zeros(task.num_envs, device=task.device)
    e2 = torch.zeros(task.num_envs, device=task.device)
    h2 = torch.zeros(task.num_envs, device=task.device)
    ok = torch.ones(task.num_envs, dtype=torch.bool, device=task.device)
    n_h = torch.zeros(task.num_envs, device=task.device)
    for _ in range(steps):
        obs, r, term, trunc = task.step(actor(obs))
        ret += r
        e = task.last_errors["position_error"].nan_to_num(task.cfg.max_pos_error).clamp(max=task.cfg.max_pos_error)
        e2 += e ** 2
        kept = ~(term | trunc)  # a reset env's state is its next episode's start: its heading is not counted
        d = yaw_from_quat(task.sim.state.quat) - task.traj(task.sim.t).yaw
        h = torch.rad2deg(torch.atan2(torch.sin(d), torch.cos(d))).nan_to_num(180.0)
        h2 += torch.where(kept, h ** 2, torch.zeros_like(h))
        n_h += kept.to(n_h.dtype)
        ok &= ~term
    return {"return": float(ret.mean()), "rmse": float((e2 / steps).sqrt().mean()),
            "heading_deg": float((h2 / n_h.clamp_min(1)).sqrt().mean()), "success": float(ok.float().mean()),
            "env_steps": steps * task.num_envs}


__all__ = ["APGConfig", "APGTrainer", "scale_grad", "validate"]
