"""Validation flights of an xadap checkpoint: the flights that choose between runs and settings.

The evaluation scores `eval/run.py`'s seed (42 by default); a choice made on those flights would be tuned to
them. `validate` flies the same kinds of case on trials drawn from seeds derived with `numpy.random.SeedSequence`
under the stream name "xadap-validation" (`diffquad.optim.streams.stream_seed`: (seed, stream, case index) →
31-bit seed), disjoint from the evaluation's, and reports success, position RMSE and heading error per case and
controller (xadap and geo on the same paired trials).

    python -m policies.xadap.validate --checkpoint runs/x/xadap.pt [--num_trials 50] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Sequence

import torch

from diffquad.control import registry
from diffquad.evaluation.experiments import evaluate
from diffquad.evaluation.resolve import resolve
from diffquad.optim.streams import stream_seed

STREAM = "xadap-validation"
#: (experiment, trajectory, vehicle or None for the setting's): the cases of docs/xadap.md's table
CASES: tuple[tuple[str, str, str | None], ...] = (
    ("no", "random", None),
    ("no", "circle", "crazyflie"),
    ("no", "circle", "hummingbird"),
    ("no", "circle", "heavy_quad"),
)


def validation_seed(case: int, seed: int = 0) -> int:
    """The trials' seed of case index `case` of validation run `seed`."""
    return stream_seed(seed, STREAM, case)


def validate(checkpoint: str | os.PathLike | None = None, cases: Sequence[tuple[str, str, str | None]] = CASES,
             num_trials: int = 50, seed: int = 0, setting: str = "paper",
             controllers: Sequence[str] = ("xadap", "geo")) -> list[dict]:
    """One row per (case, controller): {experiment, trajectory, vehicle, seed, controller, success_rate,
    pos_rmse_mean (m, over the trials), heading_err_mean_deg}. `checkpoint` goes to xadap (None: the shipped
    file); the other controllers fly the setting's gains. ValueError for a bad name or value."""
    rows = []
    for i, (experiment, trajectory, vehicle) in enumerate(cases):
        cfg = resolve(setting, list(controllers), experiment=experiment, trajectory=trajectory, vehicle=vehicle,
                      seed=validation_seed(i, seed), num_trials=num_trials)
        factories = {}
        for n in controllers:
            kw = dict(gains=cfg.gains.get(n) or None, dt=cfg.dt, dtype=torch.float32, **cfg.controller_options.get(n, {}))
            if registry.info(n).accepts_checkpoint and checkpoint is not None:
                kw["checkpoint"] = checkpoint
            factories[n] = lambda kw=kw, n=n: registry.make_controller(n, **kw)
        res = evaluate(factories, cfg, keep_recordings=False)
        for n, c in res.controllers.items():
            s = c.summary
            rows.append({"experiment": experiment, "trajectory": trajectory, "vehicle": cfg.vehicle, "seed": cfg.seed,
                         "controller": n, "success_rate": s["success_rate"], "pos_rmse_mean": s["pos_rmse_mean"],
                         "heading_err_mean_deg": s["heading_err_mean_deg"]})
    return rows


def format_rows(rows: list[dict]) -> str:
    """`validate`'s rows as a table."""
    lines = [f"{'case':<28} {'controller':<10} {'success':>8} {'RMSE m':>8} {'heading °':>10}"]
    num = lambda v, f: "—" if v is None else format(v, f)  # noqa: E731 (no successful trial: no mean)
    for r in rows:
        case = f"{r['experiment']} {r['trajectory']} {r['vehicle']}"
        lines.append(f"{case:<28} {r['controller']:<10} {100 * r['success_rate']:>7.0f}% "
                     f"{num(r['pos_rmse_mean'], '.3f'):>8} {num(r['heading_err_mean_deg'], '.2f'):>10}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m policies.xadap.validate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=None, help="xadap.pt to validate (default: the shipped file)")
    ap.add_argument("--num_trials", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0, help="validation run seed (the stream's, not eval/run.py's)")
    ap.add_argument("--setting", default="paper")
    a = ap.parse_args(argv)
    try:
        rows = validate(a.checkpoint, num_trials=a.num_trials, seed=a.seed, setting=a.setting)
    except ValueError as e:
        ap.exit(2, f"{ap.prog}: error: {e}\n")
    print(format_rows(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["CASES", "STREAM", "format_rows", "validate", "validation_seed"]
