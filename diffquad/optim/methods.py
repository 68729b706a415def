"""Optimisers of a `Problem` under one budget: Adam through the differentiable simulator, CMA-ES and random
search without gradients.

Budget unit: simulated env-seconds (envs × simulated seconds of every rollout). A forward rollout of B envs
over H s costs B·H; a backward pass is charged as the forward seconds it costs, B·H · (backward CPU time /
forward CPU time of this process), measured on every gradient evaluation. Held-out evaluations are counted
separately (`heldout_env_seconds`), not charged: every method evaluates the same held-out trials equally
often. Wall time is reported too.

Per iteration i (training batch `problem.train_trials(i)`: fresh trials every iteration, the same for every
candidate of that iteration):

* `adam`: one gradient of the training loss (divided by the held-out loss of the starting point, so the
  scale is ≈ 1 whatever the setting), gradient-norm clipping (`clip`), an Adam step of `lr` in z, then
  projection into the parameter boxes; a non-finite gradient skips the step (counted in the history).
* `cmaes`: one generation of CMA-ES (`cma` library; `popsize` candidates, initial step `sigma` in z; the
  candidates are projected before evaluation); the current point is the distribution mean.
* `random`: `popsize` candidates drawn uniformly in z₀ ± `spread` (per coordinate), flown with the incumbent
  on the same batch; the incumbent is replaced by a candidate that beats it there.

Every `eval_every` iterations (and after the last) the current point is scored on the held-out trials; the
best held-out point (by held-out loss) is kept. The starting point is scored first (iteration 0).

With a curriculum (`search(..., curriculum=c)`, e.g. `diffquad.optim.robust.LatencyCurriculum`: `level`,
`top`, `flown(score)`, `set(level)`, which moves the training and held-out trials): the start is scored at the
top level and, while it does not fly it, one level lower, down to 0; at every checkpoint, while the current
point flies its level, the level rises by one and the point is scored there again; a level reached so and not
flown at a checkpoint stays while its share of trials flown (`share(score)`, where the curriculum has one)
rose since the previous checkpoint, and otherwise falls back to the last level flown, where the search stays,
going on from the best point of that level (Adam with a fresh state, CMA-ES with a fresh distribution). The best point is the
one that flies the highest level (by held-out loss among those; losses of different levels are not compared);
a point scored at a level it does not fly is kept only while no point flies any level.

Per-trial problems (`SearchConfig(per_trial=True)`; parameters `Param(per_trial=True)`, a problem with
`reduce="sum"`): every iteration flies the same trials, `problem.heldout` (the trials the parameters belong
to), and each trial keeps its own best point, from the iterations' own evaluations (no held-out scoring):
`adam` evaluates z and its gradient, keeps each trial's slice of z where its loss improved, then steps (Adam
per coordinate; no loss normalisation or norm clipping, which would couple the trials); after the last step
the final z is evaluated once more without gradients (unless `final_eval` is off: then the caller evaluates
`final_z`). `random` evaluates z0, then draws `popsize` candidates z0 + spread · U(−1, 1)^D (projected) per
iteration and keeps each trial's best. `budget` stops either
(env-seconds, backward charged as above).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from diffquad.optim.params import ParamSpace
from diffquad.optim.problem import Problem
from diffquad.optim.rollout import Score

METHODS = ("adam", "cmaes", "random")
#: methods that need d loss / d parameters
GRADIENT_METHODS = ("adam",)


@dataclass(frozen=True)
class SearchConfig:
    """iterations (max), budget (env-seconds, None = no limit), eval_every (iterations), Adam `lr` (z units per
    step) and `clip` (gradient-norm limit of the normalised loss, None = off), `popsize` (cmaes / random;
    None: cma's default 4 + ⌊3 ln D⌋), `sigma` (cmaes initial step in z), `spread` (random: half-width in z;
    ln 4 = gains from ¼ to 4 × the start), `seed` (candidate draws), `per_trial` (a per-trial problem: the
    module docstring), `final_eval` (per-trial adam: evaluate the last step's point; False leaves it, as
    `final_z`, to the caller, which then owes its cost)."""

    method: str = "adam"
    iterations: int = 100
    budget: float | None = None
    eval_every: int = 5
    lr: float = 0.05
    clip: float | None = 1.0
    popsize: int | None = None
    sigma: float = 0.3
    spread: float = math.log(4.0)
    seed: int = 0
    per_trial: bool = False
    final_eval: bool = True

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; allowed: {', '.join(METHODS)}")
        for name, lo in (("iterations", 1), ("eval_every", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"{name} must be an integer ≥ {lo}, got {v!r}")
        for name in ("lr", "sigma", "spread"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if self.budget is not None and not (self.budget > 0):
            raise ValueError(f"budget must be > 0 env-seconds or None, got {self.budget!r}")
        if self.clip is not None and not (self.clip > 0):
            raise ValueError(f"clip must be > 0 or None, got {self.clip!r}")
        if self.popsize is not None and (isinstance(self.popsize, bool) or self.popsize < 2):
            raise ValueError(f"popsize must be an integer ≥ 2, got {self.popsize!r}")

    def population(self, dim: int) -> int:
        return self.popsize if self.popsize is not None else 4 + int(3 * math.log(dim))


@dataclass
class SearchResult:
    """best_z: the best held-out point; best / start: their held-out scores; final_z: the last point;
    history: one row per iteration (dicts, JSON-ready); env_seconds (charged), heldout_env_seconds, wall_s."""

    best_z: Tensor
    best: Score
    start: Score
    final_z: Tensor
    history: list[dict] = field(default_factory=list)
    env_seconds: float = 0.0
    heldout_env_seconds: float = 0.0
    wall_s: float = 0.0
    stopped: str = "iterations"
    levels: dict | None = None
    #: every held-out checkpoint (the start first): (iteration, z, score, level, flown), as scored last there
    checkpoints: list[tuple[int, Tensor, Score, int, bool]] = field(default_factory=list)


class _Adam:
    def __init__(self, problem: Problem, z0: Tensor, cfg: SearchConfig, scale: float) -> None:
        self.problem, self.cfg, self.scale = problem, cfg, scale
        self.z = z0.detach().clone().requires_grad_(True)
        self.opt = torch.optim.Adam([self.z], lr=cfg.lr)

    def current(self) -> Tensor:
        return self.z.detach().clone()

    def reset(self, z: Tensor) -> None:
        """Go on from z with a fresh Adam state."""
        self.z = z.detach().clone().requires_grad_(True)
        self.opt = torch.optim.Adam([self.z], lr=self.cfg.lr)

    def step(self, trials) -> tuple[float, float, dict]:
        r = self.problem.loss_grad(self.z, trials)
        g = r.grad / self.scale
        norm = float(g.norm())
        info = {"grad_norm": norm, "backward_factor": r.backward_s / max(r.forward_s, 1e-9), "skipped": False}
        cost = r.env_seconds * (1.0 + info["backward_factor"])
        if not math.isfinite(norm) or not math.isfinite(r.loss):
            info["skipped"] = True
            return r.loss, cost, info
        if self.cfg.clip is not None and norm > self.cfg.clip:
            g = g * (self.cfg.clip / norm)
        self.opt.zero_grad()
        self.z.grad = g.to(self.z.dtype)
        self.opt.step()
        with torch.no_grad():
            self.z.copy_(self.problem.space.project(self.z))
        return r.loss, cost, info


class _CMA:
    def __init__(self, problem: Problem, z0: Tensor, cfg: SearchConfig) -> None:
        self.problem, self.cfg = problem, cfg
        self.reset(z0)

    def reset(self, z: Tensor) -> None:
        """A fresh distribution around z."""
        import cma

        self.es = cma.CMAEvolutionStrategy(z.double().numpy(), self.cfg.sigma, {
            "popsize": self.cfg.population(self.problem.space.dim), "seed": self.cfg.seed + 1, "verbose": -9})

    def current(self) -> Tensor:
        return self.problem.space.project(torch.as_tensor(np.asarray(self.es.mean), dtype=torch.float64))

    def step(self, trials) -> tuple[float, float, dict]:
        xs = self.es.ask()
        zs = [self.problem.space.project(torch.as_tensor(np.asarray(x), dtype=torch.float64)) for x in xs]
        losses, cost = self.problem.losses(zs, trials)
        finite = [v if math.isfinite(v) else 1e30 for v in losses]
        self.es.tell(xs, finite)
        return float(min(finite)), cost, {"sigma": float(self.es.sigma)}


class _Random:
    def __init__(self, problem: Problem, z0: Tensor, cfg: SearchConfig) -> None:
        self.problem, self.cfg = problem, cfg
        self.z0 = z0.detach().double().clone()
        self.best = self.z0.clone()
        self.gen = torch.Generator().manual_seed(cfg.seed)

    def current(self) -> Tensor:
        return self.best.clone()

    def reset(self, z: Tensor) -> None:
        """z becomes the incumbent (candidates are still drawn around the start)."""
        self.best = z.detach().double().clone()

    def step(self, trials) -> tuple[float, float, dict]:
        n, d = self.cfg.population(self.problem.space.dim), self.problem.space.dim
        u = torch.rand(n, d, generator=self.gen, dtype=torch.float64) * 2 - 1
        cands = [self.problem.space.project(self.z0 + self.cfg.spread * u[i]) for i in range(n)]
        losses, cost = self.problem.losses([self.best, *cands], trials)
        k = min(range(len(losses)), key=lambda i: losses[i] if math.isfinite(losses[i]) else math.inf)
        if k > 0:
            self.best = cands[k - 1]
        return float(losses[k]), cost, {"replaced": k > 0}


class _Levels:
    """The curriculum's side of a search (module docstring): held-out scores at the right level and the best
    point by (flies its level, level, loss). Without a curriculum every score is at level 0."""

    def __init__(self, problem: Problem, curriculum) -> None:
        self.problem, self.cur = problem, curriculum
        self.held_s = 0.0
        self.best_z, self.best, self.best_level, self.best_key = None, None, -1, None
        self.flown_level, self.frozen, self.start_level = -1, False, 0
        self.restart: Tensor | None = None
        self.last_share: float | None = None  # the current level's share flown at the last score there
        self.checkpoints: list[tuple[int, Tensor, Score, int, bool]] = []

    @property
    def level(self) -> int:
        return 0 if self.cur is None else self.cur.level

    def _score(self, z: Tensor) -> Score:
        s = self.problem.score(z)
        self.held_s += s.env_seconds
        if self.cur is not None and self.cur.flown(s):
            self.flown_level = max(self.flown_level, self.level)
        self.keep(z, s)
        return s

    def start(self, z0: Tensor) -> Score:
        s = self._score(z0)
        while self.cur is not None and self.cur.level > 0 and not self.cur.flown(s):
            self.cur.set(self.cur.level - 1)
            s = self._score(z0)
        self.start_level = self.level
        self._remember(0, z0, s)
        return s

    def _remember(self, iteration: int, z: Tensor, s: Score) -> None:
        flown = self.cur is None or bool(self.cur.flown(s))
        self.checkpoints.append((iteration, z.clone(), s, self.level, flown))

    def checkpoint(self, z: Tensor, iteration: int = -1) -> Score:
        s = self._checkpoint(z)
        self._remember(iteration, z, s)
        return s

    def _checkpoint(self, z: Tensor) -> Score:
        s = self._score(z)
        if self.cur is None:
            return s
        if not self.cur.flown(s) and 0 <= self.flown_level < self.level and not self._rising(s):
            # a widened level neither flown nor closer to it after a checkpoint's training: back to the last
            # level flown, for good, and on from the best point there (the search resets its method to `restart`)
            self.cur.set(self.flown_level)
            self.frozen = True
            s = self._score(z)
            self.restart = self.best_z.clone()
        while not self.frozen and self.cur.level < self.cur.top and self.cur.flown(s):
            self.cur.set(self.cur.level + 1)
            s = self._score(z)
            self._rising(s)
        return s

    def _rising(self, s: Score) -> bool:
        """Whether the current level's share flown rose since its last score (and remember this one); False
        for a curriculum without `share`."""
        share = getattr(self.cur, "share", None)
        if share is None:
            return False
        now, before = share(s), self.last_share
        self.last_share = now
        return before is not None and now > before

    def keep(self, z: Tensor, s: Score) -> None:
        """Keep z if it is the best so far: with a curriculum, a point that flies its level beats one that
        does not, then the higher level wins, then the lower loss."""
        key = (self.cur is None or self.cur.flown(s), self.level)
        if self.best is None or key > self.best_key or (key == self.best_key and math.isfinite(s.loss)
                                                        and s.loss < self.best.loss):
            self.best_z, self.best, self.best_level, self.best_key = z.clone(), s, self.level, key

    def fields(self) -> dict:
        """A held-out history row's curriculum fields: its level (none without a curriculum)."""
        return {} if self.cur is None else {"level": self.level}

    def describe(self) -> dict | None:
        return None if self.cur is None else {"top": self.cur.top, "start": self.start_level,
                                               "final": self.level, "best": self.best_level,
                                               "fell_back": self.frozen}


