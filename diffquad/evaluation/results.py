"""Result files of the evaluation harness: summary.json, when2fail.json, delay_margin.json, per-trial CSVs, and
the printed tables.

Every file is written atomically (to a temporary file in the same folder, then `os.replace`), so a reader sees
a whole file or none. JSON holds plain numbers; NaN/inf become null. Timings are not written, so the same
seed gives byte-identical files. Schemas (docs/eval.md, "Output files"; extra keys may be added, these never change):

summary.json      {"experiment", "trajectory", "intensity", "num_trials", "seed",
                   "controllers": {NAME: {"pos_rmse_mean", "pos_rmse_std", "heading_err_mean_deg",
                                          "heading_err_std_deg", "success_rate", "n_trials", "n_failed"}}}
when2fail.json    {"experiment", "intensities": [...], ("partial": true where the sweep was interrupted)
                   "controllers": {NAME: [{"intensity", "success_rate", "pos_rmse_mean",
                                           "heading_err_mean_deg"}, ...]}}
delay_margin.json {"e_th", "max_tilt", "controllers": {NAME: {"margins": {TRAJECTORY: seconds}, "mean", "min",
                                            "max_tilt_at_margin_deg": {TRAJECTORY: deg}}}}
trials.csv        controller, trial, pos_rmse, heading_err_deg, max_err, failed, diverged, <scenario values>
                  (when2fail_trials.csv has an intensity column first; delay_margin.csv has one row per
                  controller × trajectory × delay: controller, trajectory, delay, max_err, failed,
                  max_tilt_deg)
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from diffquad.evaluation.metrics import SUMMARY_KEYS, delay_failed

TRIAL_COLUMNS = ("controller", "trial", "pos_rmse", "heading_err_deg", "max_err", "failed", "diverged")


# ---------------------------------------------------------------------- atomic writers
def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` whole or not at all (temp file in the same folder, fsync, os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; give the file the usual permissions
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def jsonable(x: Any) -> Any:
    """Plain JSON data: tensors → lists/numbers, NaN/inf → None, tuples → lists, dict keys → str."""
    if isinstance(x, Tensor):
        x = x.detach().cpu().tolist()
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, bool) or x is None or isinstance(x, str):
        return x
    if isinstance(x, int):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if hasattr(x, "item"):  # numpy scalars
        return jsonable(x.item())
    return str(x)


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    text = json.dumps(jsonable(obj), indent=2, allow_nan=False) + "\n"
    return atomic_write_text(path, text)


def write_csv(path: str | os.PathLike, header: list[str], rows: list[list[Any]]) -> Path:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow([_cell(v) for v in r])
    return atomic_write_text(path, buf.getvalue())


def _cell(v: Any) -> Any:
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v) if math.isinf(v) else f"{v:.10g}"
    return v


# ---------------------------------------------------------------------- summary (normal mode)
def controller_summary(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: summary[k] for k in SUMMARY_KEYS}


def summary_dict(result) -> dict[str, Any]:
    """summary.json content of an `EvalResult`."""
    tr = result.trials
    return {
        "experiment": tr.experiment,
        "trajectory": tr.trajectory_name,
        "intensity": tr.intensity,
        "num_trials": tr.num_trials,
        "seed": tr.seed,
        "vehicle": tr.vehicle,
        "dt": tr.dt,
        "duration": tr.duration,
        "scenario_options": tr.scenario_options,
        "controllers": {n: controller_summary(r.summary) for n, r in result.controllers.items()},
    }


def scenario_columns(values: dict[str, Tensor]) -> tuple[list[str], list[list[float]]]:
    """Flatten per-trial scenario values ([B] or [B,k]) to CSV columns: name, or name_0 … name_{k-1}."""
    names, cols = [], []
    for key, v in values.items():
        v = torch.as_tensor(v).detach().cpu()
        if v.dim() == 1:
            names.append(key)
            cols.append(v.to(torch.float64).tolist() if v.is_floating_point() else v.tolist())
        else:
            flat = v.reshape(v.shape[0], -1)
            for i in range(flat.shape[1]):
                names.append(f"{key}_{i}")
                c = flat[:, i]
                cols.append(c.to(torch.float64).tolist() if c.is_floating_point() else c.tolist())
    B = len(cols[0]) if cols else 0
    return names, [[c[b] for c in cols] for b in range(B)]


def trial_rows(result, prefix: list[Any] | None = None) -> tuple[list[str], list[list[Any]]]:
    """Header and rows (one per controller × trial) of an `EvalResult`."""
    names, scen = scenario_columns(result.scenario_values())
    stat_keys = sorted({k for r in result.controllers.values() for k in getattr(r, "stats", {})})
    rows = []
    for n, r in result.controllers.items():
        stats = getattr(r, "stats", {})
        # whole columns to Python at once (one element at a time costs ≈ 25 µs a cell: 0.5 s for 4 × 1000 trials)
        rmse, head, emax = (x.to(torch.float64).tolist() for x in (r.pos_rmse, r.heading_err_deg, r.max_err))
        fail, div = (x.to(torch.bool).tolist() for x in (r.failed, r.diverged))
        cols = {k: stats[k].to(torch.float64).tolist() for k in stat_keys if k in stats}
        for b in range(r.pos_rmse.shape[0]):
            extra = [cols[k][b] if k in cols else "" for k in stat_keys]
            rows.append([*(prefix or []), n, b, rmse[b], head[b], emax[b], fail[b], div[b],
                         *(scen[b] if scen else []), *extra])
    return list(TRIAL_COLUMNS) + names + stat_keys, rows


def write_summary(out_dir: str | os.PathLike, result, extra: dict[str, Any] | None = None) -> list[Path]:
    """summary.json and trials.csv of an `EvalResult` into `out_dir`; `extra` (e.g. the resolved setting,
    `diffquad.evaluation.resolve.RunConfig.record()`) is added to summary.json."""
    out = Path(out_dir)
    header, rows = trial_rows(result)
    return [write_json(out / "summary.json", {**summary_dict(result), **(extra or {})}),
            write_csv(out / "trials.csv", header, rows)]


#: `write_trials_npz` arrays of each recording (see `closed_loop.Recording`)
NPZ_FIELDS = ("t", "pos", "vel", "quat", "omega", "rotor", "pos_des", "yaw", "yaw_des", "command", "wind", "diverged")


def write_trials_npz(out_dir: str | os.PathLike, recordings: dict[str, Any]) -> Path:
    """trials.npz (compressed): for every recording name (controller, or controller/trajectory in the delay
    margin) the arrays `NAME/FIELD` of `NPZ_FIELDS`, time first ([T+1, B, ...]; command and wind [T, B, ...]),
    float32 / bool. Written atomically."""
    import numpy as np

    arrays = {}
    for name, rec in recordings.items():
        for f in NPZ_FIELDS:
            x = getattr(rec, f).detach().cpu()
            arrays[f"{name}/{f}"] = x.numpy() if x.dtype == torch.bool else x.to(torch.float32).numpy()
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return atomic_write_bytes(Path(out_dir) / "trials.npz", buf.getvalue())


# ---------------------------------------------------------------------- when2fail
def when2fail_dict(res) -> dict[str, Any]:
    extra = {"stop_rule": res.stop_rule, "fresh_draws": res.fresh_draws} if res.fresh_draws or \
        res.stop_rule != "below" else {}
    if getattr(res, "interrupted", False):  # the sweep was cut short: `intensities` are the finished ones
        extra["partial"] = True
    return {**extra,
        "experiment": res.experiment,
        "trajectory": res.trajectory,
        "num_trials": res.num_trials,
        "seed": res.seed,
        "fail_threshold": res.fail_threshold,
        "scenario_options": res.scenario_options,
        "intensities": list(res.intensities),
        "controllers": res.curves,
    }


def write_when2fail(out_dir: str | os.PathLike, res, extra: dict[str, Any] | None = None) -> list[Path]:
    """when2fail.json (+ `extra`) and when2fail_trials.csv (every trial of every tested intensity)."""
    out = Path(out_dir)
    header, rows = None, []
    for x, run in zip(res.intensities, res.runs):
        h, r = trial_rows(run, prefix=[x])
        header = header or ["intensity", *h]  # the scenario's columns are the same at every intensity
        rows += r
    paths = [write_json(out / "when2fail.json", {**when2fail_dict(res), **(extra or {})})]
    if header is not None:
        paths.append(write_csv(out / "when2fail_trials.csv", header, rows))
    return paths


# ---------------------------------------------------------------------- delay margin
def delay_margin_dict(res) -> dict[str, Any]:
    ctrls = {}
    for n in res.margins:
        ctrls[n] = {"margins": dict(res.margins[n]), "mean": res.mean[n], "min": res.min[n],
                    "first_failing_delay": {t: (None if k is None else res.delays[k])
                                            for t, k in res.first_fail[n].items()}}
        if res.max_tilt_deg.get(n):
            ctrls[n]["max_tilt_at_margin_deg"] = {t: _round(res.tilt_at_margin(n, t)) for t in res.trajectories}
    return {
        "e_th": res.e_th,
        "max_tilt": res.max_tilt,
        "max_delay": res.max_delay,
        "delay_step": res.delays[1] - res.delays[0] if len(res.delays) > 1 else None,
        "trajectories": list(res.trajectories),
        "hover_offset": res.hover_offset,
        "seed": res.seed,
        "controllers": ctrls,
    }


def write_delay_margin(out_dir: str | os.PathLike, res, extra: dict[str, Any] | None = None) -> list[Path]:
    """delay_margin.json (+ `extra`) and delay_margin.csv (max error of every controller × trajectory ×
    delay)."""
    out = Path(out_dir)
    rows = []
    for n, per_traj in res.max_err.items():
        for t, errs in per_traj.items():
            tilts = res.max_tilt_deg.get(n, {}).get(t) or [None] * len(errs)
            for d, e, tilt in zip(res.delays, errs, tilts):
                rows.append([n, t, d, e, delay_failed(e, res.e_th, tilt, res.max_tilt), tilt])
    return [write_json(out / "delay_margin.json", {**delay_margin_dict(res), **(extra or {})}),
            write_csv(out / "delay_margin.csv", ["controller", "trajectory", "delay", "max_err", "failed",
                                                 "max_tilt_deg"], rows)]


def _round(x: float | None) -> float | None:
    """A tilt (deg) for the files: 0.1° resolution; None and inf as they are."""
    return x if x is None or not math.isfinite(x) else round(x, 1)


# ---------------------------------------------------------------------- printed tables
def _pm(mean, std, fmt: str) -> str:
    if mean is None:
        return "—"
    return f"{mean:{fmt}} ± {std:{fmt}}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    sep = "  ".join("-" * w for w in widths)
    return "\n".join([line(header), sep, *(line(r) for r in rows)])


def format_summary(result) -> str:
    """The paper's table: mean ± std position RMSE (m), heading error (deg), success rate per controller."""
    tr = result.trials
    rows = []
    for n, r in result.controllers.items():
        s = r.summary
        rows.append([n, _pm(s["pos_rmse_mean"], s["pos_rmse_std"], ".3f"),
                     _pm(s["heading_err_mean_deg"], s["heading_err_std_deg"], ".3f"),
                     f"{100 * s['success_rate']:.0f}% ({s['n_trials'] - s['n_failed']}/{s['n_trials']})"])
    title = (f"experiment {tr.experiment}, trajectory {tr.trajectory_name}, {tr.num_trials} trials, seed {tr.seed}"
             + ("" if tr.intensity is None else f", intensity {tr.intensity:g}"))
    return title + "\n" + _table(["controller", "position RMSE [m]", "heading error [deg]", "success rate"], rows)


