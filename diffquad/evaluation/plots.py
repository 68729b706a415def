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
import math
import os
import re
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure

from diffquad.core.disturbance import schedule_active
from diffquad.evaluation.results import atomic_write_bytes

#: the reference/true ratios drawn in the uncertainty polar chart: (label, field, index or None)
RATIO_FIELDS = (("mass", "mass", None), ("Jxx", "inertia", (0, 0)), ("Jyy", "inertia", (1, 1)),
                ("Jzz", "inertia", (2, 2)), ("arm", "arm_length", None), ("k_t", "k_thrust", None),
                ("k_τ", "k_torque", None), ("τ_m", "tau_motor", None), ("ω_max", "omega_max", None),
                ("k_d,x", "drag", (0,)), ("k_d,y", "drag", (1,)), ("k_d,z", "drag", (2,)))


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


def _scenario_panels(fig: Figure, sub, result, recs, trial: int) -> None:
    tr = result.trials
    exp = tr.experiment
    first = next(iter(recs.values()))
    t = _np(first.t)
    tc = t[:-1]  # command / wind instants
    a = fig.add_subplot(sub[0, 0])
    b = fig.add_subplot(sub[0, 1], projection="polar" if exp == "uncertainty" else None)
    d = tr.disturbances()

    def rotor_mean(ax, title="mean rotor speed"):
        for n, rec in recs.items():
            ax.plot(t, _np(rec.rotor[:, trial]).mean(-1), lw=1.2, label=n)
        ax.set(xlabel="t [s]", ylabel="ω̄ [rad/s]", title=title)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)

    if exp == "wind":
        w = _np(first.wind[:, trial])
        for i, c in enumerate("xyz"):
            a.plot(tc, w[:, i], lw=1.1, label=f"v_wind,{c}")
        a.plot(tc, np.linalg.norm(w, axis=-1), "k", lw=1.3, label="‖v_wind‖")
        a.set(xlabel="t [s]", ylabel="[m/s]", title="wind velocity (world)")
        a.legend(fontsize=8)
        a.grid(True, alpha=0.3)
        rotor_mean(b)
    elif exp in ("force", "torque"):
        vec = d.force if exp == "force" else d.torque
        sw = d.force_switch if exp == "force" else d.torque_switch
        tt = torch.as_tensor(t, dtype=vec.dtype, device=vec.device)
        on = schedule_active(sw[trial:trial + 1].expand(len(t), -1), tt)
        v = _np(vec[trial])[None, :] * _np(on)[:, None]
        unit, frame = ("N", "world") if exp == "force" else ("N m", "body")
        for i, c in enumerate("xyz"):
            a.plot(t, v[:, i], lw=1.2, label=f"{exp[0]}_{c}")
        a.plot(t, np.linalg.norm(v, axis=-1), "k", lw=1.3, label="norm")
        a.set(xlabel="t [s]", ylabel=f"[{unit}]", title=f"external {exp} ({frame} frame)")
        a.legend(fontsize=8)
        a.grid(True, alpha=0.3)
        rotor_mean(b)
    elif exp == "rotoreff":
        k = _np(tr.true_params.motor_eff[trial])
        bars = a.bar(np.arange(1, 5), k, color=["C0", "C1", "C2", "C3"])
        a.axhline(1.0, color="k", lw=0.8, ls="--")
        a.bar_label(bars, fmt="%.2f", fontsize=8)
        a.set(xlabel="rotor", ylabel="k_eff", title="rotor effectiveness", xticks=[1, 2, 3, 4])
        styles = ["-", "--", ":", "-."]
        for j, (n, rec) in enumerate(recs.items()):
            r = _np(rec.rotor[:, trial])
            for i in range(4):
                b.plot(t, r[:, i], color=f"C{i}", ls=styles[j % 4], lw=1.0,
                       label=f"{n} rotor {i + 1}" if len(recs) <= 2 else (f"rotor {i + 1}" if j == 0 else None))
        b.set(xlabel="t [s]", ylabel="ω [rad/s]", title="rotor speeds" + ("" if len(recs) <= 2 else
                                                                        " (line style = controller order)"))
        b.legend(fontsize=7, ncol=2)
        b.grid(True, alpha=0.3)
    elif exp == "payload":
        hubs = _np(tr.nominal.rotor_positions()[0])
        for i in range(4):
            a.plot([0, hubs[i, 0]], [0, hubs[i, 1]], "k-", lw=2)
            a.add_patch(_circle(hubs[i, :2], 0.35 * float(tr.nominal.arm_length[0])))
        off = _np(d.payload_offset[trial])
        ratio = float(d.payload_mass[trial] / tr.nominal.mass[0])
        a.plot([off[0]], [off[1]], "o", color="C3", ms=6 + 20 * min(ratio, 1.0),
               label=f"payload at ({off[0]:.3f}, {off[1]:.3f}, {off[2]:.3f}) m")
        a.set(xlabel="x_body [m]", ylabel="y_body [m]", title="payload location (body frame, top view)")
        a.set_aspect("equal", adjustable="datalim")
        a.legend(fontsize=8, loc="lower right")
        a.grid(True, alpha=0.3)
        tt = torch.as_tensor(t, dtype=d.payload_switch.dtype, device=d.payload_switch.device)
        on = _np(schedule_active(d.payload_switch[trial:trial + 1].expand(len(t), -1), tt))
        b.step(t, ratio * on, where="post", color="C3", lw=1.5)
        b.set(xlabel="t [s]", ylabel="m_payload / m", title="payload mass ratio", ylim=(-0.02, max(ratio, 0.05) * 1.2))
        b.grid(True, alpha=0.3)
    elif exp == "uncertainty":
        labels, vals = [], []
        for lab, fld, idx in RATIO_FIELDS:
            true = getattr(tr.true_params, fld)[trial]
            refv = getattr(tr.reference_params, fld)[trial]
            if idx is not None:
                true, refv = true[idx], refv[idx]
            if float(true) != 0:
                labels.append(lab)
                vals.append(float(refv / true))
        ang = np.linspace(0, 2 * math.pi, len(vals), endpoint=False)
        closed = np.r_[ang, ang[:1]]
        b.plot(closed, np.r_[vals, vals[:1]], "C3-o", lw=1.5, ms=3, label="reference / true")
        b.plot(closed, np.ones_like(closed), "k--", lw=1.0, label="true")
        b.set_ylim(0, max(1.2, 1.1 * max(vals)))
        b.set_yticks([0.5, 1.0])
        b.set_xticks(ang)
        b.set_xticklabels(labels, fontsize=8)
        b.set_title("reference model / true parameters", fontsize=10)
        b.legend(fontsize=7, loc="lower left", bbox_to_anchor=(-0.15, -0.15))
        rotor_mean(a)
    elif exp == "latency":
        lat = d.latency_steps
        k = int(lat[trial]) if lat is not None else 0
        for n, rec in recs.items():
            line, = a.plot(tc, _np(rec.command[:, trial, 0]), lw=1.0, ls="--", label=f"{n} commanded")
            a.plot(t, _np(rec.rotor[:, trial, 0]), lw=1.2, color=line.get_color(), label=f"{n} actual")
        a.set(xlabel="t [s]", ylabel="ω₁ [rad/s]", title=f"rotor 1: command vs actual (delay {k * tr.dt:.3f} s)")
        a.legend(fontsize=7)
        a.grid(True, alpha=0.3)
        rotor_mean(b)
    else:  # "no"
        r = {n: _np(rec.rotor[:, trial]) for n, rec in recs.items()}
        for n, x in r.items():
            a.plot(t, x.max(-1) - x.min(-1), lw=1.2, label=n)
        a.set(xlabel="t [s]", ylabel="[rad/s]", title="rotor speed spread (max − min)")
        a.legend(fontsize=8)
        a.grid(True, alpha=0.3)
        rotor_mean(b)


def _circle(center, radius):
    from matplotlib.patches import Circle

    return Circle(tuple(center), radius, fill=False, color="0.4", lw=1)


# ====================================================================== when2fail
def plot_when2fail(res, out_dir: str | os.PathLike) -> list[Path]:
    """`when2fail_<experiment>.png`: success rate, position RMSE and heading error vs intensity."""
    from diffquad.scenarios import INTENSITY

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
