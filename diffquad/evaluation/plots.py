"""Plots of evaluation results (PNG files next to the result files).

Headless by construction: figures are `matplotlib.figure.Figure` objects rendered by the Agg canvas (no pyplot,
no `show()`, no global backend switch, no LaTeX). Files are written atomically.

* `plot_rollout(result, out_dir)` — one rollout (trial 0) of every controller: 3-D and top-view tracking,
  position error vs time and the scenario's own panels (wind velocity and mean rotor speed; force / torque
  vector over time; rotor effectiveness bars and rotor speeds; payload location and mass ratio over time;
  a polar chart of reference / true parameter ratios for model uncertainty; commanded vs actual rotor speed
  for latency; rotor speeds otherwise).
* `plot_when2fail(res, out_dir)` — success rate, position RMSE and heading error vs intensity per controller.
* `plot_delay_margin(res, out_dir)` — margins per controller and trajectory, and for each controller the
  tracking / error traces at no delay, at the last stable and at the first unstable delay.
"""

from __future__ import annotations

import io
import os
import re
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure

from diffquad.evaluation.results import atomic_write_bytes
from diffquad.scenarios import INTENSITY, make_scenario


def _save(fig: Figure, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return atomic_write_bytes(path, buf.getvalue())


def _np(x) -> np.ndarray:
    return x.detach().cpu().to(torch.float64).numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


# ====================================================================== rollout
def plot_rollout(result, out_dir: str | os.PathLike, trial: int = 0) -> list[Path]:
    """`rollout_<experiment>.png` for trial `trial` of every controller of an `EvalResult` (recordings kept)."""
    tr = result.trials
    recs = {n: r.recording for n, r in result.controllers.items()}
    if any(r is None for r in recs.values()):
        raise ValueError("plot_rollout needs the recordings (evaluate(..., keep_recordings=True))")
    if not 0 <= trial < tr.num_trials:
        raise ValueError(f"trial must be in [0, {tr.num_trials}), got {trial}")
    fig = Figure(figsize=(13, 12), layout="constrained")
    gs = fig.add_gridspec(3, 2, height_ratios=(1.3, 0.8, 0.9))
    ax3 = fig.add_subplot(gs[0, 0], projection="3d")
    axt = fig.add_subplot(gs[0, 1])
    axe = fig.add_subplot(gs[1, :])
    first = next(iter(recs.values()))
    ref = _np(first.pos_des[:, trial])
    ax3.plot(ref[:, 0], ref[:, 1], ref[:, 2], "k--", lw=1.2, label="reference")
    axt.plot(ref[:, 0], ref[:, 1], "k--", lw=1.2, label="reference")
    t = _np(first.t)
    for n, rec in recs.items():
        p = _np(rec.pos[:, trial])
        failed = bool(result.controllers[n].failed[trial])
        lab = n + (" (failed)" if failed else "")
        line, = ax3.plot(p[:, 0], p[:, 1], p[:, 2], lw=1.3, label=lab)
        axt.plot(p[:, 0], p[:, 1], lw=1.3, color=line.get_color(), label=lab)
        err = np.linalg.norm(_np(rec.pos[:, trial]) - _np(rec.pos_des[:, trial]), axis=-1)
        axe.plot(t, err, lw=1.3, color=line.get_color(),
                 label=f"{lab}: RMSE {float(result.controllers[n].pos_rmse[trial]):.3f} m")
    _equal_3d(ax3, np.concatenate([ref] + [_np(r.pos[:, trial]) for r in recs.values()], 0))
    ax3.set(xlabel="x [m]", ylabel="y [m]", zlabel="z [m]", title="tracking (3-D)")
    axt.set(xlabel="x [m]", ylabel="y [m]", title="tracking (top view)")
    axt.set_aspect("equal", adjustable="datalim")
    axt.grid(True, alpha=0.3)
    axt.legend(fontsize=8)
    axe.set(xlabel="t [s]", ylabel="‖x_des − x‖ [m]", title="position error")
    axe.grid(True, alpha=0.3)
    axe.legend(fontsize=8)
    sub = gs[2, :].subgridspec(1, 2)
    _scenario_panels(fig, sub, result, recs, trial)
    title = (f"{tr.experiment} / {tr.trajectory_name} — trial {trial}, seed {tr.seed}, vehicle {tr.vehicle}"
             + ("" if tr.intensity is None else f", intensity {tr.intensity:g}"))
    fig.suptitle(title)
    return [_save(fig, Path(out_dir) / f"rollout_{_safe(tr.experiment)}.png")]


def _equal_3d(ax, pts: np.ndarray, min_span: float = 1.0) -> None:
    """Same scale on all three axes (each span at least `min_span` m), so small altitude errors are not blown
    up into large-looking excursions."""
    pts = pts[np.isfinite(pts).all(-1)]
    if not len(pts):
        return
    lo, hi = pts.min(0), pts.max(0)
    mid, span = (lo + hi) / 2, np.maximum(hi - lo, min_span) * 1.05
    ax.set_xlim(mid[0] - span[0] / 2, mid[0] + span[0] / 2)
    ax.set_ylim(mid[1] - span[1] / 2, mid[1] + span[1] / 2)
    ax.set_zlim(mid[2] - span[2] / 2, mid[2] + span[2] / 2)
    ax.set_box_aspect(tuple(span / span.max()))
    from matplotlib.ticker import MaxNLocator

    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(4))
    ax.tick_params(labelsize=7)


