"""One gain-tuning run (what `train/tune_gains.py` does), importable: options → problem → search → files.

`TuneOptions` holds the run's choices (validated in `check`, `ValueError` naming the bad value and what is
allowed); `run(opts)` tunes and writes, beside the gains file `gains.json`:

* `gains.tune.json`: the options, the resolved setting values, the parameter space, the start / best held-out
  scores, the budget spent (env-seconds charged, held-out env-seconds, wall s) and the whole history;
* `gains.png`: training and held-out loss against the charged env-seconds;
* `gains_tb/`: TensorBoard scalars (`tensorboard --logdir ...`).

The gains file holds every gain of the controller (`{"<controller>": {...}}`), i.e. exactly what `eval/run.py
--gains` reads; the best held-out point is written, not the last.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import torch

from classical import tuning
from classical.gains import Gains
from diffquad.optim import GradConfig, LossConfig, Problem, SearchConfig, TrialStream, search
from diffquad.optim.methods import GRADIENT_METHODS, METHODS, SearchResult
from diffquad.optim.report import TensorBoardLog, clean_rows, plot_history, write_json

#: default length (s) of the held-out trials: the evaluation's trial length
HELDOUT_DURATION = 5.0


def _settings():
    from diffquad.evaluation import settings

    return settings


def _gain_sets():
    from classical import gain_sets

    return gain_sets


@dataclass
class TuneOptions:
    """See `train/tune_gains.py --help` for every field (units: horizon / window s, budget env-seconds)."""

    controller: str = "geo"
    experiment: str = "no"
    trajectory: str = "random"
    setting: str | None = None
    iterations: int = 1000
    budget: float | None = 40000.0
    batch: int = 64
    horizon: float = 5.0
    heldout_trials: int = 64
    heldout_duration: float = HELDOUT_DURATION
    eval_every: int = 5
    seed: int = 0
    init: str | None = None
    init_scale: float = 1.0
    method: str = "adam"
    lr: float = 0.05
    clip: float | None = 1.0
    grad_decay: float = 1.0
    window: float | None = None
    popsize: int | None = None
    sigma: float = 0.3
    heading_weight: float = 0.0
    effort_weight: float = 0.0
    tune: tuple[str, ...] | None = None
    out: str | None = None
    device: str = "cpu"
    progress: bool = True
    tensorboard: bool = True


def check(opts: TuneOptions) -> None:
    """Validate names and numbers (`ValueError` naming the value and what is allowed)."""
    tuning.check_controller(opts.controller)
    if opts.method not in METHODS:
        raise ValueError(f"unknown method {opts.method!r}; allowed: {', '.join(METHODS)}")
    if opts.method in GRADIENT_METHODS and opts.controller in tuning.GRADIENT_FREE_ONLY:
        grad_ok = [c for c in tuning.TUNED if c not in tuning.GRADIENT_FREE_ONLY]
        free = [m for m in METHODS if m not in GRADIENT_METHODS]
        raise ValueError(f"controller {opts.controller!r} cannot be differentiated: use --method "
                         f"{' or '.join(free)}; --method {opts.method} works with {', '.join(grad_ok)}")
    _settings().get_setting(opts.setting)
    for name in ("batch", "heldout_trials", "iterations", "eval_every"):
        v = getattr(opts, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an integer ≥ 1, got {v!r}")
    for name in ("horizon", "init_scale", "heldout_duration"):
        v = getattr(opts, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    if opts.seed < 0:
        raise ValueError(f"seed must be ≥ 0, got {opts.seed}")
    tuning.tuned_names(opts.controller, opts.tune)
    try:
        GradConfig(decay=opts.grad_decay, window=opts.window)
    except ValueError as e:
        raise ValueError(f"grad_decay / window: {e}") from None
    LossConfig(heading_weight=opts.heading_weight, effort_weight=opts.effort_weight)
    search_config(opts)


def search_config(opts: TuneOptions) -> SearchConfig:
    return SearchConfig(method=opts.method, iterations=opts.iterations, budget=opts.budget,
                        eval_every=opts.eval_every, lr=opts.lr, clip=opts.clip, popsize=opts.popsize,
                        sigma=opts.sigma, seed=opts.seed)


def setting_values(opts: TuneOptions) -> dict[str, Any]:
    """The setting's values (`Setting.as_dict`)."""
    return _settings().get_setting(opts.setting).as_dict()


def resolved(opts: TuneOptions):
    """The run values `eval/run.py --setting <setting> --experiment <experiment> --trajectory <trajectory>`
    would use (`diffquad.evaluation.resolve.resolve`, no other flag given): the same vehicles, trajectory
    sampler, motor noise, initial rotor speeds, scenario variants and controller options."""
    from types import SimpleNamespace

    from diffquad.control.registry import registered
    from diffquad.evaluation.resolve import resolve

    flags = SimpleNamespace(experiment=opts.experiment, trajectory=opts.trajectory, vehicle=None,
                            reference_vehicle=None, motor_noise=None, delay_margin=False, when2fail=False,
                            gains=None, seed=None, fail_threshold=None, max_intensity=None, intensity_step=None,
                            e_th=None, serial=False, workers=1)
    return resolve(flags, _settings().get_setting(opts.setting), [opts.controller], list(registered()))


