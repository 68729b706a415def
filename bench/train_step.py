"""Time of one PPO iteration of xadap's phase 1 (the default `python train/xadap.py` task and networks).

One warm-up iteration (it compiles the simulator), then `--iterations` timed ones; prints per iteration the
wall seconds, the process CPU seconds and the CPU seconds inside the task's step (`RslRlVecEnv.step`), and
their medians. CPU seconds are what to compare on a shared machine (another job slows the wall time down,
not this process's CPU time). `--profile` adds the task step's `cProfile` (eager simulator, 160 steps).

    python bench/train_step.py                    # 1024 envs, 1 thread, compiled simulator, 5 iterations
    python bench/train_step.py --no-compile_sim --profile
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import io
import pstats
import statistics
import time

import torch


def main(argv: list[str] | None = None) -> int:
    from policies.xadap.training import ALGO_DEFAULTS, TrainConfig, _make_runner

    ap = argparse.ArgumentParser(prog="bench/train_step.py", description=__doc__.splitlines()[0])
    ap.add_argument("--num_envs", type=int, default=ALGO_DEFAULTS["ppo"]["num_envs"], help="PPO's envs (default: its default)")
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--compile_sim", action=argparse.BooleanOptionalAction, default=TrainConfig.compile_sim)
    ap.add_argument("--profile", action="store_true", help="also profile 160 task steps (cProfile, cumulative)")
    a = ap.parse_args(argv)
    if a.num_envs < 1 or a.iterations < 1 or a.threads < 1:
        ap.error(f"--num_envs, --iterations and --threads must be ≥ 1, got {a.num_envs}, {a.iterations}, {a.threads}")
    torch.set_num_threads(a.threads)
    quiet = contextlib.redirect_stdout(io.StringIO())
    with quiet:
        runner = _make_runner(TrainConfig(algo="ppo", num_envs=a.num_envs, compile_sim=a.compile_sim), None)
    env, task_cpu = runner.env, [0.0]
    step = env.step

    def timed_step(actions):
        c = time.process_time()
        out = step(actions)
        task_cpu[0] += time.process_time() - c
        return out

    env.step = timed_step
    with contextlib.redirect_stdout(io.StringIO()):
        runner.learn(1, init_at_random_ep_len=True)
    rows = []
    for _ in range(a.iterations):
        task_cpu[0] = 0.0
        w, c = time.perf_counter(), time.process_time()
        with contextlib.redirect_stdout(io.StringIO()):
            runner.learn(1)
        rows.append((time.perf_counter() - w, time.process_time() - c, task_cpu[0]))
    print(f"{a.num_envs} envs, {a.threads} thread(s), simulator {'compiled' if a.compile_sim else 'eager'}")
    print("| iteration | wall s | CPU s | task-step CPU s |\n|---:|---:|---:|---:|")
    for i, (w, c, t) in enumerate(rows):
        print(f"| {i + 1} | {w:.2f} | {c:.2f} | {t:.3f} |")
    med = [statistics.median(r[k] for r in rows) for k in range(3)]
    print(f"| median | {med[0]:.2f} | {med[1]:.2f} | {med[2]:.3f} |")
    if a.profile:
        actions = torch.full((env.num_envs, env.num_actions), -0.4)
        pr = cProfile.Profile()
        with torch.inference_mode():  # as the runner collects (its buffers are inference tensors)
            pr.enable()
            for _ in range(160):
                step(actions)
            pr.disable()
        pstats.Stats(pr).sort_stats("cumulative").print_stats(30)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