def search(problem: Problem, z0: Tensor, cfg: SearchConfig, *, on_row: Callable[[dict], None] | None = None,
           progress=None, curriculum=None) -> SearchResult:
    """Optimise `problem` from z0 [D] with `cfg.method` (see the module docstring). `on_row(row)` is called
    after every history row (e.g. TensorBoard logging); `progress` an optional tqdm-like bar, one tick per
    iteration (its total: `cfg.iterations`), the env-seconds charged so far in its postfix. A
    KeyboardInterrupt (Ctrl-C, or SIGTERM through `diffquad.evaluation.run_guard`) after the start was scored
    ends the search with what it has: `stopped` "interrupted", the best held-out point so far.
    `curriculum`: see the module docstring (the history's held-out rows name their "level")."""
    t_start = time.perf_counter()
    z0 = problem.space.project(z0.detach().double().cpu())
    if cfg.per_trial:
        if curriculum is not None:
            raise ValueError("a per-trial search takes no curriculum")
        return _search_per_trial(problem, z0, cfg, on_row, progress, t_start)
    lv = _Levels(problem, curriculum)
    start = lv.start(z0)
    scale = start.loss if start.loss > 0 and math.isfinite(start.loss) else 1.0
    if cfg.method == "adam":
        method = _Adam(problem, z0, cfg, scale)
    elif cfg.method == "cmaes":
        method = _CMA(problem, z0, cfg)
    else:
        method = _Random(problem, z0, cfg)
    spent = 0.0
    row0 = {"iteration": 0, "env_seconds": 0.0, "wall_s": time.perf_counter() - t_start, "train_loss": None,
            "heldout_loss": start.loss, "heldout_rmse": start.rmse, "heldout_success": start.success_rate,
            **lv.fields()}
    history = [row0]
    if on_row is not None:
        on_row(row0)
    stopped = "iterations"
    try:  # an interrupt drops the iteration in flight and keeps everything before it
        for it in range(1, cfg.iterations + 1):
            train_loss, cost, info = method.step(problem.train_trials(it))
            out_of_budget = cfg.budget is not None and spent + cost >= cfg.budget
            row = {"iteration": it, "env_seconds": spent + cost, "train_loss": train_loss, **info}
            if it % cfg.eval_every == 0 or it == cfg.iterations or out_of_budget:
                s = lv.checkpoint(method.current(), it)
                row.update(heldout_loss=s.loss, heldout_rmse=s.rmse, heldout_success=s.success_rate, **lv.fields())
                if lv.restart is not None:
                    method.reset(lv.restart)
                    row["restarted_from_best"], lv.restart = True, None
            row["wall_s"] = time.perf_counter() - t_start
            spent += cost
            history.append(row)
            if on_row is not None:
                on_row(row)
            if progress is not None:
                progress.update(1)
                progress.set_postfix(env_s=f"{spent:.0f}", train=f"{train_loss:.3g}", best=f"{lv.best.loss:.3g}",
                                     refresh=False)
            if out_of_budget:
                stopped = "budget"
                break
    except KeyboardInterrupt:
        stopped = "interrupted"
    return SearchResult(best_z=lv.best_z, best=lv.best, start=start, final_z=method.current(), history=history,
                        env_seconds=spent, heldout_env_seconds=lv.held_s, wall_s=time.perf_counter() - t_start,
                        stopped=stopped, levels=lv.describe(), checkpoints=lv.checkpoints)


