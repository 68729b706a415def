"""One gain-tuning run of any registered controller (what `train/tune_gains.py` does): options → problem →
search → files.

`TuneOptions` holds the run record of the tuning (`run`: the one controller, its setting, experiment,
trajectory, held-out trials, seed and device, resolved once by `diffquad.evaluation.resolve.resolve` as
`eval/run.py --setting S --experiment E --trajectory T` would) and the tuning's own knobs (validated in
`check`, `ValueError` naming the bad value and what is allowed); `TuneOptions.create` builds both.
`run(opts)` tunes and writes, beside the gains file `gains.json`:

* `gains.tune.json`: the knobs, the objective (`diffquad.optim.robust`), the run record (`"setting"`), the
  parameter space, the start / best held-out scores, the budget spent (env-seconds charged, held-out
  env-seconds, wall s), the whole history and the start-vs-tuned comparison (`diffquad.optim.compare`);
* `gains.png`: training and held-out loss against the charged env-seconds (and the comparison's panels);
* `gains_tb/`: TensorBoard scalars (`tensorboard --logdir ...`).

The gains file holds every gain of the controller (`{"<controller>": {...}}`), i.e. exactly what `eval/run.py
--gains` reads; the best held-out point is written, not the last.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import torch

from diffquad.control import registry
from diffquad.control.gains import Gains
from diffquad.control.registry import ControllerInfo
from diffquad.evaluation.config import InputError
from diffquad.evaluation.resolve import Overrides, RunConfig, resolve
from diffquad.optim import compare, prebuild, robust
from diffquad.optim import gains as tuning
from diffquad.optim import select as selection
from diffquad.optim.methods import GRADIENT_METHODS, METHODS, SearchConfig, SearchResult, search
from diffquad.optim.problem import Problem
from diffquad.optim.report import TensorBoardLog, clean_rows, plot_history, write_json
from diffquad.optim.rollout import GradConfig, check_compile
from diffquad.optim.streams import TrialStream

#: default length (s) of the held-out trials: the evaluation's trial length
HELDOUT_DURATION = Overrides.duration
#: default number of held-out trials
HELDOUT_TRIALS = 64
#: default tuning seed (its streams: `diffquad.optim.streams`; never the evaluation's seed)
TUNE_SEED = 0


@dataclass
class TuneOptions:
    """One tuning run: `run`, its record (`TuneOptions.create`), and the tuning's knobs; see
    `train/tune_gains.py --help` for every one (units: horizon / window s, budget env-seconds; `compile`:
    the compiled closed loop, "graph" its whole period as one graph, False the eager one). The record's
    `num_trials` / `duration` are the held-out trials and their length, its `seed` the tuning seed."""

    run: RunConfig
    iterations: int = 40
    budget: float | None = 40000.0
    batch: int = 64
    horizon: float = 5.0
    eval_every: int = 5
    init: str | None = None
    init_scale: float = 1.0
    method: str = "adam"
    lr: float = 0.05
    clip: float | None = 1.0
    grad_decay: float = 1.0
    window: float | None = None
    popsize: int | None = None
    sigma: float = 0.3
    heading_weight: float | None = None
    effort_weight: float = 0.0
    robust: bool = True
    robust_latency_steps: int | None = None
    robust_uncertainty: float = 0.1
    robust_rotor_eff: float = 0.15
    robust_nominal_share: float | None = None
    latency_curriculum: bool = True
    select: bool | None = None
    select_trials: int = 100
    compare_trials: int = 100
    compile: bool | str = True
    tune: tuple[str, ...] | None = None
    out: str | None = None
    progress: bool = True
    tensorboard: bool = True

    # views of the record
    controller = property(lambda self: self.run.controllers[0])
    experiment = property(lambda self: self.run.experiment)
    trajectory = property(lambda self: self.run.trajectory)
    seed = property(lambda self: self.run.seed)
    device = property(lambda self: self.run.device)
    heldout_trials = property(lambda self: self.run.num_trials)
    heldout_duration = property(lambda self: self.run.duration)

    @classmethod
    def create(cls, controller: str, *, setting: str | None = None, experiment: str = "no",
               trajectory: str = "random", seed: int = TUNE_SEED, heldout_trials: int = HELDOUT_TRIALS,
               heldout_duration: float = HELDOUT_DURATION, device: str = Overrides.device, **knobs: Any
               ) -> TuneOptions:
        """The options of tuning `controller` in `setting` (None: `DEFAULT_SETTING`) on `experiment` /
        `trajectory`: the record `resolve` gives (`ValueError` naming the bad value) and `knobs`."""
        tuning.check_controller(controller)  # a controller that cannot be tuned is named as such
        try:
            run = resolve(setting, [controller], experiment=experiment, trajectory=trajectory, seed=seed,
                          num_trials=heldout_trials, duration=heldout_duration, device=device)
        except InputError as e:  # name the tuning's own fields
            msg = str(e)
            for field_, name in (("num_trials", "heldout_trials"), ("duration", "heldout_duration")):
                msg = msg.replace(f"{field_} must", f"{name} must")
            raise InputError(msg) from None
        return cls(run=run, **knobs)

    def knobs(self) -> dict[str, Any]:
        """Every knob (JSON-able), i.e. every field but the record."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "run"}
        out["tune"] = None if self.tune is None else list(self.tune)
        return out


