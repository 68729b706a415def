"""Benchmark the NMPC solver candidates on a warm-started closed-loop sequence.

Usage:  python bench/mpc_solve.py [--quick] [--intervals N] [--solvers NAME,…] [--no-codegen | --codegen-only]
(NAME from CANDIDATES: sqpmethod-gn, sqpmethod-exact, fatrop-gn, fatrop-exact, ipopt-exact)

Sequence (large_quad reference model): start 0.4 m off a hover point and hover there, then track a circle of
radius 1.5 m, period 3 s (3.1 m/s, 6.6 m/s² centripetal). The reference state and feed-forward
thrusts come from a differential-flatness approximation; the plant is the same rigid-body model with a 10 %
heavier mass and 20 % more drag (so the MPC always has work to do), integrated with 5 RK4 steps per control
interval. Each solve is warm-started with the previous, shifted solution. Times are per `solve()` call
(Python overhead included), on one thread: wall clock, and thread CPU time ("cpu", robust to a busy machine).
Robustness: 20 recoveries from random states (offsets up to 2 m, 2 m/s, 60° tilt, any
yaw, 3 rad/s) to a hover reference, 1 s each; "recov ok" is the share of those solves that converged.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from classical.mpc import NX as NX_
from classical.mpc import MPCConfig, MPCSolver, preset_solver_kwargs, rk4_function
from diffquad.core.constants import GRAVITY

LARGE_QUAD = preset_solver_kwargs("large_quad")  # the paper's Table I, from diffquad.core.params


# name → (MPCConfig.solver, MPCConfig.hessian)
CANDIDATES = {
    "sqpmethod-gn": ("sqpmethod", "gauss-newton"),
    "sqpmethod-exact": ("sqpmethod", "exact"),
    "fatrop-gn": ("fatrop", "gauss-newton"),  # uncompiled fatrop / ipopt always use the exact Hessian
    "fatrop-exact": ("fatrop", "exact"),
    "ipopt-exact": ("ipopt", "exact"),
}


def _rot_to_quat(R: np.ndarray) -> np.ndarray:
    w = 0.5 * np.sqrt(max(1.0 + np.trace(R), 1e-12))
    return np.array(
        [w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)]
    )


def flat_reference(t: float, hover_until: float, m: float, kd: float, radius=1.5, period=3.0):
    """(x_ref [13], u_ref [4]) at time t: hover at (r, 0, 1) until `hover_until`, then a circle (yaw 0)."""
    s = max(t - hover_until, 0.0)
    om = 2 * np.pi / period if t > hover_until else 0.0
    c, sn = np.cos(om * s), np.sin(om * s)
    p = np.array([radius * c, radius * sn, 1.0])
    v = radius * om * np.array([-sn, c, 0.0])
    a = -radius * om**2 * np.array([c, sn, 0.0])
    j = radius * om**3 * np.array([sn, -c, 0.0])
    f = m * (a + np.array([0, 0, GRAVITY])) + kd * v
    fn = np.linalg.norm(f)
    zb = f / fn
    yb = np.cross(zb, [1.0, 0.0, 0.0])
    yb /= np.linalg.norm(yb)
    xb = np.cross(yb, zb)
    R = np.column_stack([xb, yb, zb])
    h = m / fn * (j - zb.dot(j) * zb)
    w = np.array([-h.dot(yb), h.dot(xb), 0.0])
    return np.concatenate([p, v, _rot_to_quat(R), w]), np.full(4, fn / 4)


def _quat_from_axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def run_sequence(cfg: MPCConfig, n_hover: int, n_circle: int, n_recover: int, seed: int = 0) -> dict:
    """Tracking sequence (timed) + `n_recover` recoveries from random states to a hover reference (1 s each)."""
    t_build = time.perf_counter()
    mpc = MPCSolver(cfg)
    t_build = time.perf_counter() - t_build
    prm = MPCSolver.pack_params(**LARGE_QUAD)
    plant_prm = prm.copy()
    plant_prm[0] *= 1.1
    plant_prm[8:11] *= 1.2
    plant = (rk4_function(5), plant_prm)
    wall, cpu, iters, ok, err = _track(mpc, cfg, prm, plant, n_hover, n_circle)
    rec_ok, rec_final = _recoveries(mpc, cfg, prm, plant, n_recover, seed)
    wall_ms, cpu_ms = 1e3 * np.array(wall[1:]), 1e3 * np.array(cpu[1:])  # skip the first (cold) solve
    return {
        "codegen": mpc.library_path is not None,
        "median": np.median(wall_ms),
        "p95": np.percentile(wall_ms, 95),
        "cpu_median": np.median(cpu_ms),
        "cpu_p95": np.percentile(cpu_ms, 95),
        "iters": np.median(iters[1:]),
        "success": np.mean(ok),
        "rmse": float(np.sqrt(np.mean(np.square(err)))),
        "rec_success": np.mean(rec_ok) if rec_ok else float("nan"),
        "rec_final": np.median(rec_final) if rec_final else float("nan"),
        "build": t_build,
    }


def _track(mpc: MPCSolver, cfg: MPCConfig, prm, plant, n_hover: int, n_circle: int) -> tuple[list, ...]:
    """The timed sequence: `n_hover` intervals of hover from a 0.4-m offset, then `n_circle` of the circle.
    `plant` is (RK4 function, the plant's parameters). Returns per solve: wall time (s), thread CPU time (s),
    iterations, success, and the position error (m) of each circle interval."""
    N, dt = cfg.intervals, cfg.horizon / cfg.intervals
    step, plant_prm = plant
    m, kd = LARGE_QUAD["mass"], LARGE_QUAD["drag"][0]
    t_hover = n_hover * dt
    x = flat_reference(0.0, t_hover, m, kd)[0]
    x[0:3] += np.array([0.3, -0.2, 0.2])
    warm, wall, cpu, iters, ok, err = None, [], [], [], [], []
    for i in range(n_hover + n_circle):
        t = i * dt
        refs = [flat_reference(t + k * dt, t_hover, m, kd) for k in range(N + 1)]
        x_ref = np.array([r[0] for r in refs])
        u_ref = np.array([r[1] for r in refs[:N]])
        c0 = time.thread_time()
        res = mpc.solve(x, x_ref, u_ref, prm, warm)
        cpu.append(time.thread_time() - c0)
        warm = res.warm
        wall.append(res.solve_time_s)
        iters.append(res.iterations)
        ok.append(res.success)
        if i >= n_hover:
            err.append(np.linalg.norm(x[0:3] - x_ref[0, 0:3]))
        x = np.asarray(step(x, res.u0, plant_prm, dt)).reshape(-1)
    return wall, cpu, iters, ok, err


def _recoveries(mpc: MPCSolver, cfg: MPCConfig, prm, plant, n_recover: int, seed: int) -> tuple[list, list]:
    """`n_recover` flights of 1 s to a hover reference from random states (offset up to 2 m, velocity up to
    2 m/s, tilt up to 60°, any yaw, rates up to 3 rad/s). Returns every solve's success and each flight's
    final distance (m) from the hover point."""
    N, dt = cfg.intervals, cfg.horizon / cfg.intervals
    step, plant_prm = plant
    rng = np.random.default_rng(seed)
    hover = np.zeros(NX_)
    hover[6] = 1.0
    x_ref = np.tile(hover, (N + 1, 1))
    u_ref = np.full((N, 4), LARGE_QUAD["mass"] * GRAVITY / 4)
    rec_ok, rec_final = [], []
    for _ in range(n_recover):
        x = hover.copy()
        x[0:3] = rng.uniform(-2, 2, 3)
        x[3:6] = rng.uniform(-2, 2, 3)
        tilt = _quat_from_axis_angle(np.array([*rng.normal(size=2), 0.0]), rng.uniform(0, np.pi / 3))
        yaw = _quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), rng.uniform(-np.pi, np.pi))
        w0, v0, w1, v1 = yaw[0], yaw[1:], tilt[0], tilt[1:]
        x[6:10] = np.concatenate([[w0 * w1 - v0 @ v1], w0 * v1 + w1 * v0 + np.cross(v0, v1)])
        x[10:13] = rng.uniform(-3, 3, 3)
        warm = None
        for _ in range(round(1.0 / dt)):
            res = mpc.solve(x, x_ref, u_ref, prm, warm)
            warm = res.warm
            rec_ok.append(res.success)
            x = np.asarray(step(x, res.u0, plant_prm, dt)).reshape(-1)
        rec_final.append(np.linalg.norm(x[0:3]))
    return rec_ok, rec_final


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter sequences")
    ap.add_argument("--intervals", type=int, default=10)
    ap.add_argument("--horizon", type=float, default=0.5)
    ap.add_argument("--solvers", default=",".join(CANDIDATES))
    ap.add_argument("--no-codegen", action="store_true", help="only the uncompiled solvers")
    ap.add_argument("--codegen-only", action="store_true", help="only the compiled solvers")
    args = ap.parse_args(argv)
    n_hover, n_circle, n_rec = (20, 60, 5) if args.quick else (40, 200, 20)
    codegens = (False,) if args.no_codegen else (True,) if args.codegen_only else (False, True)
    print(
        f"N={args.intervals}, horizon={args.horizon} s; timed: {n_hover} hover + {n_circle} circle solves, "
        f"warm-started (first cold solve excluded); robustness: {n_rec} random recoveries × 1 s"
    )
    hdr = (
        f"{'solver':<16} {'codegen':<7} {'median ms':>9} {'p95 ms':>7} {'cpu med':>7} {'cpu p95':>7} "
        f"{'iters':>5} {'success':>7} {'rmse m':>6} {'recov ok':>8} {'recov err m':>11} {'build s':>7}"
    )
    print(hdr)
    print("-" * len(hdr))
    for name in args.solvers.split(","):
        for cg in codegens:
            solver, hessian = CANDIDATES[name]
            cfg = MPCConfig(
                horizon=args.horizon, intervals=args.intervals, solver=solver, hessian=hessian, codegen=cg
            )
            r = run_sequence(cfg, n_hover, n_circle, n_rec)
            print(
                f"{name:<16} {r['codegen']!s:<7} {r['median']:9.2f} {r['p95']:7.2f} {r['cpu_median']:7.2f} "
                f"{r['cpu_p95']:7.2f} {r['iters']:5.1f} {100 * r['success']:6.1f}% {r['rmse']:6.3f} "
                f"{100 * r['rec_success']:7.1f}% {r['rec_final']:11.3f} {r['build']:7.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
