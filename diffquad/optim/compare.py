"""Start against tuned gains, side by side, on held-out trials of every normal-mode experiment and on the
delay-margin test (what `train/tune_gains.py` reports after tuning: `gains.tune.json` "comparison", printed,
and the lower panels of `gains.png`).

The numbers are the evaluation harness's own (`diffquad.evaluation.experiments.evaluate` and
`delay_margin`), resolved exactly as `eval/run.py --setting S --experiment E --trajectory T --seed N
--num_trials n --duration d --gains FILE` (or `--delay_margin`) resolves them, so such a run of a written
gains file reproduces its column. The seed (`report_seed`) is derived from the tuning seed with
`numpy.random.SeedSequence` under its own stream name ("report"): the tuner never trained or selected on
it, and it is never `eval/run.py`'s default seed (42).

Gain sets fly stacked in one batch (paired trials: the same vehicles, disturbances and trajectories for
each), which equals one flight per gain set to float32 rounding, and the experiments' trials and the
delay-margin test's 5 × 51 envs fly side by side in that batch (`diffquad.evaluation.concat.
evaluate_with_margin`: each experiment's trials drawn and scored as `evaluate` draws and scores them, the
delay-margin envs built and read as `delay_margin` builds and reads them, each run's block with the motor
noise of its own flight), so the whole comparison is one flight. Where the delay-margin record cannot share
it (another motor noise: a setting whose delay-margin flights have none), the delay margin is a second
flight.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

import torch

from diffquad.control import registry
from diffquad.control.gains import Gains
from diffquad.evaluation.concat import evaluate_runs, evaluate_with_margin
from diffquad.evaluation.resolve import Overrides, resolve
from diffquad.evaluation.settings import SETTINGS, Setting
from diffquad.optim import prebuild
from diffquad.optim.streams import stream_seed

#: the normal-mode experiments of the comparison (every scenario of the evaluation suite)
NORMAL_EXPERIMENTS = ("no", "wind", "payload", "force", "torque", "rotoreff", "latency", "uncertainty")
#: the issue's goals for a tuned gain set against its start (see `goals`)
GOAL_NO_RMSE_FACTOR = 2.0
GOAL_HEADING_FACTOR = 1.25
GOAL_DELAY_MARGIN = 0.05


def report_seed(seed: int) -> int:
    """The comparison's seed for tuning seed `seed`: stream "report" of `stream_seed`, never a setting's
    evaluation seed."""
    s = stream_seed(seed, "report")
    return s if s not in {st.seed for st in SETTINGS.values()} else stream_seed(seed, "report", 1)


def _gains_dict(g: Gains | Mapping[str, Any]) -> dict[str, Any]:
    return g.to_dict() if isinstance(g, Gains) else dict(g)


def compare_gains(controller: str | registry.ControllerInfo, gain_sets: Mapping[str, Gains | Mapping[str, Any]],
                  *, setting: str | Setting | None = None, trajectory: str = "random", num_trials: int = 100,
                  seed: int = 0, duration: float = Overrides.duration, max_delay: float = 0.5,
                  experiments: Sequence[str] = NORMAL_EXPERIMENTS, with_delay_margin: bool = True,
                  device: str = "cpu", compile: bool | str = False) -> dict[str, Any]:
    """Held-out summaries of every gain set (label → gains of `controller`) under each of `experiments`
    (`num_trials` trials of `duration` s at `seed`, the comparison's own seed: pass `report_seed(tuning
    seed)`) and their delay margins on the five delay-margin trajectories (`max_delay` s). JSON-able:
    {"seed", "num_trials", "duration", "setting", "trajectory", "labels", "experiments": {exp: {label:
    summary}}, "delay_margin": {"e_th", "max_delay", "trajectories", "margins": {label: {traj: s}}, "min":
    {label: s}, "max_tilt_at_margin_deg": {label: {traj: deg or None}}}, "wall_s", "cpu_s"} (the tilt: the
    largest of the flight at each margin's delay, `DelayMarginResult.tilt_at_margin`). `compile`: the closed
    loop's path (`fly`'s `compile`; "aoti": the flight's cached artifact, the eager loop's numbers to float32
    round-off)."""
    t0, c0 = time.perf_counter(), time.process_time()
    name = controller.name if isinstance(controller, registry.ControllerInfo) else controller
    gains = {label: _gains_dict(g) for label, g in gain_sets.items()}
    dev = torch.device(device)

    def factories(r):
        opts = dict(r.controller_options.get(name, {}))
        return {label: (lambda g=g: registry.make_controller(name, gains=g, dt=r.dt, device=r.device,
                                                             dtype=r.dtype, workers=r.workers, **opts))
                for label, g in gains.items()}

    out: dict[str, Any] = {"seed": seed, "num_trials": num_trials, "duration": duration, "labels": list(gains),
                           "experiments": {}}
    runs = [resolve(setting, [name], experiment=exp, trajectory=trajectory, seed=seed, num_trials=num_trials,
                    duration=duration, device=dev, compile=compile) for exp in experiments]
    dm = None
    if with_delay_margin:  # the experiments' trials and the delay-margin batch in one flight where they can share it
        r = resolve(setting, [name], run_mode="delay_margin", seed=seed, num_trials=num_trials, duration=duration,
                    device=dev, compile=compile)
        results, dm = evaluate_with_margin(factories(r), runs, r, max_delay=max_delay)
    elif runs:  # every experiment's trials in one flight (`evaluate_runs`: each summary as `evaluate` gives it)
        results = evaluate_runs(factories(runs[0]), runs)
    if runs:
        for exp, res in zip(experiments, results):
            out["experiments"][exp] = {label: dict(c.summary) for label, c in res.controllers.items()}
        out["setting"], out["trajectory"] = runs[-1].setting.name, runs[-1].trajectory
    if dm is not None:
        out["delay_margin"] = {"e_th": dm.e_th, "max_delay": dm.max_delay, "trajectories": list(dm.trajectories),
                               "margins": dm.margins, "min": dm.min,
                               "max_tilt_at_margin_deg": {lb: {t: dm.tilt_at_margin(lb, t) for t in dm.trajectories}
                                                          for lb in dm.margins}}
        out.setdefault("setting", r.setting.name)
    out["wall_s"] = time.perf_counter() - t0
    out["cpu_s"] = time.process_time() - c0  # this process's CPU (wall / cpu: the share of a core it got)
    return out


def compare_tuning(opts: Any, info: registry.ControllerInfo, start: Gains, tuned: Gains) -> dict[str, Any]:
    """`compare_gains` of a tuning run (`TuneOptions`): "start" and "tuned" on `opts.compare_trials` trials of
    `opts.heldout_duration` s, its setting and trajectory, at `report_seed(opts.seed)`, plus the `goals`."""
    rep = compare_gains(info, {"start": start, "tuned": tuned}, setting=opts.run.setting,
                        trajectory=opts.trajectory, num_trials=opts.compare_trials, seed=report_seed(opts.seed),
                        duration=opts.heldout_duration, device=opts.device,
                        compile=prebuild.after_search_compile(opts.compile))
    rep["goals"] = goals(rep)
    return rep


def _ratio(a, b) -> float | None:
    return None if a is None or b is None or b == 0 else a / b


def goals(report: Mapping[str, Any], start: str = "start", tuned: str = "tuned") -> dict[str, Any]:
    """The issue's goals for `tuned` against `start` in a `compare_gains` report: no-disturbance RMSE at least
    `GOAL_NO_RMSE_FACTOR` × lower and heading no worse; under every experiment RMSE ≤ start's, heading ≤
    `GOAL_HEADING_FACTOR` × start's, success 100 %; delay margin ≥ `GOAL_DELAY_MARGIN` s on every trajectory.
    A start without a successful trial under an experiment has no mean: any finite tuned mean meets its RMSE
    and heading goals there. {goal: bool} plus "all"."""
    ex = report["experiments"]
    out: dict[str, Any] = {}
    if "no" in ex:
        s, t = ex["no"][start], ex["no"][tuned]
        r = _ratio(s["pos_rmse_mean"], t["pos_rmse_mean"])
        out["no_rmse_2x_lower"] = r is not None and r >= GOAL_NO_RMSE_FACTOR
        out["no_heading_no_worse"] = _le(t["heading_err_mean_deg"], s["heading_err_mean_deg"])
    for exp, per in ex.items():
        s, t = per[start], per[tuned]
        out[f"{exp}_rmse_le_start"] = _le(t["pos_rmse_mean"], s["pos_rmse_mean"])
        out[f"{exp}_heading_le_1.25x"] = _le(t["heading_err_mean_deg"], GOAL_HEADING_FACTOR * s["heading_err_mean_deg"]
                                             if s["heading_err_mean_deg"] is not None else None)
        out[f"{exp}_success_100"] = t["success_rate"] == 1.0
    if "delay_margin" in report:
        m = report["delay_margin"]["margins"][tuned]
        out["delay_margin_ge_0.05"] = all(v >= GOAL_DELAY_MARGIN - 1e-9 for v in m.values())
    out["all"] = all(out.values())
    return out


def _le(a, b) -> bool:
    """`a` (the tuned's mean) no larger than `b` (the start's bound); `b` None: the start flew no trial
    successfully (its error unbounded), so any finite `a` is no worse; `a` None: the tuned flew none."""
    return a is not None and math.isfinite(a) and (b is None or a <= b)


def _f(v, fmt: str) -> str:
    return "—" if v is None else format(v, fmt)


def format_comparison(report: Mapping[str, Any]) -> str:
    """Text tables: per experiment RMSE / heading / success of every gain set (and tuned / start RMSE
    ratio of the first two), then the delay margins."""
    labels = report["labels"]
    head = ["experiment", *(f"{lb} RMSE [m]" for lb in labels), *(f"{lb} heading [°]" for lb in labels),
            *(f"{lb} success" for lb in labels)]
    if len(labels) >= 2:
        head.append(f"RMSE {labels[0]}/{labels[1]}")
    rows = []
    for exp, per in report["experiments"].items():
        row = [exp]
        row += [f"{_f(per[lb]['pos_rmse_mean'], '.4f')} ± {_f(per[lb]['pos_rmse_std'], '.3f')}" for lb in labels]
        row += [f"{_f(per[lb]['heading_err_mean_deg'], '.3f')} ± {_f(per[lb]['heading_err_std_deg'], '.2f')}"
                for lb in labels]
        row += [f"{100 * per[lb]['success_rate']:.0f}%" for lb in labels]
        if len(labels) >= 2:
            row.append(_f(_ratio(per[labels[0]]["pos_rmse_mean"], per[labels[1]]["pos_rmse_mean"]), ".2f"))
        rows.append(row)
    text = [f"held-out comparison: {report['num_trials']} trials of {report['duration']:g} s, seed "
            f"{report['seed']}, setting {report.get('setting')}, trajectory {report.get('trajectory')}",
            _table(head, rows)]
    if "delay_margin" in report:
        dm = report["delay_margin"]
        rows = [[lb, *(f"{dm['margins'][lb][t]:.2f}" for t in dm["trajectories"]), f"{dm['min'][lb]:.2f}"]
                for lb in labels]
        text += [f"delay margin [s] (e_th = {dm['e_th']:g} m, max delay {dm['max_delay']:g} s)",
                 _table(["gains", *dm["trajectories"], "min"], rows)]
        tilt = dm.get("max_tilt_at_margin_deg")
        if tilt:
            rows = [[lb, *("—" if tilt[lb][t] is None else f"{tilt[lb][t]:.0f}" for t in dm["trajectories"])]
                    for lb in labels]
            text += ["largest tilt of the flight at the margin [deg] (0 upright, 180 upside down)",
                     _table(["gains", *dm["trajectories"]], rows)]
    if "goals" in report:
        missed = [k for k, v in report["goals"].items() if k != "all" and not v]
        text.append("goals: all met" if not missed else f"goals missed: {', '.join(missed)}")
    return "\n".join(text)


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    w = [max(len(str(r[i])) for r in [head, *rows]) for i in range(len(head))]
    line = lambda r: "  ".join(str(c).ljust(w[i]) for i, c in enumerate(r))  # noqa: E731
    return "\n".join([line(head), line(["-" * x for x in w]), *(line(r) for r in rows)])


def draw_comparison(axes, report: Mapping[str, Any]) -> None:
    """Three panels on `axes` (a sequence of 3 matplotlib axes): RMSE and heading error per experiment (bars per
    gain set, log scale, std as error bars) and the delay margin per trajectory."""
    import numpy as np

    labels = report["labels"]
    exps = list(report["experiments"])
    x = np.arange(len(exps))
    w = 0.8 / max(1, len(labels))
    for ax, key, std, ylabel in ((axes[0], "pos_rmse_mean", "pos_rmse_std", "held-out position RMSE [m]"),
                                 (axes[1], "heading_err_mean_deg", "heading_err_std_deg", "heading error [°]")):
        for i, lb in enumerate(labels):
            vals = [report["experiments"][e][lb][key] for e in exps]
            errs = [report["experiments"][e][lb][std] for e in exps]
            ax.bar(x + (i - (len(labels) - 1) / 2) * w, [math.nan if v is None else v for v in vals], w,
                   yerr=[0 if v is None else v for v in errs], capsize=2, color=f"C{i}", label=lb,
                   error_kw={"lw": 0.8})
        ax.set_xticks(x)
        ax.set_xticklabels(exps, rotation=30, fontsize=8)
        ax.set_yscale("log")
        ax.set_ylabel(ylabel, fontsize=9)
        ax.grid(True, axis="y", which="both", alpha=0.3)
        ax.legend(fontsize=8)
    ax = axes[2]
    if "delay_margin" in report:
        dm = report["delay_margin"]
        xt = np.arange(len(dm["trajectories"]))
        for i, lb in enumerate(labels):
            ax.bar(xt + (i - (len(labels) - 1) / 2) * w, [dm["margins"][lb][t] for t in dm["trajectories"]], w,
                   color=f"C{i}", label=lb)
        ax.axhline(GOAL_DELAY_MARGIN, color="k", ls="--", lw=0.8, label=f"goal {GOAL_DELAY_MARGIN:g} s")
        ax.set_xticks(xt)
        ax.set_xticklabels(dm["trajectories"], rotation=30, fontsize=8)
        ax.set_ylabel("delay margin [s]", fontsize=9)
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(fontsize=8)
    ax.set_title(f"seed {report['seed']}, {report['num_trials']} trials", fontsize=9)


__all__ = ["GOAL_DELAY_MARGIN", "GOAL_HEADING_FACTOR", "GOAL_NO_RMSE_FACTOR", "NORMAL_EXPERIMENTS",
           "compare_gains", "compare_tuning", "draw_comparison", "format_comparison", "goals", "report_seed"]