class PanelView:
    """What a scenario's `plot_panels` draws from: the time bases `t` [T+1] and `tc` [T] (command / wind
    instants, s), the recordings `recs` (name → `Recording`, CPU), `first` of them, the `trial` index, the run's
    `trials`, a fresh `disturbances` of them, the control period `dt`, and small drawing helpers."""

    def __init__(self, result, recs, trial: int) -> None:
        self.trials, self.recs, self.trial = result.trials, recs, trial
        self.first = next(iter(recs.values()))
        self.t = _np(self.first.t)
        self.tc = self.t[:-1]
        self.dt = self.trials.dt
        self.disturbances = self.trials.disturbances()

    @staticmethod
    def np(x) -> np.ndarray:
        """A tensor (or array) as a float64 numpy array."""
        return _np(x)

    @staticmethod
    def circle(center, radius):
        """An unfilled grey circle patch (for `ax.add_patch`)."""
        return _circle(center, radius)

    def rotor_np(self) -> dict[str, np.ndarray]:
        """Rotor speeds [T+1, 4] (rad/s) of the trial per controller."""
        return {n: _np(rec.rotor[:, self.trial]) for n, rec in self.recs.items()}

    @staticmethod
    def finish(ax, xlabel: str, ylabel: str, title: str, fontsize: int = 8, ncol: int = 1) -> None:
        """Labels, title, legend and grid of a line panel."""
        ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
        ax.legend(fontsize=fontsize, ncol=ncol)
        ax.grid(True, alpha=0.3)

    def rotor_mean(self, ax, title: str = "mean rotor speed") -> None:
        """The trial's mean rotor speed per controller."""
        for n, x in self.rotor_np().items():
            ax.plot(self.t, x.mean(-1), lw=1.2, label=n)
        self.finish(ax, "t [s]", "ω̄ [rad/s]", title)


def _scenario_panels(fig: Figure, sub, result, recs, trial: int) -> None:
    scenario = make_scenario(result.trials.experiment, **result.trials.scenario_options)
    a = fig.add_subplot(sub[0, 0])
    b = fig.add_subplot(sub[0, 1], projection=scenario.panel_projection)
    scenario.plot_panels(a, b, PanelView(result, recs, trial))


def _circle(center, radius):
    from matplotlib.patches import Circle

    return Circle(tuple(center), radius, fill=False, color="0.4", lw=1)


# ====================================================================== when2fail
def plot_when2fail(res, out_dir: str | os.PathLike) -> list[Path]:
    """`when2fail_<experiment>.png`: success rate, position RMSE and heading error vs intensity."""
    fig = Figure(figsize=(14, 4.2), layout="constrained")
    axs = fig.subplots(1, 3)
    for n, pts in res.curves.items():
        x = [p["intensity"] for p in pts]
        axs[0].plot(x, [100 * p["success_rate"] for p in pts], "o-", label=n)
        for ax, key, std in ((axs[1], "pos_rmse_mean", "pos_rmse_std"),
                             (axs[2], "heading_err_mean_deg", "heading_err_std_deg")):
            m = np.array([np.nan if p[key] is None else p[key] for p in pts], dtype=float)
            s = np.array([np.nan if p.get(std) is None else p[std] for p in pts], dtype=float)
            line, = ax.plot(x, m, "o-", label=n)
            ax.fill_between(x, m - s, m + s, color=line.get_color(), alpha=0.15)
    xl = f"intensity I — {INTENSITY[res.experiment].meaning}" if res.experiment in INTENSITY else "intensity"
    axs[0].axhline(100 * res.fail_threshold, color="k", ls=":", lw=1, label="stop threshold")
    axs[0].set(ylabel="success rate [%]", ylim=(-5, 105), title="success rate")
    axs[1].set(ylabel="position RMSE [m]", title="position RMSE (successful trials)")
    axs[2].set(ylabel="heading error [deg]", title="heading error (successful trials)")
    for ax in axs:
        ax.set_xlabel(xl, fontsize=8)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"when2fail: {res.experiment}, trajectory {res.trajectory}, {res.num_trials} trials per intensity")
    return [_save(fig, Path(out_dir) / f"when2fail_{_safe(res.experiment)}.png")]


