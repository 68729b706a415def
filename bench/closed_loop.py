"""Closed-loop throughput (simulator + sensors + controller + allocation) per controller (markdown table).

Env-steps per second of `diffquad.evaluation.closed_loop.fly` on the paper's vehicle tracking random motion primitives
(no disturbance, float32, eager, default substeps), and the ratio to the open-loop simulator measured in the
same run at the same batch size; the controller's own cost per env-step is 1/closed-loop − 1/open-loop
(controller + sensors + allocation), also as a multiple of the first controller's. Each figure is the fastest
of `--repeats` timings, taken in turns (a shared machine only ever slows a run down).

    python bench/closed_loop.py                       # B = 4096, 1 thread, geo geo-a l1geo indi-a
    python bench/closed_loop.py --batch 100 4096 --threads 1 2 --controllers geo indi-a
    python bench/closed_loop.py --batch 100 4096 --controllers geo xadap [--checkpoint runs/…/xadap.pt]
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


def closed_loop(name: str, B: int, duration: float, checkpoint: str | None = None) -> float:
    p = QuadParams.large_quad(batch=B)
    traj = make_trajectory("random", B, generator=torch.Generator().manual_seed(0))
    ctrl = make_controller(name, checkpoint=checkpoint) if checkpoint else make_controller(name)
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
    ap.add_argument("--checkpoint", default=None, help="xadap checkpoint to time (default: the shipped one)")
    ap.add_argument("--repeats", type=int, default=3, help="timings per configuration; the fastest is kept")
    args = ap.parse_args()
    print(f"# closed-loop throughput — {platform.machine()}, torch {torch.__version__}, cpu, float32, eager\n")
    first = args.controllers[0]
    print("| threads | B | controller | closed-loop env-steps/s | open-loop sim env-steps/s | ratio "
          f"| controller µs per env-step | × {first} |")
    print("|---:|---:|---|---:|---:|---:|---:|---:|")
    for n in args.threads:
        torch.set_num_threads(n)
        for B in args.batch:
            # the repeats are interleaved (open loop, each controller, again ...): a load that comes and goes
            # slows every configuration alike instead of the one that happened to run then
            best = {}
            for _ in range(args.repeats):
                best["open"] = max(best.get("open", 0.0), open_loop(B, max(5, int(round(args.duration / 0.01)))))
                for name in args.controllers:
                    cl = closed_loop(name, B, args.duration, args.checkpoint if name == "xadap" else None)
                    best[name] = max(best.get(name, 0.0), cl)
            ol, base = best["open"], None
            for name in args.controllers:
                cl = best[name]
                cost = 1e6 * (1.0 / cl - 1.0 / ol)  # controller + sensors + allocation, per env-step
                base = cost if base is None else base
                print(f"| {n} | {B} | {name} | {cl:.3g} | {ol:.3g} | {cl / ol:.2f} | {cost:.2f} | {cost / base:.2f} |",
                      flush=True)


if __name__ == "__main__":
    main()
