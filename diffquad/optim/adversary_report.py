"""`worst_case.json` and its figure: what `diffquad.optim.adversary.worst_case` found, per controller (schema:
docs/eval.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from diffquad.optim.adversary import SEARCHABLE, TIE_RTOL, WorstCaseResult, num_knots
from diffquad.optim.adversary_params import PROFILE_EXPERIMENTS


def _stats(x: Tensor) -> dict[str, float]:
    return {"mean": float(x.mean()), "max": float(x.max())}


#: the bound of each experiment's search, in words ({I}: the budget)
BOUNDS = {"force": "‖f(t)‖ ≤ {I} N at every instant (world frame)",
          "torque": "‖τ(t)‖ ≤ {I} N m at every instant (body frame)",
          "wind": "‖w(t)‖ ≤ {I} m/s at every instant (world frame, mean and gusts together)",
          "payload": "payload mass ≤ {I} × vehicle mass, attach point within ±{o} arm lengths per body axis",
          "rotoreff": "rotor effectiveness k_i ∈ [1 − {I}, 1] per rotor",
          "uncertainty": "every perturbed reference-model parameter × (1 + δ), |δ| ≤ {I}"}


def worst_case_dict(res: WorstCaseResult) -> dict[str, Any]:
    """The content of `worst_case.json` (schema: docs/eval.md)."""
    unit, frame, _ = SEARCHABLE[res.experiment]
    wc, tr, adv = res.config, res.trials, res.adversary
    out: dict[str, Any] = {
        "experiment": res.experiment, "intensity": wc.intensity,
        "bound": BOUNDS[res.experiment].format(I=f"{wc.intensity:g}", o=f"{getattr(adv, 'offset', 0):g}"),
        "parameters": adv.describe_space(),
        "objective": wc.objective, "knot_dt": res.knot_dt, "num_knots": num_knots(tr.duration, res.knot_dt),
        "iterations": wc.iterations, "restarts": wc.restarts, "lr": wc.lr, "reach": wc.reach,
        "one_sided": wc.one_sided,
        "draws": {"count": wc.draws, "sampler": res.sampler_draws, "uniform": wc.draws - res.sampler_draws},
        "num_trials": tr.num_trials, "seed": tr.seed, "trajectory": tr.trajectory_name, "vehicle": tr.vehicle,
        "duration": tr.duration, "dt": tr.dt, "wall_s": res.wall_s, "controllers": {},
    }
    for n, c in res.controllers.items():
        w, d = c.worst, c.draws
        per_trial_max = d["pos_rmse"].amax(0)
        b = int(w["pos_rmse"].argmax())
        out["controllers"][n] = {
            "method": c.method, "iterations": c.iterations, "env_seconds": c.env_seconds,
            "backward_factor": c.backward_factor,
            "random": {"pos_rmse": _stats(d["pos_rmse"].mean(0)), "max_err": _stats(d["max_err"].mean(0)),
                       "pos_rmse_largest_draw": _stats(per_trial_max), "failure_rate": float(d["failed"].double().mean())},
            "worst_case": {"pos_rmse": _stats(w["pos_rmse"]), "max_err": _stats(w["max_err"]),
                           "failure_rate": float(w["failed"].double().mean())},
            "rmse_ratio": float(w["pos_rmse"].mean() / d["pos_rmse"].mean()),
            "trials_above_largest_draw": float((w["pos_rmse"] >= per_trial_max * (1 - TIE_RTOL)).double().mean()),
            "max_norm": c.max_norm,
            "worst_disturbance": {"trial": b, "pos_rmse": float(w["pos_rmse"][b]), "unit": unit, "frame": frame,
                                  **adv.describe(c.found, b)},
            "per_trial": {"worst_pos_rmse": w["pos_rmse"].tolist(), "worst_max_err": w["max_err"].tolist(),
                          "random_pos_rmse_mean": d["pos_rmse"].mean(0).tolist(),
                          "random_pos_rmse_largest": per_trial_max.tolist()},
        }
    return out


def format_worst_case(res: WorstCaseResult) -> str:
    """A table: per controller method, random mean RMSE, largest draw, worst-case RMSE (mean / max), ratio."""
    d = worst_case_dict(res)
    rows = [["controller", "method", "random RMSE", "largest draw", "worst RMSE", "worst max RMSE", "ratio",
             "≥ largest"]]
    for n, c in d["controllers"].items():
        rows.append([n, c["method"], f"{c['random']['pos_rmse']['mean']:.3f}",
                     f"{c['random']['pos_rmse_largest_draw']['mean']:.3f}", f"{c['worst_case']['pos_rmse']['mean']:.3f}",
                     f"{c['worst_case']['pos_rmse']['max']:.3f}", f"{c['rmse_ratio']:.2f}×",
                     f"{100 * c['trials_above_largest_draw']:.0f} %"])
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(x.ljust(w) for x, w in zip(r, widths)) for r in rows)


def write_worst_case(out_dir, res: WorstCaseResult, extra: dict[str, Any] | None = None) -> list[Path]:
    """`worst_case.json` (with `extra`, e.g. the setting record) and `worst_case_<experiment>.png`."""
    from diffquad.evaluation.results import write_json

    out = Path(out_dir)
    paths = [write_json(out / "worst_case.json", {**worst_case_dict(res), **(extra or {})})]
    paths.append(plot_worst_case(res, out))
    return paths


def _disturbance_panel(a, res: WorstCaseResult, c, b: int) -> None:
    """The worst-case disturbance of trial b: a profile over time with its bound, or the searched values."""
    unit, frame, what = SEARCHABLE[res.experiment]
    adv = res.adversary
    point = c.found.index(torch.tensor([b]))
    if res.experiment in PROFILE_EXPERIMENTS:
        v = adv.applied(point)[0].numpy()
        t = [k * adv.dt for k in range(v.shape[0])]
        for i, ax in enumerate("xyz"):
            a.plot(t, v[:, i], lw=1.2, label=f"{ax}")
        a.plot(t, (v ** 2).sum(-1) ** 0.5, "k", lw=1.3, label="norm")
        a.axhline(res.config.intensity, color="r", ls=":", lw=1.0, label="bound I")
        a.set_title(f"worst-case {what} ({frame} frame)")
        a.set_xlabel("t [s]")
        a.set_ylabel(f"[{unit}]")
        a.legend(loc="best", fontsize=8)
        return
    labels, vals = [], []
    for k, x in point.values.items():
        flat = x[0].detach().double().reshape(-1).tolist()
        labels += [k if len(flat) == 1 else f"{k}[{j}]" for j in range(len(flat))]
        vals += flat
    a.bar(range(len(vals)), vals, color="C3")
    a.axhline(res.config.intensity, color="r", ls=":", lw=1.0, label="bound I")
    if res.experiment == "uncertainty":
        a.axhline(-res.config.intensity, color="r", ls=":", lw=1.0)
    a.set_xticks(range(len(vals)))
    a.set_xticklabels(labels, rotation=60, fontsize=7)
    a.set_title(f"worst-case {what} (searched values)")
    a.legend(loc="best", fontsize=8)


def plot_worst_case(res: WorstCaseResult, out_dir) -> Path:
    """Per controller (one row): tracking of its worst trial (position and reference per axis) and, beside
    it, the worst-case disturbance over time with its bound."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from diffquad.evaluation.results import atomic_write_bytes

    n = len(res.controllers)
    fig, axes = plt.subplots(n, 2, figsize=(12, 3.2 * n), squeeze=False)
    for row, (name, c) in enumerate(res.controllers.items()):
        b = int(c.worst["pos_rmse"].argmax())
        rec = c.recording
        t = rec.t.numpy()
        a = axes[row][0]
        for i, ax in enumerate("xyz"):
            line, = a.plot(t, rec.pos[:, b, i].numpy(), lw=1.2, label=f"{ax}")
            a.plot(t, rec.pos_des[:, b, i].numpy(), "--", color=line.get_color(), lw=1.0)
        a.set_title(f"{name} ({c.method}): trial {b}, worst-case RMSE {float(c.worst['pos_rmse'][b]):.3f} m")
        a.set_xlabel("t [s]")
        a.set_ylabel("position [m] (dashed: reference)")
        a.legend(loc="best", fontsize=8)
        _disturbance_panel(axes[row][1], res, c, b)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return atomic_write_bytes(Path(out_dir) / f"worst_case_{res.experiment}.png", buf.getvalue())


__all__ = ["format_worst_case", "plot_worst_case", "worst_case_dict", "write_worst_case"]
