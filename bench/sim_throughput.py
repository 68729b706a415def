"""Open-loop simulator throughput: env-steps per second against batch size (prints a markdown table).

An env-step is one control period (dt = 0.01 s, 100 Hz) of one vehicle, whatever the substeps. "full" runs
every term of the dynamics (COM offset kinematics, rotor drag, flapping, translational lift, parasitic and
planar drag) with wind, external force and torque on; "paper" evaluates only the groups the paper's vehicle
has (rigid body, motor lag, planar drag), which gives the same numbers for it. With the `bench` extra
installed, RotorPy's own batched simulator (`BatchedMultirotor`, rk4, aero on, float64 as it requires) runs
the same hover scenario in the same process and the ratio is printed.

    python bench/sim_throughput.py                     # defaults below
    python bench/sim_throughput.py --batch 1024 16384 --threads 1 --steps 50 --no-compile
    python bench/sim_throughput.py --roofline --threads 1 2    # FLOPs per env-step against measured peaks
    python bench/sim_throughput.py --batch 16384 65536 --aoti  # + the open loop through the period artifact
    python bench/sim_throughput.py --batch 16384 --threads 2 --functional  # + diffquad.step, eager and compiled
    python bench/sim_throughput.py --batch 65536 --threads 1 --paths compiled components --repeat 3

Paths: "eager" (`QuadSim(compile=False)`), "compiled" (`compile=True`: `torch.compile` of the row-major substep),
"components" (`compile="components"`: the substep rewritten on per-env components, one fused loop along the
batch). `--repeat` measures every path of a row that many times, alternating them (ratios on a loaded machine).
"""

from __future__ import annotations

import argparse
import platform
import time

import torch

from diffquad import Disturbances, QuadParams, QuadSim
from diffquad.control.controller import ROTOR_SPEEDS, Command
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import Hover

#: --paths: what `QuadSim(compile=...)` and `step(compile=...)` get
_PATHS = {"eager": False, "compiled": True, "components": "components"}


def full_vehicle(B: int, device, dtype) -> QuadParams:
    """The paper's vehicle with every optional term switched on at RotorPy-Hummingbird-like magnitudes."""
    p = QuadParams.large_quad(batch=B, device=device, dtype=dtype)
    f = lambda *v: torch.tensor(v, device=device, dtype=dtype).expand(B, len(v))
    return p.replace(
        rotor_drag=f(1.19e-4, 1.19e-4, 2.32e-4), k_flap=f(1e-5)[:, 0], drag_quad=f(5e-3, 5e-3, 1e-2),
        rotor_lift=f(3.39e-3)[:, 0], com=f(0.01, -0.005, -0.01), k_h=f(0.01)[:, 0],
    )


class ConstantWind:
    """A steady wind (m/s, world) satisfying the WindModel protocol."""

    def __init__(self, v: torch.Tensor) -> None:
        self.v = v
        self.batch_size = v.shape[0]

    def reset(self, env_ids=None) -> None:
        pass

    def step(self, dt: float) -> torch.Tensor:
        return self.v


def _open_loop_sim(B, mode, compile_, device, dtype, substeps) -> QuadSim:
    if mode == "full":
        p = full_vehicle(B, device, dtype)
        z = torch.ones(B, 3, device=device, dtype=dtype)
        d = Disturbances(force=0.1 * z, torque=0.01 * z, wind=ConstantWind(2.0 * z))
        return QuadSim(p, dt=0.01, substeps=substeps, disturbances=d, compile=compile_, all_terms=True)
    p = QuadParams.large_quad(batch=B, device=device, dtype=dtype)
    return QuadSim(p, dt=0.01, substeps=substeps, compile=compile_)


def time_diffquad(B, mode, compile_, steps, device, dtype, substeps=1) -> float:
    """`steps` periods of `QuadSim(compile=compile_)` (False, True or "components") after 3 warm-up steps."""
    if compile_:
        torch._dynamo.reset()  # every configuration compiles afresh (the per-function recompile limit is 8)
    sim = _open_loop_sim(B, mode, compile_, device, dtype, substeps)
    cmd = sim.params.hover_rotor_speeds() * 1.001
    for _ in range(3):  # warm-up (and compilation)
        sim.step(cmd)
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step(cmd)
    _sync(device)
    return B * steps / (time.perf_counter() - t0)


