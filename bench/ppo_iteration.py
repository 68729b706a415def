"""Time one phase-1 PPO iteration of xadap's training: collection (the task's steps) and the update, per variant.

    python bench/ppo_iteration.py                       # every variant, 6 iterations each after one warm-up
    python bench/ppo_iteration.py --variants 3x4 5x4 --iterations 10 --threads 1

A variant is EPOCHSxMINIBATCHES, optionally with a width (`3x4w64`: 64-wide actor, critic and state encoder) or
`c` for rsl-rl's torch_compile_mode="default" (`5x4c`). Prints one line per variant: seconds per iteration, of
which collection and update (figures in docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import copy
import re
import sys
import time

import torch

DEFAULT_VARIANTS = ("5x4", "3x4", "5x2", "3x2", "5x4w64", "3x4w64", "5x4c")


def parse_variant(v: str) -> dict:
    m = re.fullmatch(r"(\d+)x(\d+)(?:w(\d+))?(c?)", v)
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise ValueError(f"variant {v!r}: give EPOCHSxMINIBATCHES[wWIDTH][c], e.g. 3x4, 5x4w64, 5x4c")
    width = int(m.group(3) or 128)
    return {"epochs": int(m.group(1)), "mini_batches": int(m.group(2)), "width": width, "compile": bool(m.group(4))}


def time_variant(v: dict, iterations: int, num_envs: int) -> dict:
    from policies.xadap import training as tr

    w = (v["width"], v["width"])
    cfg = tr.TrainConfig(algo="ppo", num_envs=num_envs, learning_epochs=v["epochs"], mini_batches=v["mini_batches"],
                         head_hidden=w, state_hidden=w, critic_hidden=w)
    ppo = tr.ppo_config
    if v["compile"]:  # rsl-rl compiles the actor and critic when the runner config names a mode
        tr.ppo_config = lambda c: {**copy.deepcopy(ppo(c)), "torch_compile_mode": "default"}
    try:
        runner = tr._make_runner(cfg, None)
    finally:
        tr.ppo_config = ppo
    spent = {"collect": 0.0, "update": 0.0}

    def timed(fn, key):
        def call(*a, **k):
            t0 = time.perf_counter()
            out = fn(*a, **k)
            spent[key] += time.perf_counter() - t0
            return out
        return call

    runner.env.step = timed(runner.env.step, "collect")
    runner.alg.update = timed(runner.alg.update, "update")
    runner.logger.log = lambda *a, **k: None
    runner.learn(1)  # warm-up (and, with c, the compile)
    spent.update(collect=0.0, update=0.0)
    t0 = time.perf_counter()
    runner.learn(iterations)
    n = iterations
    return {"s_per_iteration": (time.perf_counter() - t0) / n, "collect": spent["collect"] / n,
            "update": spent["update"] / n}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench/ppo_iteration.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS))
    ap.add_argument("--iterations", type=int, default=6)
    ap.add_argument("--num_envs", type=int, default=1024)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    try:
        variants = {v: parse_variant(v) for v in a.variants}
    except ValueError as e:
        ap.error(str(e))
    for name, val in (("--iterations", a.iterations), ("--num_envs", a.num_envs), ("--threads", a.threads)):
        if val < 1:
            ap.error(f"{name} must be ≥ 1, got {val}")
    torch.set_num_threads(a.threads)
    print(f"{'variant':<10} {'s/iter':>8} {'collect':>8} {'update':>8}")
    for name, v in variants.items():
        r = time_variant(v, a.iterations, a.num_envs)
        print(f"{name:<10} {r['s_per_iteration']:>8.3f} {r['collect']:>8.3f} {r['update']:>8.3f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
