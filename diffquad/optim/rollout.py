"""Batched differentiable rollout losses: fly a batch of trials, reduce the recording to one scalar.

A `Flight` is what one rollout needs: a controller, the `Trials` it flies (vehicles, reference models,
trajectories, scenario draw) and optionally replacement disturbances and a shorter horizon. Whatever is being
optimised (controller gains now, disturbance parameters later) enters through the function that builds the
`Flight` from the decoded parameter values; this module names no controller.

Loss of one env (`LossConfig`), averaged over the T + 1 control instants of the recording:

    ℓ = mean_k min(‖x_k − x_d,k‖², e_max²)                        [m²]
        + heading_weight · mean_k wrap(ψ_k − ψ_d,k)²               [heading_weight in m²/rad²]
        + effort_weight  · mean_k mean_i ((u_k,i − ω_hover,i) / ω_max)²   [effort_weight in m²]

with u the commanded rotor speeds (rad/s) and ω_hover, ω_max those of the env's reference model. The per-step
cap e_max (default 5 m, the harness's failure threshold) keeps a lost trial from dominating the batch (its
gradient vanishes beyond the cap); a diverged env (non-finite state) counts e_max² at every instant, with no
gradient. The batch loss is the mean of ℓ over envs.

Other objectives (`LossConfig.objective`): "rmse", ℓ = sqrt(mean_k ‖x_k − x_d,k‖²) [m], and "max",
ℓ = max_k ‖x_k − x_d,k‖ [m] (both uncapped; a diverged env counts e_max); `maximize=True` negates ℓ, so that
minimising the loss maximises the objective (the adversarial search: a diverged env is then the best
possible, −e_max). The weights apply to "tracking" only.

Long horizons (`GradConfig`), applied to the simulator state after every control period:

* `decay` γ ∈ (0, 1]: the state's gradient is multiplied by γ per period (identity in the forward pass), so
  a loss term k periods later reaches a state through at most γ^k of its sensitivity;
* `window` W s: truncated back-propagation, the state is detached every W seconds (the loss terms of one
  window see the gains' effect through the dynamics of that window only).
Controller-internal states (integrators, filters, adaptation) and the latency buffer are not truncated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from diffquad.control.controller import Controller
from diffquad.core.disturbance import Disturbances
from diffquad.core.sim import QuadSim
from diffquad.evaluation.closed_loop import Recording, fly
from diffquad.evaluation.harness import E_MAX, Trials
from diffquad.evaluation.stacking import make_sim

#: `LossConfig.objective` choices
OBJECTIVES = ("tracking", "rmse", "max")


@dataclass(frozen=True)
class LossConfig:
    """Weights of the rollout loss (see the module docstring): heading_weight (m²/rad²), effort_weight (m²),
    e_max (m) per-step error cap; objective "tracking" (that loss), "rmse" or "max" (m); maximize: negate."""

    heading_weight: float = 0.0
    effort_weight: float = 0.0
    e_max: float = E_MAX
    objective: str = "tracking"
    maximize: bool = False

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(f"unknown loss objective {self.objective!r}; allowed: {', '.join(OBJECTIVES)}")
        for name in ("heading_weight", "effort_weight"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number ≥ 0, got {v!r}")
        if not (math.isfinite(self.e_max) and self.e_max > 0):
            raise ValueError(f"e_max must be a finite number > 0, got {self.e_max!r}")


@dataclass(frozen=True)
class GradConfig:
    """Gradient shaping over long horizons: per-period decay γ ∈ (0, 1] and truncation window (s, None = the
    whole flight)."""

    decay: float = 1.0
    window: float | None = None

    def __post_init__(self) -> None:
        if not (0 < self.decay <= 1):
            raise ValueError(f"gradient decay must be in (0, 1], got {self.decay!r}")
        if self.window is not None and not (math.isfinite(self.window) and self.window > 0):
            raise ValueError(f"truncation window must be a positive number of seconds or None, got {self.window!r}")


@dataclass(eq=False)
class Flight:
    """One rollout: `controller` flies `trials` (disturbances: `trials.disturbances()` unless given) for
    `duration` s (default the trials' duration); `noise_tiles`: the motor noise of the batch is that many
    copies of the noise of its first B / noise_tiles envs (`QuadSim`'s option: a batch of tiled copies of the
    same trials gives every copy of a trial the same noise, whatever the number of copies)."""

    controller: Controller
    trials: Trials
    disturbances: Disturbances | None = None
    duration: float | None = None
    noise_tiles: int = 1

    @property
    def horizon(self) -> float:
        return self.trials.duration if self.duration is None else float(self.duration)

    @property
    def env_seconds(self) -> float:
        """Simulated seconds of this rollout summed over envs (the budget unit)."""
        return self.trials.num_trials * self.horizon


class _ScaleGrad(torch.autograd.Function):
    """Identity forward; the backward multiplies the gradient by `factor`."""

    @staticmethod
    def forward(ctx, x: Tensor, factor: float) -> Tensor:
        ctx.factor = factor
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g: Tensor):
        return g * ctx.factor, None


def decay_grad(x, factor: float):
    """`x` (a tensor, or anything with `map`, e.g. a `QuadState`) unchanged forward, its gradient multiplied by
    `factor` backward: the per-period decay γ of `GradConfig`."""
    if isinstance(x, Tensor):
        return _ScaleGrad.apply(x, factor)
    return x.map(lambda t: _ScaleGrad.apply(t, factor))


class ShapedGradSim(QuadSim):
    """`QuadSim` whose state gradient is decayed every period and/or detached every `window_steps` periods."""

    def __init__(self, *args, decay: float = 1.0, window_steps: int | None = None, **kw) -> None:
        self.decay = float(decay)
        self.window_steps = window_steps
        super().__init__(*args, **kw)

    def step(self, command: Tensor):
        super().step(command)
        if self.window_steps is not None and self.steps % self.window_steps == 0:
            self.state = self.state.detach()
        elif self.decay < 1.0 and torch.is_grad_enabled():
            self.state = decay_grad(self.state, self.decay)
        return self.state


def flight_sim(flight: Flight, grad: GradConfig | None = None, compile: bool = False) -> QuadSim:
    """The simulator of a flight (`diffquad.evaluation.stacking.make_sim`: the trials' vehicles and
    disturbances, motor noise seeded like the harness's, reset to the trials' initial state); a
    `ShapedGradSim` when `grad` is given; `compile`: its period compiled (`QuadSim(compile=True)`). A scenario
    draw with a `latency_ring` (the robust objective's) fixes the latency ring's length at that + 1."""
    tr = flight.trials
    d = flight.disturbances if flight.disturbances is not None else tr.disturbances()
    tiles = {} if flight.noise_tiles == 1 else {"noise_tiles": flight.noise_tiles}
    ring = getattr(tr.sample, "latency_ring", None)
    if ring is not None and flight.disturbances is None:
        tiles["max_latency_steps"] = int(ring)
    if compile:
        tiles["compile"] = True
    if grad is None:
        return make_sim(tr.true_params, tr.dt, d, tr.seed, tr.init_state, **tiles)
    steps = None if grad.window is None else max(1, round(grad.window / tr.dt))
    return make_sim(tr.true_params, tr.dt, d, tr.seed, tr.init_state, ShapedGradSim, decay=grad.decay,
                    window_steps=steps, **tiles)


def env_losses(rec: Recording, reference, cfg: LossConfig, heading_scale: Tensor | None = None) -> Tensor:
    """Per-env loss ℓ [B] of a recording (see the module docstring); `reference` is the reference model
    (`QuadParams` [B]) the effort term is normalised by. `heading_scale` [B] (tracking objective only): each
    env's heading term × its value (`diffquad.optim.problem.trial_losses`: the robust batch's nominal share)."""
    e2 = ((rec.pos - rec.pos_des) ** 2).sum(-1)  # [T+1, B]
    if cfg.objective != "tracking":
        val = e2.mean(0).sqrt() if cfg.objective == "rmse" else e2.amax(0).sqrt()
        lost = rec.diverged | ~torch.isfinite(val)
        val = torch.where(lost, torch.full_like(val, cfg.e_max), val)
        return -val if cfg.maximize else val
    per_step = e2.clamp(max=cfg.e_max ** 2)
    if cfg.heading_weight:
        d = rec.yaw - rec.yaw_des
        head = torch.atan2(torch.sin(d), torch.cos(d)) ** 2  # [T+1, B] rad²
        if heading_scale is None:
            per_step = per_step + cfg.heading_weight * head
    loss = per_step.mean(0)
    if cfg.effort_weight:
        hover = reference.hover_rotor_speeds()  # [B, 4]
        u = (rec.command - hover) / reference.omega_max[:, None]
        loss = loss + cfg.effort_weight * (u ** 2).mean(-1).mean(0)
    if cfg.heading_weight and heading_scale is not None:
        loss = loss + cfg.heading_weight * heading_scale * head.mean(0)
    lost = rec.diverged | ~torch.isfinite(loss)
    loss = torch.where(lost, torch.full_like(loss, cfg.e_max ** 2), loss)
    return -loss if cfg.maximize else loss


def max_errors(rec: Recording) -> Tensor:
    """Each env's largest position error over the recording [B] (m; inf where the state diverged)."""
    e = ((rec.pos - rec.pos_des) ** 2).sum(-1).sqrt().amax(0)
    return torch.where(rec.diverged | ~torch.isfinite(e), torch.full_like(e, math.inf), e)


def fly_flight(flight: Flight, grad: GradConfig | None = None, compile: bool | str = False) -> Recording:
    """Fly `flight` (differentiably when grad mode is on; `grad` shapes the state gradient). `compile`
    (`COMPILE_CHOICES`; each the same flight as the eager loop to float32 round-off): True, the per-period
    compiled loop (`QuadSim(compile=True)` and `fly(..., compile=True)`); "graph", the whole period as one
    inductor graph with autograd (`fly(..., compile="graph")`: one fused forward and one fused backward call
    per period, built once per key and cached on disk; no gradient shaping, `GradConfig()`); default False,
    the eager reference loop."""
    check_compile(compile, grad)
    sim = flight_sim(flight, grad, compile is True)
    return fly(sim, flight.controller, flight.trials.trajectory, flight.trials.reference_params, flight.horizon,
               compile=compile)


#: `fly_flight`'s `compile` values: the eager loop, the per-period compiled loop, the period as one graph
COMPILE_CHOICES = (False, True, "graph")


def check_compile(compile, grad: GradConfig | None = None) -> None:
    """ValueError unless `compile` is one of `COMPILE_CHOICES` and, for "graph", `grad` shapes nothing."""
    if compile is False or compile is True or compile == "graph":
        shaped = grad is not None and (grad.decay != 1.0 or grad.window is not None)
        if compile == "graph" and shaped:
            raise ValueError("compile 'graph' flies without gradient shaping (grad_decay 1, no window), "
                             f"got decay {grad.decay!r}, window {grad.window!r}: use the per-period loop")
        return
    raise ValueError("compile must be False (eager), True (the per-period compiled loop) or 'graph' (the "
                     f"whole period as one graph), got {compile!r}")


def flight_loss(flight: Flight, cfg: LossConfig | None = None, grad: GradConfig | None = None,
                compile: bool | str = False) -> tuple[Tensor, Recording]:
    """The batch loss (scalar tensor, m²) of one flight (default `LossConfig()`) and its recording."""
    rec = fly_flight(flight, grad, compile)
    return env_losses(rec, flight.trials.reference_params, cfg or LossConfig()).mean(), rec


@dataclass
class Score:
    """Held-out numbers of one parameter vector: loss (m²), mean position RMSE (m, over the successful
    trials, as the harness reports it), success rate, and the simulated env-seconds it cost; `per_env` the
    trials' losses, `max_err` their largest position errors (m; inf for a diverged trial)."""

    loss: float
    rmse: float | None
    success_rate: float
    env_seconds: float
    per_env: list[float] = field(default_factory=list)
    max_err: list[float] = field(default_factory=list)


__all__ = ["COMPILE_CHOICES", "OBJECTIVES", "Flight", "GradConfig", "LossConfig", "Score", "ShapedGradSim",
           "check_compile", "decay_grad", "env_losses", "flight_loss", "flight_sim", "fly_flight",
           "max_errors"]
