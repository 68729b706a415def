"""Worst-case disturbances within a budget: projected gradient ascent through the differentiable closed loop.

For every trial of a run the search looks for the disturbance of the experiment, within the budget I, that
maximises the trial's position RMSE (or its max error), then re-simulates it without gradients and compares
it with K random draws from the same bounded set on the same trials.

Parametrisation (all three on the same time grid): a profile v(t) linear between G knots spaced `knot_dt` s
apart (0.5 s by default; G = ⌊duration / knot_dt⌋ + 1, held at the last knot after that),
`diffquad.core.disturbance.KnotProfile`:

| experiment | v(t) | bound | enters the simulator as |
|---|---|---|---|
| `force` | external force at the COM, N, world | ‖f(t)‖ ≤ I N | `Disturbances.force_profile` |
| `torque` | external torque, N m, body | ‖τ(t)‖ ≤ I N m | `Disturbances.torque_profile` |
| `wind` | the whole wind velocity (mean and gusts together), m/s, world | ‖w(t)‖ ≤ I m/s | `ProfileWind` |

Every knot is kept in the ball ‖v‖ ≤ I (`diffquad.optim.params.Ball`, projected after every step), so every
interpolated value is inside too. The search is a per-trial problem of `diffquad.optim` (one `Param` of shape
[N, G, 3] with `per_trial=True`, objective `LossConfig(objective, maximize=True)`, `reduce="sum"`,
`SearchConfig(per_trial=True)`): Adam (lr in units of I) from `restarts` starts per trial flown side by
side in one batch (the first: the trial's best random knot-profile draw below; the second: its best draw
of the experiment's sampler, read at the knot times; any others uniform in the ball at every knot), every differentiable controller of the run stacked in one flight. A controller that cannot be differentiated (`differentiable = False`, e.g. the MPCs)
gets random search over the same parametrisation with the same simulated env-seconds as one gradient
controller spent (the backward pass charged as the forward seconds it costs).

Random draws, K = `draws` per trial: the first half from the experiment's own sampler at intensity I
(force / torque: variant "direction", magnitude exactly I with the normal-mode on/off schedule; wind: the
setting's wind model at mean speed I, its velocity projected into the ball ‖w‖ ≤ I at every period), the
rest random knot profiles (every knot uniform in the ball). The motor noise is the run's.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from diffquad.core.disturbance import Disturbances, KnotProfile, ProfileWind, schedule_active
from diffquad.evaluation import metrics
from diffquad.evaluation.closed_loop import Recording, fly
from diffquad.evaluation.config import InputError, generator
from diffquad.evaluation.resolve import RunConfig
from diffquad.evaluation.stacking import (
    StackedController,
    TiledTrajectory,
    check_controllers,
    make_sim,
    resolve_controller,
)
from diffquad.evaluation.trials import Trials, make_trials
from diffquad.optim.methods import SearchConfig, search
from diffquad.optim.params import Ball, Param, ParamSpace
from diffquad.optim.problem import Problem
from diffquad.optim.rollout import Flight, LossConfig
from diffquad.scenarios import make_scenario

#: experiments with a searchable disturbance → (unit, frame, what is bounded)
SEARCHABLE = {"force": ("N", "world", "external force"), "torque": ("N m", "body", "external torque"),
              "wind": ("m/s", "world", "wind velocity (mean and gusts)")}
#: why the other experiments cannot be searched (yet)
NOT_SEARCHABLE = {"no": "has no disturbance to search", "latency": "has no searchable disturbance (a delay)",
                  "payload": "is not searchable yet (force, torque, wind are)",
                  "rotoreff": "is not searchable yet (force, torque, wind are)",
                  "uncertainty": "is not searchable yet (force, torque, wind are)"}
#: `WorstCaseConfig.objective` choices
OBJECTIVES = ("rmse", "max")
#: the backward/forward cost ratio charged to random search when no gradient controller measured one
DEFAULT_BACKWARD_FACTOR = 2.0


def check_experiment(experiment: str) -> str:
    """`experiment` if it has a searchable disturbance, else `InputError` saying why."""
    if experiment in SEARCHABLE:
        return experiment
    why = NOT_SEARCHABLE.get(experiment, "is unknown")
    raise InputError(f"worst-case search: experiment {experiment!r} {why}; searchable: {', '.join(SEARCHABLE)}")


@dataclass(frozen=True)
class WorstCaseConfig:
    """intensity I (the bound, in the experiment's unit), objective "rmse" or "max" (m), iterations of the
    search (per restart, all restarts in one batch), restarts per trial, knot_dt (s), draws K per trial, Adam
    lr (units of I per step), popsize of the random search, seed of the starts, draws and random search;
    method "auto" (Adam where the controller is differentiable, else random search) or "random" (random
    search for every controller: the baseline of the gradient search); random_budget: env-seconds per
    controller of the random search (None: what one gradient controller spent, else iterations ×
    (1 + DEFAULT_BACKWARD_FACTOR) × trials × restarts × duration)."""

    intensity: float = 1.0
    objective: str = "rmse"
    iterations: int = 5
    restarts: int = 2
    knot_dt: float = 0.5
    draws: int = 32
    lr: float = 0.3
    popsize: int = 4
    seed: int = 0
    method: str = "auto"
    random_budget: float | None = None

    def __post_init__(self) -> None:
        i = self.intensity
        if isinstance(i, bool) or not isinstance(i, (int, float)) or not (math.isfinite(i) and i > 0):
            raise InputError(f"worst-case budget (--intensity) must be a finite number > 0, got {i!r}")
        if self.objective not in OBJECTIVES:
            raise InputError(f"worst-case objective must be one of {', '.join(OBJECTIVES)}, got {self.objective!r}")
        for name, lo in (("iterations", 1), ("restarts", 1), ("draws", 2), ("popsize", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise InputError(f"worst-case {name} must be an integer ≥ {lo}, got {v!r}")
        if self.method not in ("auto", "random"):
            raise InputError(f"worst-case method must be 'auto' or 'random', got {self.method!r}")
        if self.random_budget is not None and not (math.isfinite(self.random_budget) and self.random_budget > 0):
            raise InputError(f"worst-case random_budget must be a finite number > 0 env-seconds, got "
                             f"{self.random_budget!r}")
        for name in ("knot_dt", "lr"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"worst-case {name} must be a finite number > 0, got {v!r}")


def num_knots(duration: float, knot_dt: float) -> int:
    """G = ⌊duration / knot_dt⌋ + 1 knots at 0, knot_dt, … (the profile is held after the last)."""
    return int(math.floor(duration / knot_dt + 1e-9)) + 1


def random_ball(n: int, g: torch.Generator, radius: float, dim: int = 3) -> Tensor:
    """[n, dim] points uniform in the ball of `radius` (float64)."""
    v = torch.randn((n, dim), generator=g, dtype=torch.float64)
    v = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    r = torch.rand((n, 1), generator=g, dtype=torch.float64) ** (1.0 / dim)
    return radius * r * v


class ClippedWind:
    """A `WindModel` whose velocity is `inner`'s projected into the ball ‖w‖ ≤ radius (m/s) every period."""

    def __init__(self, inner, radius: float) -> None:
        self.inner, self.radius = inner, float(radius)
        self.batch_size = inner.batch_size

    def reset(self, env_ids: Tensor | None = None) -> None:
        self.inner.reset(env_ids)

    def step(self, dt: float) -> Tensor:
        w = self.inner.step(dt)
        return w / (w.norm(dim=-1, keepdim=True) / self.radius).clamp_min(1.0)


def profile_disturbances(experiment: str, knots: Tensor, knot_dt: float, trials: Trials) -> Disturbances:
    """The `Disturbances` of knot profiles [N, G, 3] for `experiment`, with the run's motor noise."""
    prof = KnotProfile(knots, knot_dt)
    cfg = trials.config
    base = dict(motor_noise_std=cfg.motor_noise, motor_noise_clip=cfg.motor_noise_clip)
    if experiment == "force":
        return Disturbances(force_profile=prof, **base)
    if experiment == "torque":
        return Disturbances(torque_profile=prof, **base)
    return Disturbances(wind=ProfileWind(prof), **base)


def subset_trials(trials: Trials, idx: Tensor) -> Trials:
    """The trials `idx` [N] (repeats allowed): env n flies trial idx[n]'s vehicle, reference and trajectory."""
    idx = idx.to(trials.device)
    init = None if trials.init_state is None else trials.init_state[idx]
    return dataclasses.replace(trials, config=trials.config.replace(num_trials=int(idx.numel())),
                               true_params=trials.true_params[idx], reference_params=trials.reference_params[idx],
                               trajectory=trials.trajectory[idx], init_state=init)


def fly_stack(ctrls: list, trials: Trials, d: Disturbances, duration: float) -> Recording:
    """Fly controllers side by side: controller k on envs k·N … (k+1)·N − 1 of `trials` [N] (vehicles and
    trajectories tiled), under `d` [K·N]; differentiable when grad mode is on."""
    K, N = len(ctrls), trials.num_trials
    tiled = subset_trials(trials, torch.arange(N).repeat(K)) if K > 1 else trials
    ctrl = ctrls[0] if K == 1 else StackedController(ctrls, N)
    sim = make_sim(tiled.true_params, trials.dt, d, trials.seed, tiled.init_state)
    traj = TiledTrajectory(trials.trajectory, K) if K > 1 else trials.trajectory
    return fly(sim, ctrl, traj, tiled.reference_params, duration)


def trial_metrics(rec: Recording, e_max: float) -> dict[str, Tensor]:
    """Per-env position RMSE, max error (m; e_max where the env diverged) and failure flags, CPU float64."""
    finite = (~rec.diverged)[None].expand(rec.pos.shape[0], -1)
    rmse = metrics.position_rmse(rec.pos, rec.pos_des).detach().double().cpu()
    emax = metrics.max_position_error(rec.pos, rec.pos_des).detach().double().cpu()
    div = rec.diverged.cpu()
    rmse = torch.where(div | ~torch.isfinite(rmse), torch.full_like(rmse, e_max), rmse)
    emax = torch.where(div | ~torch.isfinite(emax), torch.full_like(emax, e_max), emax)
    return {"pos_rmse": rmse, "max_err": emax,
            "failed": metrics.failed(rec.pos, rec.pos_des, finite, e_max=e_max).cpu()}


@dataclass(eq=False)
class ControllerWorstCase:
    """One controller's numbers: per-trial [B] worst-case and random-draw metrics (draws [K, B]), the
    method ("adam" or "random"), iterations, env-seconds spent, the found knots [B, G, 3], the recording of
    the re-simulation (CPU) and the largest ‖v(t)‖ it applied."""

    name: str
    method: str
    iterations: int
    env_seconds: float
    worst: dict[str, Tensor]
    draws: dict[str, Tensor]
    knots: Tensor
    max_norm: float
    recording: Recording | None = None


@dataclass(eq=False)
class WorstCaseResult:
    experiment: str
    config: WorstCaseConfig
    trials: Trials
    knot_dt: float
    controllers: dict[str, ControllerWorstCase] = field(default_factory=dict)
    wall_s: float = 0.0
    sampler_draws: int = 0


def _is_differentiable(ctrl) -> bool:
    return bool(getattr(type(ctrl), "differentiable", getattr(ctrl, "differentiable", True)))


def _profile_norm_max(experiment: str, knots: Tensor, knot_dt: float, rec: Recording) -> Tensor:
    """max over the flown control periods of ‖v(t)‖ per env (wind: the recorded wind)."""
    if experiment == "wind":
        return rec.wind.detach().norm(dim=-1).amax(0).double().cpu()
    prof = KnotProfile(knots, knot_dt)
    ts = rec.t[:-1]
    norms = torch.stack([prof(t.expand(knots.shape[0])).norm(dim=-1) for t in ts], 0)
    return norms.amax(0).detach().double().cpu()


def _search_group(names, factories, trials, wc: WorstCaseConfig, experiment: str, G: int, method: str,
                  budget: float | None, progress, init: Tensor | None = None) -> tuple[Tensor, dict]:
    """Search the knots of the controllers `names` (stacked), `restarts` starts per trial (the first S from
    `init` [K, S, B, G, 3] where given, the others uniform in the ball): the best knots [K, B, G, 3] and the
    search record."""
    K, B, R = len(names), trials.num_trials, wc.restarts
    N = B * R
    env_trials = subset_trials(trials, torch.arange(B).repeat(R))
    space = ParamSpace([Param("knots", (K * N, G, 3), Ball(wc.intensity), per_trial=True)])

    def build(values: dict[str, Tensor], tr: Trials) -> Flight:
        ctrls = [resolve_controller(factories[n], n, tr.dt) for n in names]
        ctrl = ctrls[0] if K == 1 else StackedController(ctrls, N)
        tiled = subset_trials(tr, torch.arange(N).repeat(K)) if K > 1 else tr
        knots = values["knots"].to(tr.device)
        return Flight(ctrl, tiled, disturbances=profile_disturbances(experiment, knots, wc.knot_dt, tr))

    # the losses are per env of the stack (the trials' own reference models serve no term of these objectives)
    problem = Problem(space, build, lambda i: env_trials, env_trials,
                      loss=LossConfig(objective=wc.objective, maximize=True, e_max=trials.config.e_max),
                      dtype=trials.dtype, reduce="sum")
    g = generator(trials.seed, "worst_case", offset=1 + 2 * wc.seed)
    z0 = random_ball(K * N * G, g, 1.0).reshape(K, R, B, G, 3)
    if init is not None:
        S = min(R, init.shape[1])
        z0[:, :S] = init[:, :S].detach().double().cpu() / wc.intensity
    z0 = z0.reshape(-1)
    cfg = SearchConfig(method=method, iterations=wc.iterations, lr=wc.lr, clip=None, budget=budget,
                       popsize=max(2, wc.popsize), spread=1.0, seed=wc.seed, per_trial=True)
    res = search(problem, z0, cfg, progress=progress)
    knots = space.decode(res.best_z)["knots"].reshape(K, R, B, G, 3)
    best = torch.as_tensor(res.best.per_env, dtype=torch.float64).reshape(K, R, B)
    pick = best.argmin(1)  # the restart with the largest objective (loss = −objective)
    chosen = knots.gather(1, pick[:, None, :, None, None].expand(K, 1, B, G, 3)).squeeze(1)
    return chosen, {"env_seconds": res.env_seconds, "iterations": len(res.history), "stopped": res.stopped,
                    "backward_factor": [h.get("backward_factor") for h in res.history if "backward_factor" in h]}


def _draw_flights(names, factories, trials, wc: WorstCaseConfig, experiment: str, G: int
                  ) -> tuple[dict, int, Tensor, Tensor]:
    """Metrics [K_draws, B] per controller of the random draws (the sampler's first), how many came from the
    sampler, the sampler's draws read at the knot times [n_sampler, B, G, 3] (force / torque: the switched
    vector; wind: the applied wind) and the knots [n_knot_draws, B, G, 3] of the knot-profile draws."""
    B, K = trials.num_trials, len(names)
    n_s = wc.draws // 2
    n_k = wc.draws - n_s
    out = {n: {"pos_rmse": [], "max_err": [], "failed": []} for n in names}
    g = generator(trials.seed, "worst_case", offset=2 + 2 * wc.seed)
    cfg = trials.config
    opts = dict(cfg.scenario_options)
    if experiment in ("force", "torque"):
        opts["variant"] = "direction"
    scenario = make_scenario(experiment, **opts)

    def run(tr: Trials, d: Disturbances, count: int) -> Recording:
        ctrls = [resolve_controller(factories[n], n, tr.dt) for n in names]
        with torch.no_grad():
            rec = fly_stack(ctrls, tr, d, cfg.duration)
        m = trial_metrics(rec, cfg.e_max)
        for k, n in enumerate(names):
            for key, v in m.items():
                out[n][key].append(v[k * tr.num_trials:(k + 1) * tr.num_trials].reshape(count, B))
        return rec

    tr_s = subset_trials(trials, torch.arange(B).repeat(n_s))
    sample = scenario.sample(B * n_s, g, wc.intensity, device=trials.device, dtype=trials.dtype)
    d = sample.disturbances(trials.nominal, cfg.dt)
    if experiment == "wind":
        d = dataclasses.replace(d, wind=ClippedWind(d.wind, wc.intensity))
    d = dataclasses.replace(d, motor_noise_std=cfg.motor_noise, motor_noise_clip=cfg.motor_noise_clip)
    rec = run(tr_s, d.repeat(K) if K > 1 else d, n_s)
    t_knots = torch.arange(G, dtype=torch.float64) * wc.knot_dt
    if experiment == "wind":  # every controller's block saw the same wind: read the first at the knot times
        steps = (t_knots / cfg.dt).round().long().clamp(max=rec.wind.shape[0] - 1)
        at_knots = rec.wind[steps, :B * n_s].detach().double().cpu().transpose(0, 1)
    else:
        vec, sw = sample.vector.detach().double().cpu(), sample.switch.detach().double().cpu()
        on = torch.stack([schedule_active(sw, t.expand(B * n_s)) for t in t_knots], 1)  # [B n_s, G]
        at_knots = vec[:, None, :] * on[..., None].double()
    tr_k = subset_trials(trials, torch.arange(B).repeat(n_k))
    knots = random_ball(B * n_k * G, g, wc.intensity).reshape(B * n_k, G, 3).to(trials.device, trials.dtype)
    d = profile_disturbances(experiment, knots, wc.knot_dt, tr_k)
    run(tr_k, d.repeat(K) if K > 1 else d, n_k)
    return {n: {k: torch.cat(v, 0) for k, v in per.items()} for n, per in out.items()}, n_s, \
        at_knots.reshape(n_s, B, G, 3), knots.detach().double().cpu().reshape(n_k, B, G, 3)


def worst_case(controllers: Mapping[str, Any], config: RunConfig | None = None, /, *,
               worst: WorstCaseConfig | None = None, progress=None, **fields: Any) -> WorstCaseResult:
    """Search every trial's worst disturbance for every controller and compare it with K random draws on
    the same trials (module docstring). `config` / `fields`: the run (`RunConfig`; its intensity is ignored,
    the budget is `worst.intensity`); `InputError` for an experiment without a searchable disturbance."""
    t0 = time.perf_counter()
    controllers = check_controllers(controllers)
    wc = worst or WorstCaseConfig()
    cfg = RunConfig.build(config, **fields)
    experiment = check_experiment(cfg.experiment)
    trials = make_trials(cfg.replace(intensity=None))
    G = num_knots(cfg.duration, wc.knot_dt)
    names = list(controllers)
    probe = {n: resolve_controller(controllers[n], n, cfg.dt) for n in names}
    grad_names = [n for n in names if wc.method == "auto" and _is_differentiable(probe[n])]
    free_names = [n for n in names if n not in grad_names]
    B = trials.num_trials
    # the K random draws first: each trial's best knot-profile draw is the first start of its search
    draws, n_s, sampler_knots, draw_knots = _draw_flights(names, controllers, trials, wc, experiment, G)
    key = "pos_rmse" if wc.objective == "rmse" else "max_err"
    rows = torch.arange(B)

    def init_of(group: list[str]) -> Tensor:
        """[K, 2, B, G, 3]: per trial the best knot-profile draw and the best sampler draw at the knots."""
        out = []
        for n in group:
            jk, js = draws[n][key][n_s:].argmax(0), draws[n][key][:n_s].argmax(0)
            out.append(torch.stack([draw_knots[jk, rows], sampler_knots[js, rows]], 0))
        return torch.stack(out, 0)

    found: dict[str, Tensor] = {}
    info: dict[str, dict] = {}
    per_ctrl_seconds = None
    if grad_names:
        knots, rec = _search_group(grad_names, controllers, trials, wc, experiment, G, "adam", None, progress,
                                   init_of(grad_names))
        bf = [x for x in rec["backward_factor"] if x is not None]
        per_ctrl_seconds = rec["env_seconds"] / len(grad_names)
        for k, n in enumerate(grad_names):
            found[n] = knots[k]
            info[n] = {"method": "adam", "iterations": rec["iterations"], "env_seconds": per_ctrl_seconds,
                       "backward_factor": sum(bf) / len(bf) if bf else None}
    for n in free_names:
        budget = wc.random_budget or per_ctrl_seconds or \
            (wc.iterations * (1 + DEFAULT_BACKWARD_FACTOR) * B * wc.restarts * cfg.duration)
        knots, rec = _search_group([n], controllers, trials, dataclasses.replace(wc, iterations=10**6), experiment,
                                   G, "random", budget, progress, init_of([n]))
        found[n] = knots[0]
        info[n] = {"method": "random", "iterations": rec["iterations"], "env_seconds": rec["env_seconds"],
                   "backward_factor": None}
    res = _resimulate(controllers, trials, wc, experiment, found, info, draws, n_s, key)
    res.wall_s = time.perf_counter() - t0
    return res


def _resimulate(controllers: Mapping[str, Any], trials: Trials, wc: WorstCaseConfig, experiment: str,
                found: dict[str, Tensor], info: dict[str, dict], draws: dict, n_s: int, key: str) -> WorstCaseResult:
    """The found disturbances (`found`: controller → knots [B,G,3]) flown again without gradients, all
    controllers side by side, and the result of the search (`info`: its method, iterations and cost per
    controller; `draws`: the random draws' metrics; `n_s` of them the sampler's)."""
    names, B, dt = list(controllers), trials.num_trials, trials.config.dt
    ctrls = [resolve_controller(controllers[n], n, dt) for n in names]
    all_knots = torch.cat([found[n] for n in names], 0).detach().to(trials.device, trials.dtype)
    with torch.no_grad():
        rec = fly_stack(ctrls, trials, profile_disturbances(experiment, all_knots, wc.knot_dt, trials),
                        trials.config.duration)
    m = trial_metrics(rec, trials.config.e_max)
    norms = _profile_norm_max(experiment, all_knots, wc.knot_dt, rec)
    res = WorstCaseResult(experiment=experiment, config=wc, trials=trials, knot_dt=wc.knot_dt, sampler_draws=n_s)
    for k, n in enumerate(names):
        sl = slice(k * B, (k + 1) * B)
        res.controllers[n] = ControllerWorstCase(
            name=n, method=info[n]["method"], iterations=info[n]["iterations"], env_seconds=info[n]["env_seconds"],
            worst={key: v[sl] for key, v in m.items()}, draws=draws[n], knots=found[n].detach().double().cpu(),
            max_norm=float(norms[sl].max()), recording=_cpu(rec[sl]))
    return res


def _cpu(rec: Recording) -> Recording:
    return Recording(**{k: ({n: x.detach().cpu() for n, x in v.items()} if k == "stats" else v.detach().cpu())
                        for k, v in vars(rec).items()})


# ---------------------------------------------------------------------- the budget of a run
#: the budget I of a search without an explicit intensity (N, N m, m/s)
DEFAULT_BUDGET = {"force": 1.0, "torque": 0.1, "wind": 3.0}


def check_budget(experiment: str, intensity: float | None) -> float:
    """The search budget I of `experiment` (`DEFAULT_BUDGET` where `intensity` is None); `InputError` for an
    experiment without a searchable disturbance or a budget that is not a finite number > 0."""
    check_experiment(experiment)
    i = DEFAULT_BUDGET[experiment] if intensity is None else intensity
    if isinstance(i, bool) or not isinstance(i, (int, float)) or not (math.isfinite(i) and i > 0):
        raise InputError(f"the budget of --experiment {experiment} ({SEARCHABLE[experiment][0]}) must be a finite "
                         f"number > 0, got {i!r}")
    return float(i)


__all__ = ["DEFAULT_BUDGET", "NOT_SEARCHABLE", "OBJECTIVES", "SEARCHABLE", "ClippedWind", "ControllerWorstCase",
           "WorstCaseConfig", "WorstCaseResult", "check_budget", "check_experiment", "num_knots",
           "profile_disturbances", "random_ball", "subset_trials", "worst_case"]