def format_when2fail(res) -> str:
    rows = []
    for n, pts in res.curves.items():
        for p in pts:
            rows.append([n, f"{p['intensity']:g}", f"{100 * p['success_rate']:.0f}%",
                         "—" if p["pos_rmse_mean"] is None else f"{p['pos_rmse_mean']:.3f}",
                         "—" if p["heading_err_mean_deg"] is None else f"{p['heading_err_mean_deg']:.3f}"])
    title = f"when2fail {res.experiment}, trajectory {res.trajectory}, {res.num_trials} trials per intensity"
    return title + "\n" + _table(["controller", "intensity", "success", "pos RMSE [m]", "heading [deg]"], rows)


def format_delay_margin(res) -> str:
    header = ["controller", *res.trajectories, "mean", "min"]
    rows = [[n, *(f"{res.margins[n][t]:.2f}" for t in res.trajectories), f"{res.mean[n]:.3f}", f"{res.min[n]:.2f}"]
            for n in res.margins]
    tilt_rule = "" if res.max_tilt is None else f", tilt ≤ {res.max_tilt:g}°"
    text = (f"delay margin [s] (e_th = {res.e_th:g} m{tilt_rule}, max delay {res.max_delay:g} s)\n"
            + _table(header, rows))
    if not res.max_tilt_deg:
        return text
    tilt = [[n, *("—" if (x := res.tilt_at_margin(n, t)) is None else f"{x:.0f}" for t in res.trajectories)]
            for n in res.margins]
    return (text + "\nlargest tilt of the flight at the margin [deg] (0 upright, 180 upside down: a flight can "
            "tumble and keep its position error below e_th)\n" + _table(["controller", *res.trajectories], tilt))
