"""Closed-loop throughput (simulator + sensors + controller + allocation) per controller (markdown table).

Env-steps per second of `diffquad.evaluation.closed_loop.fly` on the paper's vehicle tracking random motion primitives
(no disturbance, float32, eager, default substeps), and the ratio to the open-loop simulator measured in the
same run at the same batch size.

    python bench/closed_loop.py                       # B = 4096, 1 thread, geo geo-a l1geo indi-a
    python bench/closed_loop.py --batch 100 4096 --threads 1 2 --controllers geo indi-a
"""

from __future__ import annotations

import argparse
import platform
import time

import torch

from diffquad.control.registry import make_controller
from diffquad import QuadParams, QuadSim
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import make_trajectory


def open_loop(B: int, steps: int) -> float:
    p = QuadParams.large_quad(batch=B)
    sim = QuadSim(p)
    cmd = p.hover_rotor_speeds() * 1.001
    for _ in range(3):
        sim.step(cmd)
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step(cmd)
    return B * steps / (time.perf_counter() - t0)


def closed_loop(name: str, B: int, duration: float) -> float:
    p = QuadParams.large_quad(batch=B)
    traj = make_trajectory("random", B, generator=torch.Generator().manual_seed(0))
    ctrl = make_controller(name)
    fly(QuadSim(p), ctrl, traj, p, 0.05, record=False)  # warm-up
    sim = QuadSim(p)
    t0 = time.perf_counter()
    fly(sim, ctrl, traj, p, duration, record=False)
    return B * round(duration / sim.dt) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, nargs="+", default=[4096])
    ap.add_argument("--threads", type=int, nargs="+", default=[1])
    ap.add_argument("--controllers", nargs="+", default=["geo", "geo-a", "l1geo", "indi-a"])
    ap.add_argument("--duration", type=float, default=1.0, help="seconds of flight timed per configuration")
    args = ap.parse_args()
    print(f"# closed-loop throughput — {platform.machine()}, torch {torch.__version__}, cpu, float32, eager\n")
    print("| threads | B | controller | closed-loop env-steps/s | open-loop sim env-steps/s | ratio |")
    print("|---:|---:|---|---:|---:|---:|")
    for n in args.threads:
        torch.set_num_threads(n)
        for B in args.batch:
            ol = open_loop(B, max(5, int(round(args.duration / 0.01))))
            for name in args.controllers:
                cl = closed_loop(name, B, args.duration)
                print(f"| {n} | {B} | {name} | {cl:.3g} | {ol:.3g} | {cl / ol:.2f} |", flush=True)


if __name__ == "__main__":
    main()