class HoverCommand:
    """A controller that sends the same rotor speeds every period (this benchmark's open-loop command), so
    that the open-loop period flies through `fly(..., compile="aoti")`'s cached artifact: the simulator's
    period rewritten on per-env components (`diffquad.core.fuse.scalarize`), the unused sensors dropped."""

    name, output_level, dt = "hover-command", ROTOR_SPEEDS, 0.01

    def __init__(self, cmd: torch.Tensor) -> None:
        self.cmd = cmd

    def reset(self, reference_params, env_ids=None) -> None:
        pass

    def __call__(self, obs, ref) -> Command:
        return Command(rotor_speeds=self.cmd)


def time_aoti(B, mode, steps, device, dtype, substeps=1) -> float:
    """Open loop through the period artifact (built on first use, minutes; cached in $DIFFQUAD_CACHE/aoti):
    `steps` periods of one `fly`, whose first period is eager, timed after a warm-up flight."""
    sim = _open_loop_sim(B, mode, False, device, dtype, substeps)
    ctrl = HoverCommand(sim.params.hover_rotor_speeds() * 1.001)
    traj = Hover(B, device=device, dtype=dtype, duration=1e3)
    fly(sim, ctrl, traj, sim.params, 3 * sim.dt, record=False, compile="aoti")  # builds or loads the artifact
    _sync(device)
    t0 = time.perf_counter()
    fly(sim, ctrl, traj, sim.params, steps * sim.dt, record=False, compile="aoti")
    _sync(device)
    return B * steps / (time.perf_counter() - t0)


def time_functional(B, compile_, steps, device, dtype) -> float:
    """The functional `diffquad.step` (`large_quad`, its own terms, default substeps) called in a loop
    (compile_: False, True or "components")."""
    from diffquad import step
    from diffquad.core.dynamics import terms_for
    from diffquad.core.state import QuadState

    if compile_:
        torch._dynamo.reset()
    p = QuadParams.large_quad(batch=B, device=device, dtype=dtype)
    terms, s, cmd = terms_for(p), QuadState.hover(p), p.hover_rotor_speeds() * 1.001
    for _ in range(3):  # warm-up (and compilation)
        s = step(p, s, cmd, 0.01, terms=terms, compile=compile_)
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        s = step(p, s, cmd, 0.01, terms=terms, compile=compile_)
    _sync(device)
    return B * steps / (time.perf_counter() - t0)


def time_rotorpy(B, steps, device) -> float | None:
    try:
        from rotorpy.vehicles.hummingbird_params import quad_params as hb
        from rotorpy.vehicles.multirotor import BatchedMultirotor, BatchedMultirotorParams
    except ImportError:
        return None
    qp = dict(hb)
    qp.update(mass=0.75, Ixx=0.0047, Iyy=0.005, Izz=0.0074, k_eta=7.64e-6, k_m=1.07e-7, tau_m=0.01,
              rotor_speed_max=1000.0, motor_noise_std=0.0)
    d = 0.166 / 2**0.5
    qp["rotor_pos"] = {"r1": [d, d, 0], "r2": [d, -d, 0], "r3": [-d, -d, 0], "r4": [-d, d, 0]}
    qp["rotor_pos"] = {k: torch.tensor(v).numpy() for k, v in qp["rotor_pos"].items()}
    params = BatchedMultirotorParams([qp] * B, B, torch.device(device))
    f64 = dict(device=device, dtype=torch.float64)
    w_h = (0.75 * 9.81 / (4 * 7.64e-6)) ** 0.5
    state = {"x": torch.zeros(B, 3, **f64), "v": torch.zeros(B, 3, **f64),
             "q": torch.tensor([0.0, 0, 0, 1], **f64).expand(B, 4).clone(), "w": torch.zeros(B, 3, **f64),
             "wind": torch.full((B, 3), 2.0, **f64), "rotor_speeds": torch.full((B, 4), w_h, **f64)}
    vehicle = BatchedMultirotor(params, B, state, torch.device(device), aero=True, integrator="rk4")
    ctrl = {"cmd_motor_speeds": torch.full((B, 4), w_h * 1.001, **f64)}
    state = vehicle.step(state, ctrl, 0.01)
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        state = vehicle.step(state, ctrl, 0.01)
    _sync(device)
    return B * steps / (time.perf_counter() - t0)


