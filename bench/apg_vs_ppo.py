"""PPO and APG learning curves of xadap's phase 1, side by side on the same task, networks and validation flights.

Validation return, position RMSE and heading RMSE (deterministic actions, a validation seed stream disjoint
from the training's and from eval/run.py's) against env-steps and training wall time, for both algorithms in
one process, one after the other (APG first); writes OUT/curves.csv, OUT/curves.png, TensorBoard logs in
OUT/tb/{ppo,apg} (`tensorboard --logdir OUT/tb`) and OUT/summary.json (where APG first reaches PPO's final
validation return, and the env-step and wall-time ratios there). The numbers are in docs/benchmarks.md.

    python bench/apg_vs_ppo.py --out /tmp/curves                        # PPO's default 400 iterations
    python bench/apg_vs_ppo.py --out /tmp/curves --ppo_iterations 100   # a shorter comparison
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from policies.xadap.training import ALGO_DEFAULTS, TrainConfig

    d = TrainConfig(algo="ppo")
    ap = argparse.ArgumentParser(prog="bench/apg_vs_ppo.py", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--ppo_iterations", type=int, default=d.iterations)
    ap.add_argument("--apg_iterations", type=int, default=ALGO_DEFAULTS["apg"]["iterations"])
    ap.add_argument("--ppo_every", type=int, default=25, help="PPO iterations between validations")
    ap.add_argument("--apg_every", type=int, default=5, help="APG iterations between validations")
    ap.add_argument("--val_envs", type=int, default=128)
    ap.add_argument("--val_steps", type=int, default=300, help="periods of each validation flight")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--compile_sim", action=argparse.BooleanOptionalAction, default=d.compile_sim,
                    help="PPO's compiled simulator (as train/xadap.py; APG runs eager)")
    a = ap.parse_args(argv)
    for name in ("ppo_iterations", "apg_iterations", "ppo_every", "apg_every", "val_envs", "val_steps", "threads"):
        if getattr(a, name) < 1:
            ap.error(f"--{name} must be ≥ 1, got {getattr(a, name)}")
    if a.seed < 0:
        ap.error(f"--seed must be ≥ 0, got {a.seed}")
    import torch

    from policies.xadap.curves import compare, write_curves

    torch.set_num_threads(a.threads)
    ppo = TrainConfig(algo="ppo", iterations=a.ppo_iterations, seed=a.seed, compile_sim=a.compile_sim)
    apg = TrainConfig(algo="apg", iterations=a.apg_iterations, seed=a.seed, compile_sim=False)
    res = compare(ppo, apg, ppo_every=a.ppo_every, apg_every=a.apg_every, val_envs=a.val_envs,
                  val_steps=a.val_steps, log=lambda m: print(m, flush=True))
    out = Path(a.out)
    write_curves(res["rows"], out)
    (out / "summary.json").write_text(json.dumps(res["summary"], indent=2))
    print(json.dumps(res["summary"], indent=2))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.exit(main())