def initial_gains(opts: TuneOptions) -> tuple[Gains, str]:
    """The starting gains (before `init_scale`) and where they came from: `init` a built-in gain-set name or a
    gains file; None: the setting's gain set."""
    sets = _gain_sets()
    src = opts.init if opts.init is not None else setting_values(opts)["gains"]
    if src in sets.gain_set_names():
        return tuning.parse_gains(opts.controller, sets.gain_set(src, opts.controller)), f"gain set {src!r}"
    if not (str(src).lower().endswith(".json") or Path(str(src)).is_file()):
        raise ValueError(f"--init {src!r} is neither a gain set ({', '.join(sets.gain_set_names())}) nor a "
                         f"gains file (.json)")
    if not Path(str(src)).is_file():
        raise ValueError(f"--init: no such gains file {str(src)!r}")
    try:  # validates the file
        tuning.parse_gains(opts.controller, str(src))
    except ValueError as e:
        raise ValueError(f"--init {str(src)!r}: {e}") from None
    raw = json.loads(Path(str(src)).read_text())  # a partial file starts from the setting's gain set
    raw = raw[opts.controller] if opts.controller in raw else raw.get("gains", raw) if "type" in raw else raw
    set_name = setting_values(opts)["gains"]
    merged = {**sets.gain_set(set_name, opts.controller), **raw}
    return tuning.parse_gains(opts.controller, merged), f"file {str(src)!r} on gain set {set_name!r}"


def trial_options(opts: TuneOptions) -> dict[str, Any]:
    """`make_trials` keyword arguments of the resolved setting (everything but experiment, trajectory, number
    of trials, seed and duration), plus the device."""
    r = resolved(opts)
    return {"vehicle": r.vehicle, "reference_vehicle": r.reference_vehicle, "motor_noise": r.motor_noise,
            "motor_noise_clip": r.motor_noise_clip, "initial_rotors": r.initial_rotors,
            "scenario_options": dict(r.scenario_options), "device": opts.device}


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


def build_problem(opts: TuneOptions, base: Gains) -> tuple[Problem, TrialStream]:
    r = resolved(opts)
    stream = TrialStream(opts.experiment, r.trajectory, opts.batch, opts.seed, opts.horizon,
                         opts.heldout_trials, opts.heldout_duration, trial_options(opts))
    space = tuning.gain_space(opts.controller, opts.tune)
    ctrl_kw = dict(r.controller_options.get(opts.controller, {}))
    build = tuning.make_builder(opts.controller, base, device=opts.device, **ctrl_kw)
    problem = Problem(space, build, stream, stream.heldout(),
                      loss=LossConfig(heading_weight=opts.heading_weight, effort_weight=opts.effort_weight),
                      grad=GradConfig(decay=opts.grad_decay, window=opts.window))
    return problem, stream


def run(opts: TuneOptions) -> dict[str, Any]:
    """Tune (see the module docstring); returns the record written to `gains.tune.json` (plus "paths")."""
    check(opts)
    torch.set_default_dtype(torch.float32)
    start_gains, source = initial_gains(opts)
    names = tuning.tuned_names(opts.controller, opts.tune)
    base = tuning.scaled(start_gains, names, opts.init_scale) if opts.init_scale != 1 else start_gains
    paths = output_paths(opts)
    problem, _ = build_problem(opts, base)
    z0 = problem.space.encode({n: getattr(base, n) for n in names})
    cfg = search_config(opts)
    tb = TensorBoardLog(paths["tensorboard"]) if opts.tensorboard else None
    bar = None
    if opts.progress:
        from tqdm import tqdm

        # the budget (env-s), not the iteration cap, is what ends a default run: the bar counts it
        total, unit = (opts.budget, "env-s") if opts.budget is not None else (opts.iterations, "it")
        bar = tqdm(total=total, desc=f"tune {opts.controller} ({opts.method})", unit=unit, dynamic_ncols=True,
                   mininterval=1.0, bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} {unit} [{elapsed}<{remaining}{postfix}]")
    t0 = time.perf_counter()
    try:
        res = search(problem, z0, cfg, on_row=None if tb is None else tb.log, progress=bar)
    finally:
        if bar is not None:
            bar.close()
        if tb is not None:
            tb.close()
    best = tuning.gains_with(base, problem.space.to_lists(res.best_z))
    tuning.write_gains_file(paths["gains"], opts.controller, best)
    record = make_record(opts, res, problem, source, base, best, time.perf_counter() - t0)
    write_json(paths["record"], record)
    plot_history({opts.method: res.history}, paths["plot"],
                 f"{opts.controller} · {opts.experiment} · {opts.trajectory} · batch {opts.batch} · seed {opts.seed}")
    record["paths"] = {k: str(v) for k, v in paths.items()}
    if res.stopped == "interrupted":  # the files above hold the best gains so far and the history
        from diffquad.evaluation.run_guard import Interrupted

        raise Interrupted(f"kept the best gains of {len(res.history) - 1} iterations in {paths['gains']} and the "
                          f"history in {paths['record']}")
    return record


def _score(s) -> dict[str, Any]:
    return {"loss": s.loss, "rmse": s.rmse, "success_rate": s.success_rate}


def make_record(opts: TuneOptions, res: SearchResult, problem: Problem, source: str, base: Gains, best: Gains,
                wall_s: float) -> dict[str, Any]:
    factors = [r["backward_factor"] for r in res.history if "backward_factor" in r]
    return {
        "options": dataclasses.asdict(opts),
        "setting": resolved(opts).record(),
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
    }


__all__ = ["HELDOUT_DURATION", "TuneOptions", "build_problem", "check", "initial_gains", "output_paths", "run",
           "setting_values", "trial_options"]
