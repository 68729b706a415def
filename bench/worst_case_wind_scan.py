"""Structured winds at the worst-case bound ‖w‖ = I, flown without gradients; prints how each compares with
the worst constant horizontal wind of the same trials.

What it answers: how far above the sampler's strongest draws (a mean wind of I m/s from a uniform azimuth,
small gusts) the ball ‖w(t)‖ ≤ I allows a wind to go, for the structures a search could find. Every pattern
is a `diffquad.optim.adversary_params` wind profile with a knot every control period, within ‖w(t)‖ ≤ I, and
but for the sine waves (and a zero reference vector) on the bound:

* `constant`: one of `--azimuths` horizontal directions (the reference: per trial the worst of them);
* `constant-3d`: one of 40 directions spread over the sphere (Fibonacci lattice);
* `square P`, `sine P`: a horizontal wind reversing with period P s (square: ±I; sine: I sin(2πt/P)), from
  each azimuth;
* `rotating P`: a horizontal wind turning once per P s, from each starting azimuth;
* `along velocity`, `against velocity`, `along acceleration`, `against acceleration`: along ± the
  reference's velocity or acceleration (3-D), `against horizontal velocity`: against its horizontal part
  (zero where that vector is zero).

Per pattern and controller: the mean over trials of the worst (over the pattern's directions) position RMSE,
divided by the mean over trials of the worst constant horizontal wind. Default trials: the validation stream
the worst-case defaults were chosen on, `diffquad.optim.streams.stream_seed(42, "worst_case_validation")`.

    python bench/worst_case_wind_scan.py                          # geo, indi-a; 8 trials; I = 3 m/s
    python bench/worst_case_wind_scan.py --controller geo --num_trials 2 --duration 1
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import torch
from torch import Tensor

from diffquad.evaluation.resolve import ResolveError, resolve
from diffquad.evaluation.stacking import resolve_controller
from diffquad.optim.adversary import check_budget, fly_stack, search_trials, tiled, trial_metrics
from diffquad.optim.adversary_params import Points, make_adversary
from diffquad.optim.streams import stream_seed

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from worst_case_vs_random import factories

PERIODS = (0.5, 1.0, 2.0, 4.0)
ROTATIONS = (1.0, 2.0, 4.0)


def _horizontal(az: Tensor) -> Tensor:
    return torch.stack([az.cos(), az.sin(), torch.zeros_like(az)], -1)


def _sphere(n: int) -> Tensor:
    """n directions spread over the unit sphere (Fibonacci lattice) [n, 3]."""
    i = torch.arange(n, dtype=torch.float64) + 0.5
    phi, th = torch.acos(1 - 2 * i / n), math.pi * (1 + 5 ** 0.5) * i
    return torch.stack([phi.sin() * th.cos(), phi.sin() * th.sin(), phi.cos()], -1)


def patterns(t: Tensor, trials, intensity: float, azimuths: int) -> dict[str, list[Tensor]]:
    """pattern → candidate winds, each [B, G, 3] (m/s, ‖w‖ ≤ I at every one of the G instants t [G])."""
    B, G = trials.num_trials, t.shape[0]
    az = 2 * math.pi * torch.arange(azimuths, dtype=torch.float64) / azimuths
    const = lambda d: (intensity * d)[None, None].expand(B, G, 3)
    out = {"constant": [const(d) for d in _horizontal(az)], "constant-3d": [const(d) for d in _sphere(40)]}
    for P in PERIODS:
        wave = torch.sin(2 * math.pi * t / P)
        for name, s in ((f"square {P:g}", torch.sign(wave + 1e-9)), (f"sine {P:g}", wave)):
            out[name] = [(intensity * s[:, None] * d)[None].expand(B, G, 3) for d in _horizontal(az)]
    for P in ROTATIONS:
        out[f"rotating {P:g}"] = [intensity * _horizontal(a + 2 * math.pi * t / P)[None].expand(B, G, 3) for a in az]
    ref = [trials.trajectory(torch.full((B,), float(tk), dtype=trials.dtype)) for tk in t]
    unit = lambda v: v / v.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    vel = torch.stack([r.vel.double().cpu() for r in ref], 1)
    acc = torch.stack([r.acc.double().cpu() for r in ref], 1)
    for name, v in (("velocity", vel), ("acceleration", acc)):
        out[f"along {name}"] = [intensity * unit(v)]
        out[f"against {name}"] = [-intensity * unit(v)]
    out["against horizontal velocity"] = [-intensity * unit(vel * torch.tensor([1.0, 1.0, 0.0], dtype=vel.dtype))]
    return out


def scan(names, setting: str, intensity: float, num_trials: int, seed: int, azimuths: int = 8,
         duration: float | None = None) -> dict[str, dict[str, float]]:
    """pattern → controller → mean over trials of the pattern's worst RMSE / that of the worst constant
    horizontal wind (the "constant" row is 1; its absolute mean RMSE is under "constant [m]")."""
    extra = {} if duration is None else {"duration": duration}
    cfg = resolve(setting, names, experiment="wind", num_trials=num_trials, intensity=None, device="cpu",
                  seed=seed, **extra)
    trials = search_trials(cfg)
    adv = make_adversary("wind", intensity, trials, trials.dt)  # a knot at every control period
    t = torch.arange(adv.G, dtype=torch.float64) * trials.dt
    pats = patterns(t, trials, intensity, azimuths)
    cands = [w for ws in pats.values() for w in ws]
    C, B = len(cands), trials.num_trials
    knots = torch.cat(cands)  # candidate c of trial b at c·B + b
    pts = Points({"knots": knots}, {"base": torch.zeros(C * B, adv.steps, 3, dtype=torch.float64)})
    f = factories(names, cfg)
    ctrls = [resolve_controller(f[n], n, trials.dt) for n in names]
    rec = fly_stack(ctrls, tiled(trials, C), adv, pts.repeat(len(names)), trials.duration)
    rmse = trial_metrics(rec, trials.config.e_max)["pos_rmse"].reshape(len(names), C, B)
    out: dict[str, dict[str, float]] = {}
    for k, n in enumerate(names):
        j, worst = 0, {}
        for name, ws in pats.items():
            worst[name] = rmse[k, j:j + len(ws)].amax(0)  # [B]
            j += len(ws)
        ref = worst["constant"].mean()
        for name, w in worst.items():
            out.setdefault(name, {})[n] = float(w.mean() / ref)
        out.setdefault("constant [m]", {})[n] = float(ref)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--controller", nargs="+", default=["geo", "indi-a"])
    p.add_argument("--intensity", type=float, default=3.0, help="the bound I (m/s)")
    p.add_argument("--setting", default="paper")
    p.add_argument("--num_trials", type=int, default=8)
    p.add_argument("--azimuths", type=int, default=8, help="horizontal directions per pattern")
    p.add_argument("--duration", type=float, default=None, help="trial length (s; default: the setting's)")
    p.add_argument("--seed", type=int, default=None,
                   help="trial seed (default: stream_seed(42, 'worst_case_validation') = 1375770165)")
    a = p.parse_args(argv)
    if "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(1)
    if a.num_trials < 1 or a.azimuths < 1:
        p.error(f"--num_trials and --azimuths must be integers ≥ 1, got {a.num_trials}, {a.azimuths}")
    seed = stream_seed(42, "worst_case_validation") if a.seed is None else a.seed
    t0 = time.perf_counter()
    try:
        intensity = check_budget("wind", a.intensity)
    except ValueError as err:
        p.error(f"--intensity: {err}")
    try:
        res = scan(a.controller, a.setting, intensity, a.num_trials, seed, a.azimuths, a.duration)
    except (ResolveError, ValueError) as err:
        p.error(str(err))
    print(f"wind at ‖w‖ = {a.intensity:g} m/s, {a.num_trials} trials, seed {seed}: worst RMSE of each pattern / "
          "worst constant horizontal wind")
    print("| pattern | " + " | ".join(a.controller) + " |")
    print("|---|" + "---:|" * len(a.controller))
    for name, row in res.items():
        fmt = "{:.3f}" if name.endswith("[m]") else "{:.2f}×"
        print(f"| {name} | " + " | ".join(fmt.format(row[n]) for n in a.controller) + " |")
    print(f"({time.perf_counter() - t0:.0f} s wall; load average {os.getloadavg()[0]:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
