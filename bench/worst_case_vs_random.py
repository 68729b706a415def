"""Worst-case search by gradient against random search with the same simulated seconds; prints a table.

For every experiment (default force at I = 1 N and wind at I = 3 m/s) the controllers fly the setting's
trials (default `paper`, 20 trials, seed 42) twice through `diffquad.optim.adversary.worst_case`: once with
the gradient search (Adam through the closed loop, `method="auto"`), once with random search over the same
parametrisation for every controller (`method="random"`), given per controller the env-seconds the gradient
search charged (forward seconds plus the backward pass at its measured cost relative to the forward,
`backward_factor`). Both start from the same starts (each trial's best uniform and best sampler draw of the
same K random draws) and keep each trial's best point. Columns: the K draws' mean RMSE, the mean of each
trial's largest draw, the gradient search's mean worst RMSE, the random search's, their ratio, the share of
trials where the gradient search is ≥ the largest draw, env-seconds, backward factor, wall time.

    python bench/worst_case_vs_random.py                       # force + wind, geo geo-a l1geo indi-a xadap
    python bench/worst_case_vs_random.py --experiment force --controller geo --num_trials 4 --json out.json
    python bench/worst_case_vs_random.py --experiment force --controller geo geo-a l1geo indi-a \
        --gradient_json RUN/worst_case.json      # the gradient run of eval/run.py --worst_case, random search only
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import torch

from diffquad.control import registry
from diffquad.evaluation.resolve import ResolveError, resolve
from diffquad.optim.adversary import DEFAULT_BUDGET, SEARCHABLE, WorstCaseConfig, check_budget, worst_case
from diffquad.optim.adversary_report import worst_case_dict

DT = 0.01
DEFAULT_INTENSITY = {"force": 1.0, "wind": 3.0}


def factories(names, r):
    """name → zero-argument factory with the resolved setting's gains and options (as eval/run.py builds)."""
    out = {}
    for n in names:
        kw = dict(gains=r.gains.get(n) or None, dt=DT, device="cpu", dtype=torch.float32, workers=r.workers,
                  **r.controller_options.get(n, {}))
        out[n] = lambda kw=kw, n=n: registry.make_controller(n, **kw)
    return out


def load_gradient(path: str, names, experiment: str, intensity: float, num_trials: int, seed: int | None,
                  duration: float | None = None) -> dict:
    """The gradient run of an `eval/run.py --worst_case` run (its worst_case.json), checked to be of the same
    controllers, experiment, budget, trials and seed."""
    with open(path) as fh:
        grad = json.load(fh)
    want = {"experiment": experiment, "intensity": intensity, "num_trials": num_trials}
    want.update({k: v for k, v in (("seed", seed), ("duration", duration)) if v is not None})
    bad = {k: grad.get(k) for k, v in want.items() if grad.get(k) != v}
    if bad or sorted(grad.get("controllers", {})) != sorted(names):
        raise ValueError(f"--gradient_json {path}: not a run of {want} with controllers {list(names)} "
                         f"(differs: {bad or sorted(grad.get('controllers', {}))})")
    return grad


def run_pair(names, setting: str, experiment: str, intensity: float, num_trials: int, wc: WorstCaseConfig,
             duration: float | None = None, seed: int | None = None, gradient: dict | None = None):
    """(gradient result dict, random-search result dict, wall seconds of each) on the same trials;
    `gradient`: the gradient run already made (a worst_case.json's content: only the random search flies)."""
    extra = {k: v for k, v in (("duration", duration), ("seed", seed)) if v is not None}
    cfg = resolve(setting, names, experiment=experiment, num_trials=num_trials, intensity=None, device="cpu",
                  **extra)
    f = factories(names, cfg)
    t0 = time.perf_counter()
    grad = worst_case_dict(worst_case(f, cfg, worst=dataclasses.replace(wc, intensity=intensity))) \
        if gradient is None else gradient
    t1 = time.perf_counter()
    # one share per controller of the stacked search
    budget = {c["env_seconds"] for c in grad["controllers"].values()}
    if len(budget) != 1:
        raise ValueError(f"the gradient search charged the controllers different env-seconds: {sorted(budget)}")
    res = worst_case(f, cfg, worst=dataclasses.replace(wc, intensity=intensity, method="random",
                                                       random_budget=budget.pop()))
    t2 = time.perf_counter()
    return grad, worst_case_dict(res)["controllers"], t1 - t0, t2 - t1