# ====================================================================== delay margin
def plot_delay_margin(res, out_dir: str | os.PathLike) -> list[Path]:
    """`delay_margin.png` (margins) and, when recordings were kept, `delay_traces_<controller>.png`."""
    out = Path(out_dir)
    names, trajs = list(res.margins), list(res.trajectories)
    fig = Figure(figsize=(max(7.0, 1.6 * len(trajs) * max(1, len(names)) ** 0.5 + 3), 4.5), layout="constrained")
    ax = fig.subplots()
    width = 0.8 / max(len(names), 1)
    x = np.arange(len(trajs))
    for i, n in enumerate(names):
        bars = ax.bar(x + (i - (len(names) - 1) / 2) * width, [res.margins[n][t] for t in trajs], width,
                      label=f"{n} (mean {res.mean[n]:.3f} s, min {res.min[n]:.2f} s)")
        ax.bar_label(bars, fmt="%.2f", fontsize=7)
    ax.set_xticks(x)
    ax.set_xticklabels(trajs)
    ax.set(ylabel="delay margin [s]", ylim=(0, max(res.max_delay, 0.01) * 1.1),
           title=f"delay margin (e_th = {res.e_th:g} m, step {res.delays[1] - res.delays[0] if len(res.delays) > 1 else 0:g} s, "
                 f"max {res.max_delay:g} s)")
    ax.legend(fontsize=8)
    ax.grid(True, axis="y", alpha=0.3)
    paths = [_save(fig, out / "delay_margin.png")]
    for n in names:
        if res.recordings.get(n):
            paths.append(_delay_traces(res, n, out))
    return paths


def _delay_cases(res, name: str, traj: str) -> list[tuple[int, str]]:
    """(delay index, label) for no delay, the last stable and the first unstable delay (those that exist)."""
    k_fail = res.first_fail[name][traj]
    cases = [(0, "no delay")]
    if k_fail is None:
        last = len(res.delays) - 1
        if last > 0:
            cases.append((last, "max tested (stable)"))
    else:
        if k_fail - 1 > 0:
            cases.append((k_fail - 1, "last stable"))
        if k_fail > 0:
            cases.append((k_fail, "first unstable"))
        elif k_fail == 0:
            cases[0] = (0, "no delay (unstable)")
    return cases


def _delay_traces(res, name: str, out: Path) -> Path:
    trajs = list(res.trajectories)
    fig = Figure(figsize=(3.4 * len(trajs), 6.4), layout="constrained")
    axs = fig.subplots(2, len(trajs), squeeze=False)
    for j, tname in enumerate(trajs):
        rec = res.recordings[name][tname]
        t = _np(rec.t)
        top, bot = axs[0, j], axs[1, j]
        ref = _np(rec.pos_des[:, 0])
        top.plot(ref[:, 0], ref[:, 1], "k--", lw=1.0, label="reference")
        for (k, lab), c in zip(_delay_cases(res, name, tname), ("C0", "C2", "C3")):
            p = _np(rec.pos[:, k])
            e = np.linalg.norm(p - _np(rec.pos_des[:, k]), axis=-1)
            label = f"{lab}: {res.delays[k]:.2f} s"
            top.plot(p[:, 0], p[:, 1], color=c, lw=1.1, label=label)
            bot.plot(t, e, color=c, lw=1.1, label=label)
        bot.axhline(res.e_th, color="k", ls=":", lw=1, label=f"e_th = {res.e_th:g} m")
        top.set(title=f"{tname}: margin {res.margins[name][tname]:.2f} s", xlabel="x [m]", ylabel="y [m]")
        top.set_aspect("equal", adjustable="datalim")
        ylim = max(3 * res.e_th, 1e-3)
        bot.set(xlabel="t [s]", ylabel="‖x_des − x‖ [m]", ylim=(0, ylim))
        for a in (top, bot):
            a.grid(True, alpha=0.3)
            a.legend(fontsize=6)
    fig.suptitle(f"{name}: tracking under control delay")
    return _save(fig, out / f"delay_traces_{_safe(name)}.png")