def parse_budget(text: str) -> float | None:
    """A `--budget` value: env-seconds, or 'none' / 'off' for no limit (0 is refused by `SearchConfig`, it does
    not mean 'no limit')."""
    return None if text.lower() in ("none", "off") else float(text)


parse_budget.__name__ = "env-seconds or 'none'"  # argparse names the type in its error


def check(opts: TuneOptions) -> ControllerInfo:
    """Validate names and numbers (`ValueError` naming the value and what is allowed); returns what the
    controller declares (`diffquad.control.registry.info`), looked up once for the whole run."""
    if len(opts.run.controllers) != 1:
        raise ValueError(f"a tuning run tunes one controller; its record names {list(opts.run.controllers)}")
    info = tuning.check_controller(opts.controller)
    if opts.method not in METHODS:
        raise ValueError(f"unknown method {opts.method!r}; allowed: {', '.join(METHODS)}")
    if opts.method in GRADIENT_METHODS and not info.differentiable:
        grad_ok = [c for c in registry.tunable_controllers() if registry.info(c).differentiable]
        free = [m for m in METHODS if m not in GRADIENT_METHODS]
        raise ValueError(f"controller {opts.controller!r} cannot be differentiated: use --method "
                         f"{' or '.join(free)}; --method {opts.method} works with {', '.join(grad_ok)}")
    for name in ("batch", "iterations", "eval_every"):
        v = getattr(opts, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an integer ≥ 1, got {v!r}")
    for name in ("horizon", "init_scale"):
        v = getattr(opts, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    tuning.tuned_names(info, opts.tune)
    try:
        GradConfig(decay=opts.grad_decay, window=opts.window)
    except ValueError as e:
        raise ValueError(f"grad_decay / window: {e}") from None
    robust.loss_config(opts)
    if opts.select is not None and not isinstance(opts.select, bool):
        raise ValueError(f"select must be True, False or None (on with the robust objective), got {opts.select!r}")
    selection.SelectConfig(trials=opts.select_trials)
    check_compile(opts.compile, GradConfig(decay=opts.grad_decay, window=opts.window))
    if isinstance(opts.compare_trials, bool) or not isinstance(opts.compare_trials, int) or opts.compare_trials < 0:
        raise ValueError(f"compare_trials must be an integer ≥ 0 (0: no comparison), got {opts.compare_trials!r}")
    search_config(opts)
    return info


def search_config(opts: TuneOptions) -> SearchConfig:
    return SearchConfig(method=opts.method, iterations=opts.iterations, budget=opts.budget,
                        eval_every=opts.eval_every, lr=opts.lr, clip=opts.clip, popsize=opts.popsize,
                        sigma=opts.sigma, seed=opts.seed)


def initial_gains(opts: TuneOptions, info: ControllerInfo | None = None) -> tuple[Gains, str]:
    """The starting gains (before `init_scale`) and where they came from: `init` a gain-set name the
    controller declares or a gains file; None: the record's gain set (`info`: the controller's, default
    looked up)."""
    r = opts.run
    info = tuning.check_controller(opts.controller) if info is None else info
    sets = list(info.gain_sets)
    src = opts.init if opts.init is not None else r.gains_source
    if opts.init is None or src in sets:
        return tuning.parse_gains(info, info.gain_set(src)), f"gain set {src!r}"
    if not (str(src).lower().endswith(".json") or Path(str(src)).is_file()):
        raise ValueError(f"--init {src!r} is neither a gain set ({', '.join(sets)}) nor a gains file (.json)")
    if not Path(str(src)).is_file():
        raise ValueError(f"--init: no such gains file {str(src)!r}")
    try:  # validates the file
        tuning.parse_gains(info, str(src))
    except ValueError as e:
        raise ValueError(f"--init {str(src)!r}: {e}") from None
    raw = json.loads(Path(str(src)).read_text())  # a partial file starts from the setting's gain set
    raw = raw[opts.controller] if opts.controller in raw else raw.get("gains", raw) if "type" in raw else raw
    merged = {**info.gain_set(r.gains_source), **raw}
    return tuning.parse_gains(info, merged), f"file {str(src)!r} on gain set {r.gains_source!r}"


def output_paths(opts: TuneOptions) -> dict[str, Path]:
    """gains / record / plot / tensorboard paths; refuses an existing gains file (`FileExistsError`)."""
    if opts.out is None:
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        folder = Path("runs") / f"tune-{stamp}-{opts.controller}-{opts.experiment}-{opts.method}"
        k = 1
        while folder.exists():
            k += 1
            folder = Path("runs") / f"tune-{stamp}-{opts.controller}-{opts.experiment}-{opts.method}-{k}"
        gains = folder / "gains.json"
    else:
        gains = Path(opts.out)
    if gains.exists():
        raise FileExistsError(f"--out {str(gains)!r} exists; tuning never overwrites a gains file")
    stem = gains.name.removesuffix(".json")
    return {"gains": gains, "record": gains.with_name(stem + ".tune.json"), "plot": gains.with_name(stem + ".png"),
            "tensorboard": gains.with_name(stem + "_tb")}


def build_problem(opts: TuneOptions, base: Gains, info: ControllerInfo | None = None
                  ) -> tuple[Problem, TrialStream]:
    """The tuning problem of `opts` from the starting gains `base` (`info`: the controller's, default looked
    up) and its training-trial stream."""
    info = tuning.check_controller(opts.controller) if info is None else info
    stream = robust.make_stream(opts)
    space = tuning.gain_space(info, opts.tune)
    build = tuning.make_builder(info, base, device=opts.device, **opts.run.controller_options[info.name])
    problem = Problem(space, build, stream, stream.heldout(),
                      loss=robust.loss_config(opts),
                      grad=GradConfig(decay=opts.grad_decay, window=opts.window), compile=opts.compile)
    return problem, stream


def run(opts: TuneOptions) -> dict[str, Any]:
    """Tune (see the module docstring); returns the record written to `gains.tune.json` (plus "paths")."""
    info = check(opts)
    torch.set_default_dtype(torch.float32)
    start_gains, source = initial_gains(opts, info)
    names = tuning.tuned_names(info, opts.tune)
    base = tuning.scaled(info, start_gains, names, opts.init_scale) if opts.init_scale != 1 else start_gains
    paths = output_paths(opts)
    problem, stream = build_problem(opts, base, info)
    z0 = problem.space.encode({n: getattr(base, n) for n in names})
    cfg = search_config(opts)
    tb = TensorBoardLog(paths["tensorboard"]) if opts.tensorboard else None
    bar = None
    if opts.progress:
        from tqdm import tqdm

        # iterations (the cap that ends a default run: 40 of them charge ≈ 23 000 of its 40 000 env-s); the
        # env-seconds charged so far in the postfix (a run out of budget stops the bar short)
        bar = tqdm(total=opts.iterations, desc=f"tune {opts.controller} ({opts.method})", unit="it",
                   dynamic_ncols=True, mininterval=1.0)
    t0, c0, load0 = time.perf_counter(), time.process_time(), _load()
    pre = after_search_prebuild(opts, info, base)
    try:
        try:
            res = search(problem, z0, cfg, on_row=None if tb is None else tb.log, progress=bar,
                         curriculum=robust.curriculum(opts, stream, problem))
        finally:
            if bar is not None:
                bar.close()
            if tb is not None:
                tb.close()
        chosen = choose_checkpoint(opts, info, base, problem, res)
        best = tuning.gains_with(base, problem.space.to_lists(res.best_z))
        tuning.write_gains_file(paths["gains"], info, best)
        wall_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
        built = None if pre is None or res.stopped == "interrupted" else pre.wait(print if opts.progress else None)
        comparison = (compare.compare_tuning(opts, info, base, best)
                      if opts.compare_trials and res.stopped != "interrupted" else None)
    finally:
        if pre is not None:
            pre.stop()
    record = make_record(opts, res, problem, source, base, best, wall_s)
    # this process's CPU seconds (wall / CPU: the share of a core it got) and the machine's load around it
    record["budget"].update(cpu_s=cpu_s, load_average={"start": load0, "end": _load()}, prebuild=built)
    record.update(objective=robust.describe(opts, problem.heldout.dt), selection=chosen, comparison=comparison)
    if res.levels is not None:  # the latency curriculum's levels (control periods): start, final, best's
        record["objective"]["latency_levels"] = res.levels
    write_json(paths["record"], record)
    plot_history({opts.method: res.history}, paths["plot"],
                 f"{opts.controller} · {opts.experiment} · {opts.trajectory} · batch {opts.batch} · seed {opts.seed}",
                 comparison=comparison)
    record["paths"] = {k: str(v) for k, v in paths.items()}
    if res.stopped == "interrupted":  # the files above hold the best gains so far and the history
        from diffquad.evaluation.run_guard import Interrupted

        raise Interrupted(f"kept the best gains of {len(res.history) - 1} iterations in {paths['gains']} and the "
                          f"history in {paths['record']}")
    return record


def after_search_prebuild(opts: TuneOptions, info: ControllerInfo, base: Gains) -> prebuild.Prebuild | None:
    """The process that builds the comparison's compiled flight during the search (`diffquad.optim.prebuild`);
    None where it flies eagerly (`--no_compile`) or there is none."""
    jobs = prebuild.jobs_of(opts, info, base.to_dict()) if opts.compile else []
    return prebuild.Prebuild.start(jobs) if jobs else None


def selecting(opts: TuneOptions) -> bool:
    """Whether the run chooses its written checkpoint by `diffquad.optim.select` (default: with the robust
    objective)."""
    return opts.robust if opts.select is None else opts.select


def choose_checkpoint(opts: TuneOptions, info: ControllerInfo, base: Gains, problem: Problem,
                      res: SearchResult) -> dict[str, Any] | None:
    """With selection on (`selecting`), replace `res.best_z` / `res.best` by the checkpoint
    `diffquad.optim.select` chooses among those after the start that fly the level the loss-best flies;
    returns the selection's record (None: off, interrupted, or no such checkpoint)."""
    if not selecting(opts) or res.stopped == "interrupted" or not res.checkpoints:
        return None
    top = max((flown, lvl) for _, _, _, lvl, flown in res.checkpoints)
    cands = [c for c in res.checkpoints if c[0] > 0 and (c[4], c[3]) == top]
    if not cands:
        return None
    rec = selection.select(info, base.to_dict(), [tuning.gains_with(base, problem.space.to_lists(c[1])).to_dict()
                                                  for c in cands],
                           [c[2].loss for c in cands], setting=opts.run.setting, experiment=opts.experiment,
                           trajectory=opts.trajectory, seed=opts.seed, duration=opts.heldout_duration,
                           cfg=selection.SelectConfig(trials=opts.select_trials), device=opts.device)
    it, z, s, lvl, _ = cands[rec["index"]]
    loss_best = next((c[0] for c in res.checkpoints if torch.equal(c[1], res.best_z)), None)
    rec.update(iteration=it, level=lvl, loss_best_iteration=loss_best, iterations=[c[0] for c in cands])
    res.best_z, res.best = z.clone(), s
    return rec


def _load() -> list[float] | None:
    """The 1/5/15-min load averages (None where the platform has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def _score(s) -> dict[str, Any]:
    return {"loss": s.loss, "rmse": s.rmse, "success_rate": s.success_rate}


def make_record(opts: TuneOptions, res: SearchResult, problem: Problem, source: str, base: Gains,
                best: Gains, wall_s: float) -> dict[str, Any]:
    factors = [r["backward_factor"] for r in res.history if "backward_factor" in r]
    return {
        "options": opts.knobs(),
        "setting": opts.run.record(),
        "init_source": source,
        "start_gains": base.to_dict(),
        "best_gains": best.to_dict(),
        "space": problem.space.describe(),
        "heldout": {"trials": opts.heldout_trials, "duration": opts.heldout_duration, "start": _score(res.start),
                    "best": _score(res.best)},
        "improvement": (res.start.loss / res.best.loss) if res.best.loss > 0 else None,
        "budget": {"env_seconds_charged": res.env_seconds, "limit": opts.budget, "stopped": res.stopped,
                   "heldout_env_seconds": res.heldout_env_seconds, "wall_s": wall_s,
                   "mean_backward_factor": (sum(factors) / len(factors)) if factors else None},
        "history": clean_rows(res.history),
        # every held-out checkpoint's tuned gains, level and score (the start first), for a later look
        "checkpoints": [{"iteration": it, "level": lvl, "flown": flown, "heldout_loss": s.loss,
                         "heldout_rmse": s.rmse, "gains": problem.space.to_lists(z)}
                        for it, z, s, lvl, flown in res.checkpoints],
    }


__all__ = ["HELDOUT_DURATION", "HELDOUT_TRIALS", "TUNE_SEED", "TuneOptions", "build_problem", "check",
           "initial_gains", "output_paths", "parse_budget", "run"]
