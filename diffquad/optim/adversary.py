"""Worst-case disturbances within a budget: projected gradient ascent through the differentiable closed loop.

For every trial of a run the search looks for the disturbance of the experiment, within the budget I, that
maximises the trial's position RMSE (or its max error), then re-simulates it without gradients and compares
it with K random draws from the same bounded set on the same trials. What is searched, its bounds and how it
enters the simulator, per experiment (force, torque, wind, payload, rotoreff, uncertainty):
`diffquad.optim.adversary_params`.

Random draws, K = `draws` per trial: the first half from the experiment's own sampler at intensity I, brought
into the bounded set (force / torque: variant "direction", magnitude exactly I with the normal-mode on/off
schedule; wind: the setting's wind model at mean speed I, projected into the ball ‖w‖ ≤ I every period;
payload: ratio I, a uniform attach point, the normal-mode schedule; rotoreff: 1 + U(−I, I) with factors above
1 set to 1; uncertainty: the uniform mode at range I), the rest uniform in the searched set (every knot
uniform in the ball; payload attached from t = 0). The motor noise is the run's; every flight of the search
is made of tiled copies of the trials and gives each copy of a trial the same noise (`noise_tiles`), so one
disturbance gives the same numbers on a trial in a draw, a search iterate and the re-simulation.

The search is a per-trial problem of `diffquad.optim` (the parametrisation's `Param`s with `per_trial=True`,
objective `LossConfig(objective, maximize=True)`, `reduce="sum"`, `SearchConfig(per_trial=True)`): Adam (lr in
z units, i.e. in units of the bound, per step) from `restarts` starts per trial flown side by side in one
batch, every differentiable controller of the run stacked in one flight. The starts: the trial's best
uniform draw, its best sampler draw (exactly that draw: its fixed part, e.g. the per-period gusts of a
wind draw, is kept, module `adversary_params`), any others uniform. Each trial keeps the best point any
iteration evaluated, so the found worst case is at least the largest of the trial's K draws. A controller
that cannot be differentiated (`differentiable = False`, e.g. the MPCs) gets random search over the same
parametrisation from the same starts with the same simulated env-seconds as one gradient controller spent
(the backward pass charged as the forward seconds it costs).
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

from diffquad.evaluation import metrics
from diffquad.evaluation.closed_loop import Recording, fly
from diffquad.evaluation.config import InputError, generator
from diffquad.evaluation.resolve import RunConfig
from diffquad.evaluation.stacking import (
    StackedController,
    TiledTrajectory,
    check_controllers,
    make_sim,
    recording_to_cpu,
    resolve_controller,
)
from diffquad.evaluation.trials import Trials, make_trials
from diffquad.optim.adversary_params import SEARCHABLE, Adversary, Points, check_limit, make_adversary
from diffquad.optim.methods import SearchConfig, search
from diffquad.optim.params import ParamSpace
from diffquad.optim.problem import Problem
from diffquad.optim.rollout import Flight, LossConfig

#: why the other experiments cannot be searched
NOT_SEARCHABLE = {"no": "has no disturbance to search", "latency": "has no searchable disturbance (a delay)"}
#: `WorstCaseConfig.objective` choices
OBJECTIVES = ("rmse", "max")
#: the backward/forward cost ratio charged to random search when no gradient controller measured one
DEFAULT_BACKWARD_FACTOR = 2.0
#: relative tolerance of "the worst case is ≥ the trial's largest draw": one disturbance flown in batches of
#: different sizes agrees to ~1e-7 relative in float32 on the CPU (vectorised kernels treat a batch's tail
#: differently), so a trial whose best point is the draw it started from may re-simulate a hair below it
TIE_RTOL = 1e-5
#: per experiment: the knots' reach (× I) and the one-sided gradient through the bound (chosen on the
#: validation trials of `diffquad.optim.streams.stream_seed(42, "worst_case_validation")`, docs/benchmarks.md);
#: the other experiments have no profile and take the force entry, which they do not use
PROFILE_DEFAULTS = {"force": {"reach": 1.0, "one_sided": False}, "torque": {"reach": 1.0, "one_sided": False},
                    "wind": {"reach": 2.0, "one_sided": True}}
#: per experiment: the default number of gradient iterations (`WorstCaseConfig.iterations` None); force: 3, which
#: on the validation trials of `stream_seed(42, "worst_case_validation")` found 98.6–98.9 % of what 5 find
#: at 3/5 of the time (docs/benchmarks.md, the time goal); the others: `DEFAULT_ITERATIONS`
ITERATIONS = {"force": 3}
DEFAULT_ITERATIONS = 5
#: the budget I of a search without an explicit intensity (N, N m, m/s, kg/kg, 1, 1)
DEFAULT_BUDGET = {"force": 1.0, "torque": 0.1, "wind": 3.0, "payload": 0.5, "rotoreff": 0.3, "uncertainty": 0.1}


def check_experiment(experiment: str) -> str:
    """`experiment` if it has a searchable disturbance, else `InputError` saying why."""
    if experiment in SEARCHABLE:
        return experiment
    why = NOT_SEARCHABLE.get(experiment, "is unknown")
    raise InputError(f"worst-case search: experiment {experiment!r} {why}; searchable: {', '.join(SEARCHABLE)}")


def check_budget(experiment: str, intensity: float | None) -> float:
    """The search budget I of `experiment` (`DEFAULT_BUDGET` where `intensity` is None); `InputError` for an
    experiment without a searchable disturbance or a budget that is not a finite number > 0."""
    check_experiment(experiment)
    i = DEFAULT_BUDGET[experiment] if intensity is None else intensity
    if isinstance(i, bool) or not isinstance(i, (int, float)) or not (math.isfinite(i) and i > 0):
        raise InputError(f"the budget of --experiment {experiment} ({SEARCHABLE[experiment][0]}) must be a finite "
                         f"number > 0, got {i!r}")
    check_limit(experiment, float(i))
    return float(i)


@dataclass(frozen=True)
class WorstCaseConfig:
    """intensity I (the bound, in the experiment's unit), objective "rmse" or "max" (m), iterations of the
    search (per restart, all restarts in one batch; None: the experiment's `ITERATIONS`), restarts per trial,
    knot_dt (s), draws K per trial, Adam lr (z units per step), popsize of the random search, seed of the
    starts, draws and random search; method "auto" (Adam where the controller is differentiable, else random
    search) or "random" (random search for every controller: the baseline of the gradient search);
    random_budget: env-seconds per controller of the random search (None: what one gradient controller spent,
    else iterations × (1 + DEFAULT_BACKWARD_FACTOR) × trials × restarts × duration). Profiles (force, torque,
    wind): reach (the knots' ball is reach · I, so a search can turn a start on the bound around) and
    one_sided (the gradient through the bound, `adversary_params.BaseKnotProfile`); None: the experiment's
    `PROFILE_DEFAULTS`."""

    intensity: float = 1.0
    objective: str = "rmse"
    iterations: int | None = None
    restarts: int = 2
    knot_dt: float = 0.5
    reach: float | None = None
    one_sided: bool | None = None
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
            if name == "iterations" and v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise InputError(f"worst-case {name} must be an integer ≥ {lo}, got {v!r}")
        if self.method not in ("auto", "random"):
            raise InputError(f"worst-case method must be 'auto' or 'random', got {self.method!r}")
        if self.random_budget is not None and not (math.isfinite(self.random_budget) and self.random_budget > 0):
            raise InputError(f"worst-case random_budget must be a finite number > 0 env-seconds, got "
                             f"{self.random_budget!r}")
        for name in ("knot_dt", "lr", "reach"):
            v = getattr(self, name)
            if name == "reach" and v is None:
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"worst-case {name} must be a finite number > 0, got {v!r}")

    def for_experiment(self, experiment: str) -> WorstCaseConfig:
        """This configuration with `iterations`, `reach` and `one_sided` set (the experiment's defaults where
        None: `ITERATIONS`, `PROFILE_DEFAULTS`)."""
        d = PROFILE_DEFAULTS.get(experiment, PROFILE_DEFAULTS["force"])
        it = ITERATIONS.get(experiment, DEFAULT_ITERATIONS) if self.iterations is None else self.iterations
        return dataclasses.replace(self, iterations=it, reach=d["reach"] if self.reach is None else self.reach,
                                   one_sided=d["one_sided"] if self.one_sided is None else self.one_sided)


def num_knots(duration: float, knot_dt: float) -> int:
    """G = ⌊duration / knot_dt⌋ + 1 knots at 0, knot_dt, … (the profile is held after the last)."""
    return math.floor(duration / knot_dt + 1e-9) + 1


def subset_trials(trials: Trials, idx: Tensor) -> Trials:
    """The trials `idx` [N] (repeats allowed): env n flies trial idx[n]'s vehicle, reference and trajectory."""
    idx = idx.to(trials.device)
    init = None if trials.init_state is None else trials.init_state[idx]
    return dataclasses.replace(trials, config=trials.config.replace(num_trials=int(idx.numel())),
                               true_params=trials.true_params[idx], reference_params=trials.reference_params[idx],
                               trajectory=trials.trajectory[idx], init_state=init)


def tiled(trials: Trials, copies: int) -> Trials:
    """`copies` tiled copies of `trials` [B] (env j·B + i flies trial i)."""
    return trials if copies == 1 else subset_trials(trials, torch.arange(trials.num_trials).repeat(copies))


def fly_stack(ctrls: list, trials: Trials, adv: Adversary, points: Points, duration: float) -> Recording:
    """Fly controllers side by side without gradients: controller k on envs k·N … (k+1)·N − 1, where
    `trials` [N] are tiled copies of the run's B trials and `points` [K·N] the disturbances of every env.
    Under `torch.inference_mode` (no autograd bookkeeping at all: the K draws' flight of 2 controllers × 8
    trials × 32 draws through 5 s took 20.8–21.0 s against 23.3–24.4 s under `no_grad`, the same numbers;
    docs/benchmarks.md); the recording's tensors are inference tensors, read only by the metrics."""
    K, N, B = len(ctrls), trials.num_trials, adv.trials_per_copy
    env = tiled(trials, K)
    env, d = adv.flight_parts(points.to(trials.device, trials.dtype), env)
    ctrl = ctrls[0] if K == 1 else StackedController(ctrls, N)
    sim = make_sim(env.true_params, trials.dt, d, trials.seed, env.init_state, noise_tiles=K * N // B)
    traj = TiledTrajectory(trials.trajectory, K) if K > 1 else trials.trajectory
    with torch.inference_mode():
        return fly(sim, ctrl, traj, env.reference_params, duration)


def trial_metrics(rec: Recording, e_max: float) -> dict[str, Tensor]:
    """Per-env position RMSE, max error (m; e_max where the env diverged) and failure flags, CPU float64
    (reduced in float64, so that the same positions give the same numbers in any batch layout)."""
    finite = (~rec.diverged)[None].expand(rec.pos.shape[0], -1)
    pos, pos_des = rec.pos.detach().double(), rec.pos_des.detach().double()
    rmse = metrics.position_rmse(pos, pos_des).cpu()
    emax = metrics.max_position_error(pos, pos_des).cpu()
    div = rec.diverged.cpu()
    rmse = torch.where(div | ~torch.isfinite(rmse), torch.full_like(rmse, e_max), rmse)
    emax = torch.where(div | ~torch.isfinite(emax), torch.full_like(emax, e_max), emax)
    return {"pos_rmse": rmse, "max_err": emax,
            "failed": metrics.failed(rec.pos, rec.pos_des, finite, e_max=e_max).cpu()}


@dataclass(eq=False)
class ControllerWorstCase:
    """One controller's numbers: per-trial [B] worst-case and random-draw metrics (draws [K, B]), the
    method ("adam" or "random"), iterations, env-seconds spent, the found disturbances (`Points` [B], CPU),
    the recording of the re-simulation (CPU) and the largest bounded magnitude it applied (‖v(t)‖, payload
    ratio, rotor loss, |factor − 1|)."""

    name: str
    method: str
    iterations: int
    env_seconds: float
    worst: dict[str, Tensor]
    draws: dict[str, Tensor]
    found: Points
    max_norm: float
    recording: Recording | None = None
    backward_factor: float | None = None


@dataclass(eq=False)
class WorstCaseResult:
    experiment: str
    config: WorstCaseConfig
    trials: Trials
    knot_dt: float
    adversary: Adversary
    controllers: dict[str, ControllerWorstCase] = field(default_factory=dict)
    wall_s: float = 0.0
    sampler_draws: int = 0


def _is_differentiable(ctrl) -> bool:
    return bool(getattr(type(ctrl), "differentiable", getattr(ctrl, "differentiable", True)))


def _search_group(names, factories, trials, wc: WorstCaseConfig, adv: Adversary, method: str,
                  budget: float | None, progress, starts: Points) -> tuple[Points, dict]:
    """Search the disturbances of the controllers `names` (stacked) from `starts` [K·R·B] (controller k,
    restart r, trial b at k·R·B + r·B + b): the best point per controller and trial [K·B] and the record."""
    K, B, R = len(names), trials.num_trials, wc.restarts
    N = B * R
    env_trials = tiled(trials, R)
    space = ParamSpace(adv.params(K * N))
    fixed = {k: v.to(trials.device) for k, v in starts.fixed.items()}

    def build(values: dict[str, Tensor], tr: Trials) -> Flight:
        ctrls = [resolve_controller(factories[n], n, tr.dt) for n in names]
        ctrl = ctrls[0] if K == 1 else StackedController(ctrls, N)
        env, d = adv.flight_parts(Points({k: v.to(tr.device) for k, v in values.items()}, fixed), tiled(tr, K))
        return Flight(ctrl, env, disturbances=d, noise_tiles=K * R)

    # the losses are per env of the stack (the trials' own reference models serve no term of these objectives)
    problem = Problem(space, build, lambda i: env_trials, env_trials,
                      loss=LossConfig(objective=wc.objective, maximize=True, e_max=trials.config.e_max),
                      dtype=trials.dtype, reduce="sum")
    z0 = adv.flat_z(starts)
    # adam's last point is not flown here: the re-simulation flies it beside the best points (`worst_case`)
    cfg = SearchConfig(method=method, iterations=wc.iterations, lr=wc.lr, clip=None, budget=budget,
                       popsize=max(2, wc.popsize), spread=1.0, seed=wc.seed, per_trial=True,
                       final_eval=method != "adam")
    res = search(problem, z0, cfg, progress=progress)
    keep = {k: v.cpu() for k, v in fixed.items()}
    best_points = Points(space.decode(res.best_z), keep)
    best = torch.as_tensor(res.best.per_env, dtype=torch.float64).reshape(K, R, B)
    pick = best.argmin(1)  # the restart with the largest objective (loss = −objective)
    idx = (torch.arange(K)[:, None] * N + pick * B + torch.arange(B)[None, :]).reshape(-1)
    bf = [h["backward_factor"] for h in res.history if h.get("backward_factor") is not None]
    final = Points(space.decode(res.final_z), keep).detach() if method == "adam" else None
    return best_points.index(idx).detach(), {"env_seconds": res.env_seconds, "iterations": len(res.history),
                                             "stopped": res.stopped, "backward_factor": bf, "final": final}


def _draw_flights(names, factories, trials, wc: WorstCaseConfig, adv: Adversary
                  ) -> tuple[dict, int, Points, Points]:
    """Metrics [K_draws, B] per controller of the random draws (the sampler's first), how many came from the
    sampler, and the draws themselves: sampler [n_s·B] and uniform [n_u·B] `Points` (draw j of trial b at
    j·B + b)."""
    B, K = trials.num_trials, len(names)
    n_s = wc.draws // 2
    n_u = wc.draws - n_s
    out = {n: {"pos_rmse": [], "max_err": [], "failed": []} for n in names}
    g = generator(trials.seed, "worst_case", offset=2 + 2 * wc.seed)
    cfg = trials.config

    def run(points: Points, count: int) -> None:
        ctrls = [resolve_controller(factories[n], n, trials.dt) for n in names]
        rec = fly_stack(ctrls, tiled(trials, count), adv, points.repeat(K), cfg.duration)
        m = trial_metrics(rec, cfg.e_max)
        for k, n in enumerate(names):
            for key, v in m.items():
                out[n][key].append(v[k * count * B:(k + 1) * count * B].reshape(count, B))

    sampled = adv.canonical(adv.sampler(B * n_s, g, trials))
    uniform = adv.canonical(adv.uniform(B * n_u, g))
    if _joinable(sampled, uniform):  # one flight of all K draws: a flight's cost is mostly per step, not per env
        run(Points.cat([sampled, uniform]), n_s + n_u)
    else:
        run(sampled, n_s)
        run(uniform, n_u)
    return {n: {k: torch.cat(v, 0) for k, v in per.items()} for n, per in out.items()}, n_s, sampled, uniform


def _joinable(a: Points, b: Points) -> bool:
    """Whether `a` and `b` hold the same parts with the same per-point shapes (`Points.cat` can join them)."""
    parts = lambda p: {(name, k, tuple(v.shape[1:])) for name in ("values", "fixed", "z")
                       for k, v in getattr(p, name).items()}
    return parts(a) == parts(b)


def _starts(group, draws, n_s: int, sampled: Points, uniform: Points, adv: Adversary, wc: WorstCaseConfig,
            B: int, key: str, seed: int) -> Points:
    """[K·R·B]: per controller of `group` and trial its best uniform draw, its best sampler draw, then
    uniform starts (restart r of trial b at r·B + b)."""
    g = generator(seed, "worst_case", offset=1 + 2 * wc.seed)
    rows = torch.arange(B)
    out = []
    for n in group:
        ju, js = draws[n][key][n_s:].argmax(0), draws[n][key][:n_s].argmax(0)
        parts = [uniform.index(ju * B + rows), sampled.index(js * B + rows)][:wc.restarts]
        if wc.restarts > 2:
            parts.append(adv.canonical(adv.uniform((wc.restarts - 2) * B, g)))
        out.append(Points.cat(parts))
    return Points.cat(out)


def _search_all(names, controllers, trials, wc, adv, draws, n_s, sampled, uniform, progress):
    """The found points [B] and the search record of every controller (gradient group, then the others)."""
    probe = {n: resolve_controller(controllers[n], n, trials.dt) for n in names}
    grad_names = [n for n in names if wc.method == "auto" and _is_differentiable(probe[n])]
    B = trials.num_trials
    key = "pos_rmse" if wc.objective == "rmse" else "max_err"
    found, info = {}, {}
    per_ctrl_seconds = None
    if grad_names:
        starts = _starts(grad_names, draws, n_s, sampled, uniform, adv, wc, B, key, trials.seed)
        pts, rec = _search_group(grad_names, controllers, trials, wc, adv, "adam", None, progress, starts)
        bf = rec["backward_factor"]
        # the last points' flight (in the re-simulation) is charged as the forward seconds it costs
        per_ctrl_seconds = rec["env_seconds"] / len(grad_names) + wc.restarts * B * trials.duration
        RB = wc.restarts * B
        for k, n in enumerate(grad_names):
            found[n] = pts.index(torch.arange(k * B, (k + 1) * B))
            info[n] = {"method": "adam", "iterations": rec["iterations"], "env_seconds": per_ctrl_seconds,
                       "backward_factor": sum(bf) / len(bf) if bf else None,
                       "final": rec["final"].index(torch.arange(k * RB, (k + 1) * RB))}
    for n in names:
        if n in grad_names:
            continue
        budget = wc.random_budget or per_ctrl_seconds or \
            (wc.iterations * (1 + DEFAULT_BACKWARD_FACTOR) * B * wc.restarts * trials.duration)
        starts = _starts([n], draws, n_s, sampled, uniform, adv, wc, B, key, trials.seed)
        found[n], rec = _search_group([n], controllers, trials, dataclasses.replace(wc, iterations=10**6), adv,
                                      "random", budget, progress, starts)
        info[n] = {"method": "random", "iterations": rec["iterations"], "env_seconds": rec["env_seconds"],
                   "backward_factor": None, "final": None}
    return found, info


def search_trials(cfg: RunConfig) -> Trials:
    """The run's trials without the experiment's own draw (the same vehicles, trajectories and initial states;
    the config keeps the experiment and its options, which the parametrisation reads)."""
    trials = make_trials(cfg.replace(experiment="no", intensity=None, scenario_options={}))
    return dataclasses.replace(trials, config=trials.config.replace(experiment=cfg.experiment,
                                                                    scenario_options=cfg.scenario_options))


def worst_case(controllers: Mapping[str, Any], config: RunConfig | None = None, /, *,
               worst: WorstCaseConfig | None = None, progress=None, **fields: Any) -> WorstCaseResult:
    """Search every trial's worst disturbance for every controller and compare it with K random draws on
    the same trials (module docstring). `config` / `fields`: the run (`RunConfig`; its intensity is ignored,
    the budget is `worst.intensity`); `InputError` for an experiment without a searchable disturbance or a
    budget its parametrisation does not allow."""
    t0 = time.perf_counter()
    controllers = check_controllers(controllers)
    cfg = RunConfig.build(config, **fields)
    experiment = check_experiment(cfg.experiment)
    wc = (worst or WorstCaseConfig()).for_experiment(experiment)
    trials = search_trials(cfg)
    adv = make_adversary(experiment, wc.intensity, trials, wc.knot_dt, wc.reach, wc.one_sided)
    names = list(controllers)
    draws, n_s, sampled, uniform = _draw_flights(names, controllers, trials, wc, adv)
    found, info = _search_all(names, controllers, trials, wc, adv, draws, n_s, sampled, uniform, progress)
    found, m, extent, rec = _resimulate(names, controllers, trials, wc, adv, found, info)
    res = WorstCaseResult(experiment=experiment, config=wc, trials=trials, knot_dt=wc.knot_dt, adversary=adv,
                          sampler_draws=n_s)
    for n in names:
        res.controllers[n] = ControllerWorstCase(
            name=n, method=info[n]["method"], iterations=info[n]["iterations"], env_seconds=info[n]["env_seconds"],
            worst=m[n], draws=draws[n], found=found[n], max_norm=float(extent[n].max()),
            recording=rec[n], backward_factor=info[n]["backward_factor"])
    res.wall_s = time.perf_counter() - t0
    return res


def _resimulate(names, controllers, trials, wc: WorstCaseConfig, adv: Adversary, found: dict, info: dict):
    """Fly without gradients, all controllers side by side, each trial's best point and (adam) the R last
    points of its search (a random-search controller flies its best point in their place); per controller
    and trial the candidate with the largest objective is the found disturbance: (found [B], metrics [B],
    extent [B], recording (CPU)) per controller."""
    B, R, C = trials.num_trials, wc.restarts, 1 + wc.restarts
    ctrls = [resolve_controller(controllers[n], n, trials.dt) for n in names]
    cands = [Points.cat([found[n], info[n]["final"] if info[n]["final"] is not None else found[n].repeat(R)])
             for n in names]
    points = Points.cat(cands)
    rec = fly_stack(ctrls, tiled(trials, C), adv, points, trials.duration)
    m = trial_metrics(rec, trials.config.e_max)
    extent = adv.extent(points, rec)
    key = "pos_rmse" if wc.objective == "rmse" else "max_err"
    out = tuple({} for _ in range(4))
    for k, n in enumerate(names):
        obj = m[key][k * C * B:(k + 1) * C * B].reshape(C, B)
        # the best point first: a later candidate replaces it only where it is strictly worse for the controller
        pick = torch.where(obj[1:].amax(0) > obj[0], 1 + obj[1:].argmax(0), torch.zeros(B, dtype=torch.long))
        idx = pick * B + torch.arange(B)
        out[0][n] = cands[k].index(idx)
        out[1][n] = {kk: v[k * C * B:(k + 1) * C * B][idx] for kk, v in m.items()}
        out[2][n] = extent[k * C * B:(k + 1) * C * B][idx]
        out[3][n] = recording_to_cpu(rec[(k * C * B + idx).to(rec.pos.device)])
    return out


__all__ = ["DEFAULT_BUDGET", "DEFAULT_ITERATIONS", "ITERATIONS", "NOT_SEARCHABLE", "OBJECTIVES", "PROFILE_DEFAULTS", "SEARCHABLE", "TIE_RTOL",
           "ControllerWorstCase", "WorstCaseConfig", "WorstCaseResult", "check_budget", "check_experiment",
           "fly_stack", "num_knots", "search_trials", "subset_trials", "tiled", "trial_metrics",
           "worst_case"]