_MOVES = ("view", "_unsafe_view", "reshape", "expand", "permute", "transpose", "t", "unsqueeze", "squeeze",
          "select", "slice", "cat", "stack", "clone", "_to_copy", "copy", "alias", "index", "gather",
          "index_select", "index_copy", "where", "full", "zeros", "ones", "empty", "scalar_tensor", "lift_fresh_copy",
          "detach", "split", "split_with_sizes", "unbind", "repeat", "masked_fill", "fill", "zeros_like",
          "ones_like", "full_like", "empty_like", "unfold", "diagonal", "narrow", "as_strided", "contiguous", "sym_size")
_REDUCE = ("sum", "mean", "amax", "amin", "all", "any", "prod", "max", "min", "norm", "linalg_vector_norm")


def flops_per_env_step(mode: str, substeps: int) -> float:
    """FLOPs of one control period of one env, counted on the traced ATen graph of the period at B = 1024:
    elementwise ops one per output element (a transcendental counts as one), reductions one per input element,
    matrix products 2·m·n·k, data movement (views, cat, where, copies) none."""
    from torch.fx.experimental.proxy_tensor import make_fx

    from diffquad.core.sim import control_period

    B = 1024
    sim = _open_loop_sim(B, mode, False, "cpu", torch.float32, substeps)
    cmd = sim.params.hover_rotor_speeds() * 1.001
    m, f, tq = sim.model(), *sim.inputs()
    fn = lambda x, c, w: control_period(m, x, c, sim.dt, substeps, w, f, tq, sim.terms, None, sim.diverged)
    g = make_fx(fn)(sim.state.flat(), cmd, sim.wind)
    total = 0
    for node in g.graph.nodes:
        if node.op != "call_function" or "val" not in node.meta or not hasattr(node.target, "__name__"):
            continue
        name = node.target.__name__.split(".")[0]
        out = node.meta["val"]
        if name in _MOVES or not isinstance(out, torch.Tensor):
            continue
        ins = [a.meta["val"] for a in node.args if isinstance(a, torch.fx.Node) and "val" in a.meta]
        if name in ("mm", "bmm", "matmul", "addmm", "baddbmm") and len(ins) >= 2:
            total += 2 * out.numel() * ins[0].shape[-1]
        elif name in _REDUCE and ins:
            total += ins[0].numel()
        else:
            total += out.numel()
    return total / B


def peak_flops(device, threads: int) -> tuple[float, float]:
    """(fused elementwise, matrix product) FLOP/s measured here: a `torch.compile`d chain of 12 multiply-adds
    (inductor fuses it into one loop; longer chains it splits) over 2²⁰ float32 values, 2 FLOPs each, and a
    2048² float32 matrix product."""
    torch.set_num_threads(threads)
    x = torch.rand(1 << 20, device=device)

    def chain(v):
        for _ in range(12):
            v = v * 0.999 + 0.001
        return v

    fused = torch.compile(chain, fullgraph=True, dynamic=False)
    a = torch.rand(2048, 2048, device=device)
    out = []
    for fn, flops in ((lambda: fused(x), 24 * x.numel()), (lambda: a @ a, 2 * 2048 ** 3)):
        fn()
        best = float("inf")
        for _ in range(5):
            _sync(device)
            t0 = time.perf_counter()
            fn()
            _sync(device)
            best = min(best, time.perf_counter() - t0)
        out.append(flops / best)
    return out[0], out[1]