def table(experiment: str, intensity: float, grad: dict, rnd: dict) -> list[str]:
    unit = SEARCHABLE[experiment][0]
    lines = [f"{experiment}, I = {intensity:g} {unit}",
             ("| controller | draws RMSE [m] | largest draw [m] | gradient worst [m] | random-search worst [m] | "
              "gradient / random search | ≥ largest (gradient) | ≥ largest (random) | env-s | backward factor |"),
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for n, c in grad["controllers"].items():
        g, q = c["worst_case"]["pos_rmse"]["mean"], rnd[n]["worst_case"]["pos_rmse"]["mean"]
        bf = c.get("backward_factor")
        lines.append(f"| {n} | {c['random']['pos_rmse']['mean']:.3f} | "
                     f"{c['random']['pos_rmse_largest_draw']['mean']:.3f} | {g:.3f} | {q:.3f} | {g / q:.2f}× | "
                     f"{100 * c['trials_above_largest_draw']:.0f} % | "
                     f"{100 * rnd[n]['trials_above_largest_draw']:.0f} % | {c['env_seconds']:.0f} | "
                     f"{'-' if bf is None else f'{bf:.2f}'} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--controller", nargs="+", default=["geo", "geo-a", "l1geo", "indi-a", "xadap"])
    p.add_argument("--experiment", nargs="+", default=["force", "wind"], choices=sorted(SEARCHABLE))
    p.add_argument("--intensity", type=float, nargs="+", default=None,
                   help="one budget per experiment (default: force 1, wind 3, else DEFAULT_BUDGET)")
    p.add_argument("--setting", default="paper")
    p.add_argument("--num_trials", type=int, default=20)
    p.add_argument("--iterations", type=int, default=None,
                   help="gradient iterations (default: the experiment's, diffquad.optim.adversary.ITERATIONS)")
    p.add_argument("--duration", type=float, default=None, help="trial length (s; default: the setting's)")
    p.add_argument("--seed", type=int, default=None,
                   help="trial seed (default: the setting's, 42 in paper); choices of the search's defaults were "
                        "made on diffquad.optim.streams.stream_seed(42, 'worst_case_validation') = 1375770165")
    p.add_argument("--json", default=None, help="also write every number to this JSON file")
    p.add_argument("--gradient_json", default=None, metavar="PATH",
                   help="one experiment only: take the gradient run from this worst_case.json of eval/run.py "
                        "--worst_case (same controllers, budget, trials, seed) and fly only the random search")
    a = p.parse_args(argv)
    if "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(1)
    if a.intensity is not None and len(a.intensity) != len(a.experiment):
        p.error(f"--intensity needs one value per --experiment ({len(a.experiment)}), got {len(a.intensity)}")
    if a.num_trials < 1 or (a.iterations is not None and a.iterations < 1):
        p.error(f"--num_trials and --iterations must be integers ≥ 1, got {a.num_trials}, {a.iterations}")
    if a.gradient_json and len(a.experiment) != 1:
        p.error(f"--gradient_json takes one --experiment, got {len(a.experiment)}")
    wc = WorstCaseConfig(iterations=a.iterations)
    out = {}
    for j, e in enumerate(a.experiment):
        i = a.intensity[j] if a.intensity else DEFAULT_INTENSITY.get(e, DEFAULT_BUDGET[e])
        try:
            i = check_budget(e, i)
            given = None if a.gradient_json is None else \
                load_gradient(a.gradient_json, a.controller, e, i, a.num_trials, a.seed, a.duration)
            grad, rnd, tg, tr = run_pair(a.controller, a.setting, e, i, a.num_trials, wc, a.duration, a.seed, given)
        except (ResolveError, ValueError) as err:
            p.error(str(err))
        print("\n".join(table(e, i, grad, rnd)))
        print(f"(wall: gradient run {tg:.0f} s, random-search runs {tr:.0f} s; load average "
              f"{' '.join(f'{x:.1f}' for x in os.getloadavg())})\n", flush=True)
        out[e] = {"intensity": i, "gradient": grad, "random_search": rnd, "wall_s": {"gradient": tg, "random": tr}}
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
