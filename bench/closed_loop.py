"""Closed-loop throughput (simulator + sensors + controller + allocation) per controller (markdown table).

Env-steps per second of `diffquad.evaluation.closed_loop.fly` on the paper's vehicle tracking random motion primitives
(no disturbance, float32, eager, default substeps), and the ratio to the open-loop simulator measured in the
same run at the same batch size; the controller's own cost per env-step is 1/closed-loop − 1/open-loop
(controller + sensors + allocation), also as a multiple of the first controller's. Each figure is the fastest
of `--repeats` timings, taken in turns (a shared machine only ever slows a run down).

    python bench/closed_loop.py                       # B = 4096, 1 thread, geo geo-a l1geo indi-a
    python bench/closed_loop.py --batch 100 4096 --threads 1 2 --controllers geo indi-a
    python bench/closed_loop.py --batch 100 4096 --controllers geo xadap [--checkpoint runs/…/xadap.pt]
    python bench/closed_loop.py --compile --batch 1024 4096 16384 --threads 1 2 --controllers geo [--backward]
    python bench/closed_loop.py --aoti --vehicle aqb_quad --batch 4096 16384 --threads 1 2 --controllers geo

`--aoti` times `fly(..., compile="aoti")` (each period as one AOTInductor graph, built on first use and
cached: `diffquad.evaluation.artifact`) beside the eager loop; its "first flight s" is the build (or the load
from the cache) plus one flight of 0.05 s, which flies its first period eagerly and records whether the
graph serves the first period too (geo's: then every period of the timed flights goes through it). Its
"kernel only" column is the artifact alone (`kernel_rate`: called once per period on fixed inputs), so the
gap to the end-to-end rate is the flight's work around the graph (the reference, the draws, the Python of
each period, and the first period where it stays eager).
`--compile` times the compiled closed loop (`QuadSim(compile=True)`, `fly(..., compile=True)`) beside the eager
one, alternating them, and prints each batch size's compile time (its first flight's warm-up: the compile cost
in this process, smaller on a warm inductor cache). `--backward` also times d(loss)/d(gains) through a
`--duration` flight: forward with the gains requiring grad, then the backward pass.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

from diffquad import QuadParams, QuadSim
from diffquad.control.allocation import Allocator
from diffquad.control.registry import make_controller
from diffquad.evaluation import artifact, period_graph, recorder, slots
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import make_trajectory

DEVICE = "cpu"  # --device


def open_loop(B: int, steps: int) -> float:
    p = QuadParams.large_quad(batch=B).to(device=DEVICE)
    sim = QuadSim(p)
    cmd = p.hover_rotor_speeds() * 1.001
    for _ in range(3):
        sim.step(cmd)
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step(cmd)
    return B * steps / (time.perf_counter() - t0)


def closed_loop(name: str, B: int, duration: float, checkpoint: str | None = None, compile: bool = False,
                warmups: dict | None = None, vehicle: str = "large_quad") -> float:
    """Closed-loop env-steps/s; the warm-up flight's wall time goes to `warmups[(threads, name, B, compile)]`
    the first time (with `compile`, the compile time: ≈ 0 where an earlier thread count compiled it)."""
    p = QuadParams.preset(vehicle, B).to(device=DEVICE)
    traj = make_trajectory("random", B, generator=torch.Generator().manual_seed(0)).to(DEVICE)
    extra = {"checkpoint": checkpoint} if checkpoint else {}
    ctrl = make_controller(name, device=DEVICE, **extra)
    sim_compile = compile is True  # "aoti" compiles the whole period itself
    t0 = time.perf_counter()
    fly(QuadSim(p, compile=sim_compile), ctrl, traj, p, 0.05, record=False, compile=compile)  # warm-up
    if warmups is not None:
        warmups.setdefault((torch.get_num_threads(), name, B, compile), time.perf_counter() - t0)
    sim = QuadSim(p, compile=sim_compile)
    _sync()
    t0 = time.perf_counter()
    fly(sim, ctrl, traj, p, duration, record=False, compile=compile)
    _sync()
    return B * round(duration / sim.dt) / (time.perf_counter() - t0)


def kernel_rate(name: str, B: int, periods: int, vehicle: str) -> float:
    """Env-steps/s of the AOTInductor period alone: the artifact `fly(..., compile="aoti")` flies with (built
    or loaded as there, after one eager period) called `periods` times in a row on one fixed list of inputs
    (no reference, no draws, no write-back into the flight's objects: what the end-to-end rate adds is the
    gap)."""
    p = QuadParams.preset(vehicle, B).to(device=DEVICE)
    traj = make_trajectory("random", B, generator=torch.Generator().manual_seed(0)).to(DEVICE)
    ctrl = make_controller(name, device=DEVICE)
    sim = QuadSim(p)
    ctrl.reset(p)
    refs = recorder.RefGrid(traj, sim, 2, artifact.scalarizes(B))
    roots = period_graph.roots_of(sim, ctrl, Allocator(p), refs.at(0), None, None)
    specs: list = []
    with sim.traced_steps():
        with period_graph.record_draws(period_graph.generator_paths(roots, slots.walk(roots)), specs):
            period_graph.one_period(roots)
        roots["ref"] = refs.at(1)
        runner = artifact.period_runner(roots, specs, name)
        if runner is None:
            raise SystemExit(f"no artifact for {name} at B = {B} (see the warning above)")
        runner.period(roots["ref"])
        draws = period_graph.draw(roots, runner.layout.draws, runner.device)
        inputs = [*runner.cur, *map(runner._arranged, draws)]
        runner.fn(list(inputs))  # the loaded library's first call
        _sync()
        t0 = time.perf_counter()
        for _ in range(periods):
            runner.fn(list(inputs))  # the library takes the list's tensors out of it
        _sync()
    return B * periods / (time.perf_counter() - t0)


def _sync() -> None:
    if torch.device(DEVICE).type == "cuda":
        torch.cuda.synchronize()


def backward_cost(name: str, B: int, duration: float, compile: bool, vehicle: str) -> tuple[float, float]:
    """(forward s, backward s) of the mean squared position error of a `duration` flight w.r.t. the
    controller's gains (after one untimed warm-up of both)."""
    p = QuadParams.preset(vehicle, B).to(device=DEVICE)
    traj = make_trajectory("random", B, generator=torch.Generator().manual_seed(0)).to(DEVICE)
    times = []
    for _ in range(2):
        ctrl = make_controller(name, device=DEVICE)
        ctrl.gains.requires_grad_()
        t0 = time.perf_counter()
        rec = fly(QuadSim(p, compile=compile), ctrl, traj, p, duration, compile=compile)
        loss = ((rec.pos - rec.pos_des) ** 2).sum(-1).mean()
        t1 = time.perf_counter()
        loss.backward()
        times = [t1 - t0, time.perf_counter() - t1]
    return times[0], times[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, nargs="+", default=[4096])
    ap.add_argument("--threads", type=int, nargs="+", default=[1])
    ap.add_argument("--controllers", nargs="+", default=["geo", "geo-a", "l1geo", "indi-a"])
    ap.add_argument("--duration", type=float, default=1.0, help="seconds of flight timed per configuration")
    ap.add_argument("--checkpoint", default=None, help="xadap checkpoint to time (default: the shipped one)")
    ap.add_argument("--repeats", type=int, default=3, help="timings per configuration; the fastest is kept")
    ap.add_argument("--compile", action="store_true", help="also time the compiled closed loop (alternated)")
    ap.add_argument("--aoti", action="store_true",
                    help="also time fly(compile=\"aoti\"): the whole period as one cached AOTInductor graph (its "
                         "first flight builds it, minutes, or loads it from the cache)")
    ap.add_argument("--backward", action="store_true", help="also time forward and backward w.r.t. the gains")
    ap.add_argument("--vehicle", default="large_quad", help="vehicle preset of the --compile tables")
    ap.add_argument("--device", default="cpu", help="torch device of every flight (cpu, cuda, ...)")
    args = ap.parse_args()
    global DEVICE
    DEVICE = args.device
    if args.compile or args.aoti:
        compiled_table(args)
        return
    print(f"# closed-loop throughput — {platform.machine()}, torch {torch.__version__}, {DEVICE}, float32, eager\n")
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