def roofline(args) -> None:
    """FLOPs per env-step, this machine's measured peaks, and the env-steps/s they bound."""
    print(f"# roofline — {platform.machine()}, torch {torch.__version__}, {args.device}, float32, "
          f"{args.substeps} substep(s)\n")
    per = {m: flops_per_env_step(m, args.substeps) for m in ("paper", "full")}
    print("| terms | FLOPs per env-step |\n|---|---:|")
    for m, v in per.items():
        print(f"| {m} | {v:.0f} |")
    print("\n| threads | fused elementwise GFLOP/s | matmul GFLOP/s | paper bound env-steps/s | full bound env-steps/s |")
    print("|---:|---:|---:|---:|---:|")
    for n in args.threads:
        fused, mm = peak_flops(args.device, n)
        print(f"| {n} | {fused / 1e9:.1f} | {mm / 1e9:.1f} | {fused / per['paper']:.3g} | {fused / per['full']:.3g} |",
              flush=True)


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def parse_args() -> argparse.Namespace:
    """The command line (`--help`)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 64, 1024, 4096, 16384, 65536])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--steps", type=int, default=100, help="timed control periods per configuration")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--paths", nargs="+", choices=sorted(_PATHS), default=["eager", "compiled", "components"],
                    help="the simulator's paths to time (module docstring), in this order in every row")
    ap.add_argument("--repeat", type=int, default=1, help="rows per configuration, the paths alternated")
    ap.add_argument("--no-compile", action="store_true", help="time the eager path only")
    ap.add_argument("--aoti", action="store_true",
                    help="add the open loop through the cached AOTInductor period artifact (full and paper; "
                         "each batch size and term set builds one on first use: minutes)")
    ap.add_argument("--no-rotorpy", action="store_true", help="skip RotorPy even if installed")
    ap.add_argument("--functional", action="store_true",
                    help="add the functional step (diffquad.step on large_quad, its terms, default substeps, "
                         "on each of --paths) and its ratio to RotorPy")
    ap.add_argument("--rotorpy-max-batch", type=int, default=16384)
    ap.add_argument("--substeps", type=int, default=1,
                    help="RK4 substeps per 10 ms period (1 matches RotorPy's single rk4 step; QuadSim's default "
                         "for the paper's vehicle is 2, which halves these figures)")
    ap.add_argument("--roofline", action="store_true",
                    help="print FLOPs per env-step (counted on the traced period), this machine's measured peaks "
                         "and the env-steps/s they bound, instead of the throughput table")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error(f"--repeat must be an integer ≥ 1, got {args.repeat}")
    return args


def _row(args, B: int) -> dict:
    """One row's figures: every selected path (and the functional step, the artifact, RotorPy)."""
    dtype, dev, sub = torch.float32, args.device, args.substeps
    steps = max(5, min(args.steps, int(2e6 // B) + 5))
    r = {}
    for mode in ("full", "paper"):
        for path in args.paths:
            r[f"{mode} {path}"] = time_diffquad(B, mode, _PATHS[path], steps, dev, dtype, sub)
    if args.functional:
        for path in args.paths:
            r[f"functional {path}"] = time_functional(B, _PATHS[path], steps, dev, dtype)
    if args.aoti:
        r["full aoti"] = time_aoti(B, "full", steps, dev, dtype, sub)
        r["paper aoti"] = time_aoti(B, "paper", steps, dev, dtype, sub)
    r["RotorPy batched (f64)"] = None
    if not args.no_rotorpy and B <= args.rotorpy_max_batch:
        r["RotorPy batched (f64)"] = time_rotorpy(B, max(3, min(steps, int(2e5 // B) + 3)), dev)
    return r


def main() -> None:
    args = parse_args()
    if args.roofline:
        roofline(args)
        return
    if args.no_compile:
        args.paths = [p for p in args.paths if p == "eager"]
    print(f"# diffquad simulator throughput — {platform.processor() or platform.machine()}, torch {torch.__version__},"
          f" device {args.device}, float32, RK4, {args.substeps} substep(s) per 10 ms period (functional step: "
          "default substeps)\n")
    fmt = lambda v: f"{v:.3g}" if v is not None else "–"
    header = None
    for n in args.threads:
        torch.set_num_threads(n)
        for B in args.batch:
            for _ in range(args.repeat):
                r = _row(args, B)
                rp = r["RotorPy batched (f64)"]
                best = max(v for k, v in r.items() if k.startswith("full") and v is not None)
                r["best full / RotorPy"] = f"{best / rp:.1f}×" if rp else "–"
                fn = [k for k in r if k.startswith("functional") and k != "functional eager"]
                if fn:
                    fbest = max(r[k] for k in fn)
                    r["best functional / RotorPy"] = f"{fbest / rp:.1f}×" if rp else "–"
                if header is None:
                    header = list(r)
                    print("| threads | B | " + " | ".join(header) + " |")
                    print("|---:|---:|" + "---:|" * len(header))
                cells = [v if isinstance(v, str) else fmt(v) for v in (r.get(k) for k in header)]
                print(f"| {n} | {B} | " + " | ".join(cells) + " |", flush=True)
    print("\nFigures are env-steps/s (one env-step = one 10 ms control period of one vehicle).")


if __name__ == "__main__":
    main()
