"""Tune at several robustness weights and plot held-out RMSE against delay margin: `python train/tune_pareto.py
--controller geo`.

Each point is one `train/tune_gains.py` run (`diffquad.optim.tune.run`, the comparison skipped) with the same
seed, setting and iterations (default 20, half the tuning default: a reduced budget per point), at one
robustness weight: `off` is the nominal objective (`--robust off`), an integer
N the robust default objective with latency uniform over 0 … N control periods (`--robust_latency_steps N`;
N = 5 is `train/tune_gains.py`'s default). Every tuned point, the starting gains and the controller's `paper`
and `default` gain sets are then flown on the tuning seed's "report" stream (`diffquad.optim.compare.
report_seed`; never trained or selected on): position RMSE of the no-disturbance experiment (`--report_trials`
trials) and the delay margin, minimum over the five delay-margin trajectories. Written to `--out`:
`pareto.json` (every point's gains, numbers and tuning record path) and `pareto.png` (RMSE against delay
margin, the non-dominated points joined), and each point's own files under `<out>/<label>/`. Every plotted
point is measured; nothing is interpolated. See docs/tuning.md, section "Robustness against tracking".
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from datetime import datetime
from pathlib import Path
from typing import Any

import torch

from diffquad.evaluation import run_guard
from diffquad.evaluation.settings import DEFAULT_SETTING, SETTINGS
from diffquad.optim.compare import compare_gains, report_seed
from diffquad.optim.report import write_json
from diffquad.optim.tune import (
    HELDOUT_DURATION,
    HELDOUT_TRIALS,
    TUNE_SEED,
    TuneOptions,
    check,
    initial_gains,
    output_paths,
    parse_budget,
    run,
)
from diffquad.trajectories import TRAJECTORIES

#: default robustness weights: the nominal objective, then latency ranges of 0 … N periods
DEFAULT_POINTS = ("off", "2", "5", "8")
#: default Adam iterations per point: half of `train/tune_gains.py`'s 40 (no env-second budget: a compiled
#: run's first backward pass, which compiles, would be charged as thousands of env-seconds)
DEFAULT_ITERATIONS = 20
#: reference gain sets marked on the plot beside the start
REFERENCE_SETS = ("paper", "default")


def parse_point(text: str) -> dict[str, Any]:
    """'off' → the nominal objective; an integer N ≥ 0 → the robust one with latency 0 … N periods."""
    if text.lower() == "off":
        return {"label": "off", "robust": False, "robust_latency_steps": None}
    try:
        n = int(text)
    except ValueError:
        n = -1
    if n < 0:
        raise ValueError(f"robustness point {text!r} is neither 'off' nor an integer N ≥ 0 (latency 0 … N periods)")
    return {"label": f"N={n}", "robust": True, "robust_latency_steps": n}


def build_parser() -> argparse.ArgumentParser:
    p = run_guard.OneLineParser(prog="train/tune_pareto.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--controller", required=True, help="a registered, differentiable tunable controller")
    p.add_argument("--points", nargs="+", default=list(DEFAULT_POINTS), metavar="off|N",
                   help="robustness weights: 'off' (nominal objective) or N (robust, latency 0 … N periods)")
    p.add_argument("--setting", choices=tuple(SETTINGS), default=DEFAULT_SETTING, help="evaluation setting")
    p.add_argument("--trajectory", choices=TRAJECTORIES, default="random", help="training trajectory")
    p.add_argument("--seed", type=int, default=TUNE_SEED, help="tuning seed (its report stream is the evaluation's)")
    p.add_argument("--budget", type=parse_budget, default=None, metavar="ENV_S",
                   help="budget per point in env-seconds ('none': the iterations alone)")
    p.add_argument("--iterations", type=int, default=DEFAULT_ITERATIONS, help="Adam iterations per point")
    p.add_argument("--batch", type=int, default=64, help="training trials per iteration")
    p.add_argument("--horizon", type=float, default=5.0, help="training flight length (s)")
    p.add_argument("--eval_every", type=int, default=5, help="held-out scoring every N iterations")
    p.add_argument("--heldout_trials", type=int, default=HELDOUT_TRIALS, help="held-out trials of each tuning")
    p.add_argument("--heldout_duration", type=float, default=HELDOUT_DURATION, help="held-out / report trial length (s)")
    p.add_argument("--report_trials", type=int, default=100, help="report trials of the no-disturbance RMSE")
    p.add_argument("--no_compile", action="store_true", help="tune through the eager closed loop")
    p.add_argument("--out", default=None, metavar="FOLDER", help="output folder (default: a new one under runs/)")
    p.add_argument("--no_progress", action="store_true", help="no progress bars")
    return p


def point_options(a: argparse.Namespace, point: dict[str, Any], out: Path) -> TuneOptions:
    knobs = {"budget": a.budget, "iterations": a.iterations, "batch": a.batch, "horizon": a.horizon,
             "eval_every": a.eval_every, "robust": point["robust"], "compare_trials": 0,
             "compile": not a.no_compile, "out": str(out / point["label"] / "gains.json"),
             "progress": not a.no_progress, "tensorboard": False,
             "select": False}
    # a point is its objective's lowest-loss checkpoint: the front shows the weights' trade-off, not
    # tune_gains' admissibility filter (docs/tuning.md, "Which checkpoint is written")
    if point["robust"]:
        knobs["robust_latency_steps"] = point["robust_latency_steps"]
    return TuneOptions.create(a.controller, setting=a.setting, trajectory=a.trajectory, seed=a.seed,
                              heldout_trials=a.heldout_trials, heldout_duration=a.heldout_duration, **knobs)


def measure(info, gain_sets: dict[str, Any], a: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """No-disturbance RMSE / heading / success and delay margins of every gain set on the report seed."""
    rep = compare_gains(info, gain_sets, setting=a.setting, trajectory=a.trajectory, num_trials=a.report_trials,
                        seed=report_seed(a.seed), duration=a.heldout_duration, experiments=("no",))
    out = {}
    for label in gain_sets:
        s = rep["experiments"]["no"][label]
        out[label] = {"rmse": s["pos_rmse_mean"], "rmse_std": s["pos_rmse_std"],
                      "heading_deg": s["heading_err_mean_deg"], "success_rate": s["success_rate"],
                      "delay_margin": rep["delay_margin"]["margins"][label],
                      "delay_margin_min": rep["delay_margin"]["min"][label]}
    return out


def pareto_labels(points: dict[str, dict[str, Any]]) -> list[str]:
    """Labels of the points no other point dominates (RMSE ≤, margin ≥ and success rate ≥, one of them
    strictly), by margin. The RMSE is over a point's successful trials only, so a point that loses more trials never
    dominates one that loses fewer; a point without a successful trial (RMSE None) is on no front."""
    def dominated(p, q):
        pq = (p["rmse"], -p["delay_margin_min"], -p.get("success_rate", 1.0))
        qq = (q["rmse"], -q["delay_margin_min"], -q.get("success_rate", 1.0))
        return all(b <= a for a, b in zip(pq, qq)) and any(b < a for a, b in zip(pq, qq))
    ok = {k: v for k, v in points.items() if v["rmse"] is not None}
    front = [k for k, p in ok.items() if not any(dominated(p, q) for j, q in ok.items() if j != k)]
    return sorted(front, key=lambda k: (ok[k]["delay_margin_min"], -ok[k]["rmse"]))


def plot(record: dict[str, Any], path: Path) -> None:
    """RMSE (log) against the minimum delay margin: tuned points joined in weight order, references marked,
    the non-dominated set as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    tuned = [p for p in record["points"] if p["rmse"] is not None]
    ax.plot([p["delay_margin_min"] for p in tuned], [p["rmse"] for p in tuned], "o-", color="C0", lw=0.8,
            label="tuned (robustness weight)")
    for p in tuned:  # a point that lost trials says so: its RMSE is over the successful ones only
        ok = p["success_rate"] == 1
        text = p["label"] if ok else f"{p['label']} ({100 * p['success_rate']:.0f} % success)"
        ax.annotate(text, (p["delay_margin_min"], p["rmse"]), textcoords="offset points", xytext=(5, 4),
                    fontsize=8)
    styles = {"start": ("*", "k", 14), "paper": ("s", "C3", 9), "default": ("^", "C2", 9)}
    for label, ref in record["references"].items():
        if ref["rmse"] is None:  # no successful trial: no RMSE to plot (pareto.json and the summary say so)
            continue
        m, c, size = styles.get(label, ("D", "C4", 8))
        ax.plot(ref["delay_margin_min"], ref["rmse"], m, color=c, ms=size, mfc="none" if label == "start" else c,
                ls="none", label=f"{label} gains", zorder=4 if label == "start" else 3)  # the hollow start on top
    allp = {p["label"]: p for p in tuned} | record["references"]
    front = [allp[k] for k in record["pareto"]]
    ax.plot([p["delay_margin_min"] for p in front], [p["rmse"] for p in front], "--", color="0.5", lw=1.0,
            label="non-dominated")
    ax.set_yscale("log")
    ax.margins(x=0.12)  # room for the labels of the points at the largest margin
    ax.set_xlabel("delay margin [s] (minimum over the five delay-margin trajectories)")
    ax.set_ylabel("position RMSE [m] (no disturbance)")
    ax.set_title(f"{record['controller']} · {record['setting']} · report seed {record['report_seed']} · "
                 f"{record['report_trials']} trials", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def out_folder(a: argparse.Namespace) -> Path:
    if a.out is not None:
        out = Path(a.out)
    else:
        out = Path("runs") / f"pareto-{datetime.now().strftime('%Y%m%d-%H%M%S')}-{a.controller}"
    if (out / "pareto.json").exists():
        raise FileExistsError(f"--out {str(out)!r} already holds a pareto.json; never overwritten")
    return out


def tune_points(a: argparse.Namespace, points: list[dict[str, Any]], out: Path,
                rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Tune every point in turn, appending each finished one's row to `rows` (kept on an interrupt)."""
    for point in points:
        rec = run(point_options(a, point, out))
        rows.append({**point, "gains": rec["best_gains"], "path": rec["paths"]["gains"],
                     "heldout": rec["heldout"], "budget": rec["budget"]})
    return rows


def interrupted(out: Path, rows: list[dict[str, Any]], e: KeyboardInterrupt) -> run_guard.Interrupted:
    """What an interrupt before pareto.json leaves: the points tuned to the end (`rows`, their files under
    `<out>/<label>/`) and, where the point in flight kept its best gains so far, what it says."""
    done = [r["label"] for r in rows]
    kept = f"the tuned points {', '.join(done)} are under {out}" if done else "no point was tuned to the end"
    inner = f"; the point in flight {e}" if isinstance(e, run_guard.Interrupted) and str(e) else ""
    return run_guard.Interrupted(f"{kept}{inner}; no pareto.json written")


def pareto(a: argparse.Namespace) -> dict[str, Any]:
    points = [parse_point(t) for t in a.points]
    labels = [p["label"] for p in points]
    if len(set(labels)) != len(labels):
        raise ValueError(f"--points names a weight twice: {a.points}")
    out = out_folder(a)
    first = point_options(a, points[0], out)
    info = check(first)
    for p in points:  # every point's options and gains file are checked before the first tuning starts
        check(point_options(a, p, out))
        output_paths(point_options(a, p, out))
    start, _ = initial_gains(first, info)
    refs = {"start": start.to_dict(), **{s: info.gain_set(s) for s in REFERENCE_SETS}}
    rows: list[dict[str, Any]] = []
    try:
        tune_points(a, points, out, rows)
        measured = measure(info, {**refs, **{r["label"]: r["gains"] for r in rows}}, a)
    except KeyboardInterrupt as e:  # Ctrl-C / SIGTERM: say which points' files were kept
        raise interrupted(out, rows, e) from None
    for r in rows:
        r.update(measured[r["label"]])
    record = {"controller": a.controller, "setting": a.setting, "trajectory": a.trajectory, "seed": a.seed,
              "report_seed": report_seed(a.seed), "report_trials": a.report_trials,
              "duration": a.heldout_duration, "budget_per_point": a.budget,
              "iterations_per_point": a.iterations, "points": rows,
              "references": {k: {"gains": g, **measured[k]} for k, g in refs.items()}}
    record["pareto"] = pareto_labels({**{r["label"]: r for r in rows}, **record["references"]})
    write_json(out / "pareto.json", record)
    plot(record, out / "pareto.png")
    record["paths"] = {"json": str(out / "pareto.json"), "png": str(out / "pareto.png")}
    return record


def summary(record: dict[str, Any]) -> str:
    lines = [f"{'gains':<10} {'RMSE [m]':>9} {'heading [°]':>11} {'success':>8} {'margin min [s]':>14}"]
    for label, p in [*((p["label"], p) for p in record["points"]), *record["references"].items()]:
        rmse = "—" if p["rmse"] is None else f"{p['rmse']:.4f}"
        head = "—" if p["heading_deg"] is None else f"{p['heading_deg']:.3f}"
        lines.append(f"{label:<10} {rmse:>9} {head:>11} {100 * p['success_rate']:>7.0f}% "
                     f"{p['delay_margin_min']:>14.2f}")
    lines.append(f"non-dominated: {', '.join(record['pareto'])}")
    return "\n".join(lines)


@run_guard.cli_main("train/tune_pareto.py")
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    if "OMP_NUM_THREADS" not in os.environ:  # torch is imported: setting the variable now would change nothing
        torch.set_num_threads(1)  # one thread, as train/tune_gains.py (docs/benchmarks.md, "Gain tuning")
    try:
        record = pareto(a)
    except (ValueError, FileExistsError, OSError) as e:
        parser.error(str(e))
    print(summary(record))
    print(json.dumps(record["paths"], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