def compiled_table(args) -> None:
    """Eager against compiled (and the AOTInductor period, `--aoti`) per (threads, B, controller): medians of
    `--repeats` alternated timings."""
    modes = [False] + ([True] if args.compile else []) + (["aoti"] if args.aoti else [])
    label = {False: "eager", True: "compiled", "aoti": "aoti"}
    print(f"# closed-loop throughput — {platform.machine()}, torch {torch.__version__}, {DEVICE}, float32, "
          f"{args.vehicle}, default substeps; medians of {args.repeats} alternated runs\n")
    cols = [f"{label[m]} env-steps/s" for m in modes] + (["aoti kernel only env-steps/s"] if args.aoti else [])
    cols += [f"{label[m]} / eager" for m in modes[1:]] + [f"{label[m]} first flight s" for m in modes[1:]]
    print("| threads | B | controller | " + " | ".join(cols) + " |")
    print("|---:|---:|---|" + "---:|" * len(cols))
    warm: dict = {}
    periods = max(1, round(args.duration / QuadSim(QuadParams.preset(args.vehicle, 1)).dt))
    for n in args.threads:
        torch.set_num_threads(n)
        for B in args.batch:
            for name in args.controllers:
                runs = {m: [] for m in modes}
                for _ in range(args.repeats):
                    for m in modes:
                        runs[m].append(closed_loop(name, B, args.duration, compile=m, warmups=warm,
                                                   vehicle=args.vehicle))
                med = {m: statistics.median(runs[m]) for m in modes}
                kernel = [statistics.median(kernel_rate(name, B, periods, args.vehicle) for _ in range(args.repeats))
                          ] if args.aoti else []
                cells = [f"{med[m]:.3g}" for m in modes] + [f"{k:.3g}" for k in kernel] + \
                    [f"{med[m] / med[False]:.2f}" for m in modes[1:]] + [f"{warm[(n, name, B, m)]:.0f}" for m in modes[1:]]
                print(f"| {n} | {B} | {name} | " + " | ".join(cells) + " |", flush=True)
    if args.backward:
        print("\n| threads | B | controller | path | forward s | backward s | backward / forward |")
        print("|---:|---:|---|---|---:|---:|---:|")
        for n in args.threads:
            torch.set_num_threads(n)
            for B in args.batch:
                for name in args.controllers:
                    for c in (False, True):
                        f, b = backward_cost(name, B, args.duration, c, args.vehicle)
                        print(f"| {n} | {B} | {name} | {'compiled' if c else 'eager'} | {f:.2f} | {b:.2f} | "
                              f"{b / f:.2f} |", flush=True)


if __name__ == "__main__":
    main()
