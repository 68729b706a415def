"""A rollout optimisation problem: a parameter space, how parameters become a flight, and the trial streams.

`Problem` ties together a `ParamSpace`, a `build(values, trials) -> Flight` function (values: the decoded
parameters, name → tensor, still carrying their graph), a stream of training batches (`train_trials(i)`, a
fresh batch of trials for iteration i) and a fixed held-out batch (sampled from another seed stream). It
offers what the optimisers need, with the simulated cost of each call in env-seconds (envs × simulated s):

* `loss_grad(z, trials)`: the training loss and d loss / d z (forward and backward CPU times measured, so the
  backward pass can be charged as the forward seconds it costs);
* `losses(zs, trials)`: the losses of several parameter vectors on the same trials, without gradients (all
  candidates flown as one stacked batch where the flights allow it);
* `score(z)`: loss, mean RMSE, success rate and each trial's largest error on the held-out trials.

Trials whose sample marks some envs `nominal` (a bool [B] mask: `diffquad.optim.robust`'s nominal share) weigh
the heading term on those envs alone: each nominal env's heading term × 1 / (the share of nominal envs), the
others' × 0, so the batch mean keeps the loss's heading weight.

`reduce="sum"` (per-trial problems, whose parameters are one slice per trial: `Param(per_trial=True)`) sums
the envs' losses instead of averaging them, so each trial's slice of the gradient is that of its own loss;
`loss_grad` returns the per-env losses too and `env_losses(z, trials)` gives them without gradients.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import torch
from torch import Tensor

from diffquad.evaluation.closed_loop import Recording
from diffquad.evaluation.harness import Trials, fly_controllers, score
from diffquad.optim.params import ParamSpace
from diffquad.optim.rollout import (
    Flight,
    GradConfig,
    LossConfig,
    Score,
    check_compile,
    env_losses,
    fly_flight,
    max_errors,
)

Build = Callable[[dict[str, Tensor], Trials], Flight]


def trial_losses(rec: Recording, trials: Trials, cfg: LossConfig) -> Tensor:
    """Per-env loss [B] of `rec` flown on `trials` (`env_losses`), with the heading term on the nominal envs
    alone where `trials.sample` marks some (module docstring)."""
    nominal = getattr(trials.sample, "nominal", None)
    if nominal is None or cfg.maximize:
        return env_losses(rec, trials.reference_params, cfg)
    w = nominal.to(rec.pos.dtype)
    return env_losses(rec, trials.reference_params, cfg, heading_scale=w / w.mean())


@contextmanager
def gc_paused():
    """Python's cyclic garbage collector off for the block, on again after it where it was on. A flight
    allocates ~10⁵ tensors (a compiled substep at 64 envs returns ≈ 120, most saved for the backward pass),
    and their Python wrappers trigger collections that traverse every young tensor: ≈ 14 % of a compiled
    training forward (docs/benchmarks.md, "Gain tuning"). What a flight frees, reference counting frees;
    the few cycles it leaves are collected once the collector runs again. Changes no value."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


@dataclass
class GradResult:
    """One differentiable evaluation: loss (m²), gradient d loss / d z [D] (float64, CPU), forward and backward
    CPU times of this process (s: `time.process_time`, so other processes on a shared machine do not skew
    their ratio), simulated env-seconds of the forward pass, the per-env losses [B] (float64, CPU)."""

    loss: float
    grad: Tensor
    forward_s: float
    backward_s: float
    env_seconds: float
    per_env: Tensor | None = None


