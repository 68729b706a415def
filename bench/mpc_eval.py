"""Closed-loop cost and accuracy of the `mpc` and `l1mpc` controllers.

Usage:  python bench/mpc_eval.py [--trials 100] [--duration 5] [--workers 2] [--controllers mpc,l1mpc]
                                 [--seed 0] [--no-trajectory] [--solve-rate 50]

Trials: `make_trajectory("random", trials, generator=torch.Generator().manual_seed(seed), max_accel=25.0,
max_rate=10.0)`, the nominal `large_quad` as both the true vehicle and the reference model, no disturbance,
100 Hz control, from hover at the origin; every controller flies the same batch (one `fly`, B = trials envs).
Each controller is run serially and, with ``--workers N`` (N > 1), again with N worker processes. Reported:
wall time of the whole batch (controller construction, i.e. loading the cached solver, and worker start-up
excluded; printed separately), median / 95th percentile of the per-solve time inside the closed loop (from
`solver_stats()`: `MPCSolver.solve` wall time incl. its Python overhead), solves and failed solves, mean NLP
iterations, and the mean / std position RMSE over the successful trials (`diffquad.evaluation.metrics.summarize`).
The paper reports RMSE 0.040 m (mpc) and 0.035 m (l1mpc) on its random trajectories.
With fewer trials the wall time for 100 is extrapolated linearly (the cost is per env and solve).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

from diffquad.control.registry import make_controller
from diffquad.evaluation import metrics
from diffquad.core.params import QuadParams
from diffquad.core.sim import QuadSim
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import make_trajectory


def run(name: str, trials: int, duration: float, workers: int, seed: int, use_traj: bool, rate: float) -> dict:
    traj = make_trajectory("random", trials, generator=torch.Generator().manual_seed(seed), max_accel=25.0,
                           max_rate=10.0, duration=duration)
    params = QuadParams.large_quad(trials)
    sim = QuadSim(params, 0.01)
    sim.reset()
    t0 = time.perf_counter()
    ctrl = make_controller(name, dt=0.01, workers=workers, solve_rate_hz=rate)
    setup = time.perf_counter() - t0
    try:
        if use_traj:
            ctrl.set_trajectory(traj)
        t0 = time.perf_counter()
        ctrl.reset(params)  # starts the workers (fly resets again: cheap)
        setup += time.perf_counter() - t0
        t0 = time.perf_counter()
        rec = fly(sim, ctrl, traj, params, duration)
        wall = time.perf_counter() - t0
        st, ss = ctrl.trial_stats(), ctrl.solver_stats()
    finally:
        ctrl.close()
    rmse = metrics.position_rmse(rec.pos, rec.pos_des)
    head = metrics.heading_error_deg(rec.yaw, rec.yaw_des)
    fail = metrics.failed(rec.pos, rec.pos_des, (~rec.diverged)[None].expand(rec.pos.shape[0], -1))
    summ = metrics.summarize(rmse, head, fail)
    times = ss["solve_times_s"] * 1e3
    return {
        "controller": name, "workers": workers, "trials": trials, "setup_s": setup, "wall_s": wall,
        "wall_100_s": wall * 100 / trials, "median_ms": float(np.median(times)),
        "p95_ms": float(np.percentile(times, 95)), "solves": int(st["mpc_solves"].sum()),
        "failures": int(st["mpc_failures"].sum()), "iters": float(np.nanmean(ss["mean_iterations"].numpy())),
        "rmse_mean": summ["pos_rmse_mean"], "rmse_std": summ["pos_rmse_std"], "n_failed": summ["n_failed"],
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--workers", type=int, default=1, help="also run with this many worker processes (> 1)")
    ap.add_argument("--controllers", default="mpc,l1mpc")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--solve-rate", type=float, default=50.0, help="MPC re-solves per second")
    ap.add_argument("--no-trajectory", action="store_true",
                    help="do not give the controller the trajectory (extrapolate ref over the horizon)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for name in a.controllers.split(","):
        for w in sorted({1, a.workers}):
            r = run(name, a.trials, a.duration, w, a.seed, not a.no_trajectory, a.solve_rate)
            rows.append(r)
            print(f"  {name} workers={w}: {r['wall_s']:.1f} s", flush=True)
    hdr = (f"{'controller':<10} {'workers':>7} {'trials':>6} {'setup s':>8} {'wall s':>8} {'wall/100 s':>10} "
           f"{'median ms':>9} {'p95 ms':>7} {'solves':>7} {'fails':>6} {'iters':>6} {'RMSE m':>16} {'failed':>6}")
    print(f"\nrandom trajectories, {a.duration:g} s, large_quad, no disturbance, "
          f"{'trajectory given' if not a.no_trajectory else 'Taylor extrapolation'}, solve {a.solve_rate:g} Hz, "
          f"{os.cpu_count()} CPUs")
    print(hdr)
    for r in rows:
        rm = "n/a" if r["rmse_mean"] is None else f"{r['rmse_mean']:.4f} ± {r['rmse_std']:.4f}"
        print(f"{r['controller']:<10} {r['workers']:>7} {r['trials']:>6} {r['setup_s']:>8.1f} {r['wall_s']:>8.1f} "
              f"{r['wall_100_s']:>10.1f} {r['median_ms']:>9.2f} {r['p95_ms']:>7.2f} {r['solves']:>7} "
              f"{r['failures']:>6} {r['iters']:>6.2f} {rm:>16} {r['n_failed']:>6}")
    print("paper: mpc 0.040 m, l1mpc 0.035 m")


if __name__ == "__main__":
    main()