class _PerTrialBest:
    """Each trial's best point so far (`z`, selected per trial by `space.select`), its loss `env` [B] and the
    first point's loss `start` [B]; non-finite losses count as +inf."""

    def __init__(self, space: ParamSpace, z0: Tensor) -> None:
        self.space, self.z, self.env, self.start = space, z0.clone(), None, None

    def keep(self, z: Tensor, per_env: Tensor) -> None:
        per_env = torch.where(torch.isfinite(per_env), per_env, torch.full_like(per_env, math.inf))
        if self.env is None:
            self.z, self.env, self.start = z.clone(), per_env.clone(), per_env.clone()
            return
        better = per_env < self.env
        self.z = self.space.select(self.z, z, better)
        self.env = torch.where(better, per_env, self.env)


def _adam_step(problem: Problem, z: Tensor, opt, trials, best: _PerTrialBest) -> tuple[float, float, dict]:
    """One per-trial Adam iteration on `z` (in place): its cost (env-s, backward charged), train loss and the
    row's extra fields."""
    r = problem.loss_grad(z, trials)
    best.keep(z.detach(), r.per_env)
    factor = r.backward_s / max(r.forward_s, 1e-9)
    g = torch.where(torch.isfinite(r.grad), r.grad, torch.zeros_like(r.grad))
    opt.zero_grad()
    z.grad = g.to(z.dtype)
    opt.step()
    with torch.no_grad():
        z.copy_(problem.space.project(z))
    return r.env_seconds * (1.0 + factor), r.loss, {"backward_factor": factor}