class Problem:
    """See the module docstring. `dtype`: the dtype the decoded values are cast to before `build` (the
    simulation's; z itself is float64). `compile`: every flight through the compiled closed loop
    (`diffquad.optim.rollout.fly_flight`; "graph": the differentiable and held-out flights as one graph per
    period, the gradient-free ones through the per-period loop); default the eager one."""

    def __init__(self, space: ParamSpace, build: Build, train_trials: Callable[[int], Trials], heldout: Trials,
                 loss: LossConfig | None = None, grad: GradConfig | None = None, dtype=torch.float32,
                 reduce: str = "mean", compile: bool | str = False) -> None:
        if reduce not in ("mean", "sum"):
            raise ValueError(f"reduce must be 'mean' or 'sum', got {reduce!r}")
        self.reduce = reduce
        check_compile(compile, grad)
        self.compile = compile
        self.space = space
        self.build = build
        self.train_trials = train_trials
        self.heldout = heldout
        self.loss_cfg = LossConfig() if loss is None else loss
        self.grad_cfg = GradConfig() if grad is None else grad
        self.dtype = dtype

    def values(self, z: Tensor) -> dict[str, Tensor]:
        """Decoded parameters of z, cast to the simulation dtype (differentiable)."""
        return {k: v.to(self.dtype) for k, v in self.space.decode(z).items()}

    # ------------------------------------------------------------------ differentiable
    def loss_grad(self, z: Tensor, trials: Trials) -> GradResult:
        """Training loss of z [D] on `trials` and its gradient (with the problem's gradient shaping)."""
        zl = z.detach().clone().requires_grad_(True)
        with gc_paused():
            t0 = time.process_time()
            flight = self.build(self.values(zl), trials)
            rec = fly_flight(flight, self.grad_cfg, self.compile)
            per_env = trial_losses(rec, trials, self.loss_cfg)
            loss = per_env.sum() if self.reduce == "sum" else per_env.mean()
            t1 = time.process_time()
            # a loss with no graph (e.g. a truncation window of one period detaches every sample): zero gradient
            (g,) = torch.autograd.grad(loss, zl, allow_unused=True) if loss.requires_grad else (None,)
            t2 = time.process_time()
            del rec, loss  # the graph goes while the collector is still off
        g = torch.zeros_like(zl) if g is None else g
        return GradResult(float(per_env.detach().mean()), g.detach().double().cpu(), t1 - t0, t2 - t1,
                          flight.env_seconds, per_env.detach().double().cpu())

    # ------------------------------------------------------------------ gradient-free
    @torch.no_grad()
    def recordings(self, zs: Sequence[Tensor], trials: Trials):
        """Recordings of every z on the same trials (one stacked flight if every flight uses the trials' own
        disturbances and horizon), and the env-seconds they cost."""
        with gc_paused():
            return self._recordings(zs, trials)

    def _recordings(self, zs: Sequence[Tensor], trials: Trials):
        flights = [self.build(self.values(z), trials) for z in zs]
        cost = sum(f.env_seconds for f in flights)
        same = all(f.disturbances is None and f.horizon == flights[0].horizon for f in flights)
        if same and len(flights) > 1:
            recs = fly_controllers(
                {str(i): f.controller for i, f in enumerate(flights)}, true_params=trials.true_params,
                reference_params=trials.reference_params, disturbances=trials.disturbances,
                trajectory=trials.trajectory, dt=trials.dt, duration=flights[0].horizon, seed=trials.seed,
                init_state=trials.init_state, stack=True, compile=bool(self.compile))
            return [recs[str(i)] for i in range(len(flights))], cost
        return [fly_flight(f, compile=bool(self.compile)) for f in flights], cost

    def losses(self, zs: Sequence[Tensor], trials: Trials) -> tuple[list[float], float]:
        """The loss (m²) of every z on the same trials, and the env-seconds it cost."""
        recs, cost = self.recordings(zs, trials)
        return [float(trial_losses(r, trials, self.loss_cfg).mean()) for r in recs], cost

    def env_losses(self, z: Tensor, trials: Trials) -> tuple[Tensor, float]:
        """The per-env losses [B] (float64, CPU) of z on `trials` without gradients, and their env-seconds."""
        (rec,), cost = self.recordings([z], trials)
        return trial_losses(rec, trials, self.loss_cfg).detach().double().cpu(), cost

    def score(self, z: Tensor, trials: Trials | None = None) -> Score:
        """Loss, mean RMSE and success rate of z on the held-out trials (or `trials`). Compiled, z is flown as
        `loss_grad` flies it (grad mode on, z requiring grad; the graph is dropped unused), so the graphs
        compiled for training serve held-out trials of the training batch's size without a second compile."""
        trials = self.heldout if trials is None else trials
        if self.compile:
            with torch.enable_grad(), gc_paused():
                flight = self.build(self.values(z.detach().clone().requires_grad_(True)), trials)
                rec = fly_flight(flight, self.grad_cfg, self.compile)
            rec = Recording(**{k: ({n: x.detach() for n, x in v.items()} if k == "stats" else v.detach())
                               for k, v in vars(rec).items()})
            cost = flight.env_seconds
        else:
            (rec,), cost = self.recordings([z], trials)
        per_env = trial_losses(rec, trials, self.loss_cfg).detach().double().cpu()
        s = score("heldout", rec, self.loss_cfg.e_max, keep_recording=False).summary
        return Score(loss=float(per_env.mean()), rmse=s["pos_rmse_mean"], success_rate=float(s["success_rate"]),
                     env_seconds=cost, per_env=per_env.tolist(), max_err=max_errors(rec).detach().cpu().tolist())


__all__ = ["Build", "GradResult", "Problem", "gc_paused", "trial_losses"]