def _random_step(problem: Problem, z0: Tensor, cfg: SearchConfig, gen: torch.Generator, trials,
                 best: _PerTrialBest, spent: float) -> tuple[float, float, dict]:
    """One per-trial random-search iteration around `z0` (stops early at the budget): its cost (env-s), best
    candidate's mean loss and the row's extra fields."""
    space = problem.space
    n = cfg.population(space.dim)
    u = torch.rand(n, space.dim, generator=gen, dtype=torch.float64) * 2 - 1
    cost, losses = 0.0, []
    for i in range(n):
        zi = space.project(z0 + cfg.spread * u[i])
        per_env, c = problem.env_losses(zi, trials)
        best.keep(zi, per_env)
        losses.append(float(per_env.mean()))
        cost += c
        if cfg.budget is not None and spent + cost >= cfg.budget:
            break
    return cost, min(losses), {"candidates": len(losses)}


def _search_per_trial(problem: Problem, z0: Tensor, cfg: SearchConfig, on_row, progress, t_start: float
                      ) -> SearchResult:
    """`search` of a per-trial problem (module docstring)."""
    if cfg.method == "cmaes":
        raise ValueError("a per-trial search runs adam or random, not cmaes (one population for all trials)")
    trials = problem.heldout
    best = _PerTrialBest(problem.space, z0)
    history: list[dict] = []
    spent = 0.0
    stopped = "iterations"
    z = z0.clone().requires_grad_(True)
    opt = torch.optim.Adam([z], lr=cfg.lr) if cfg.method == "adam" else None
    gen = torch.Generator().manual_seed(cfg.seed)
    if opt is None:  # random search: the start is a candidate too (adam evaluates it in its first iteration)
        per_env, spent = problem.env_losses(z0, trials)
        best.keep(z0, per_env)
    for it in range(1, cfg.iterations + 1):
        if opt is not None:
            cost, train, extra = _adam_step(problem, z, opt, trials, best)
        else:
            cost, train, extra = _random_step(problem, z0, cfg, gen, trials, best, spent)
        row = {"iteration": it, "env_seconds": spent + cost, "train_loss": train,
               "best_loss": float(best.env.mean()), **extra}
        spent += cost
        row["wall_s"] = time.perf_counter() - t_start
        history.append(row)
        if on_row is not None:
            on_row(row)
        if progress is not None:
            progress.update(1)
        if cfg.budget is not None and spent >= cfg.budget:
            stopped = "budget"
            break
    if opt is not None:
        final = z.detach().clone()
        if cfg.final_eval:
            per_env, _ = problem.env_losses(final, trials)
            best.keep(final, per_env)
    else:
        final = best.z.clone()

    def as_score(per_env: Tensor) -> Score:
        return Score(loss=float(per_env.mean()), rmse=None, success_rate=math.nan, env_seconds=0.0,
                     per_env=per_env.tolist())

    return SearchResult(best_z=best.z, best=as_score(best.env), start=as_score(best.start), final_z=final,
                        history=history, env_seconds=spent, wall_s=time.perf_counter() - t_start, stopped=stopped)


__all__ = ["GRADIENT_METHODS", "METHODS", "SearchConfig", "SearchResult", "search"]
