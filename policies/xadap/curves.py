"""PPO and APG learning curves of xadap's phase 1 on the same task, networks and validation flights
(`bench/apg_vs_ppo.py`).

Both train from `cfg.seed` (PPO: `training._make_runner`, APG: `apg_training`'s trainer); every `every`
iterations the actor flies the validation stream (`apg_training.validation_task`: deterministic actions, a
SeedSequence-derived seed disjoint from the training tasks' and from `eval/run.py`'s) and one row is kept:
algorithm, iteration, env-steps, training wall time (s, validation excluded), validation return, position
RMSE (m), heading RMSE (deg), success share. `write_curves` writes them as CSV, a PNG (return and RMSE against
env-steps and against wall time) and TensorBoard scalars (`validation/*` against env-steps, with the training
wall time as the event time).
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import torch

from diffquad.envs.task import QuadTask
from diffquad.optim.apg import APGConfig, APGTrainer, validate
from policies.xadap.apg_training import (
    APG_DEFAULTS,
    _networks,
    apg_inputs,
    saturation_penalty,
    training_task_config,
    validation_task,
)
from policies.xadap.step import task_spec
from policies.xadap.training import TrainConfig, _make_runner

FIELDS = ("algo", "iteration", "env_steps", "wall_s", "return", "rmse", "heading_deg", "success")


def _row(algo: str, it: int, steps: int, wall: float, actor, val_task_fn, val_steps: int) -> dict:
    was_training = actor.training
    actor.eval()
    v = validate(val_task_fn(), actor, val_steps)
    actor.train(was_training)
    return {"algo": algo, "iteration": it, "env_steps": steps, "wall_s": round(wall, 2), "return": v["return"],
            "rmse": v["rmse"], "heading_deg": v["heading_deg"], "success": v["success"]}


def _require_algo(cfg: TrainConfig, algo: str) -> None:
    if cfg.algo != algo:
        raise ValueError(f"the {algo.upper()} curve needs a TrainConfig with algo={algo!r}, got {cfg.algo!r}")


def ppo_curve(cfg: TrainConfig, every: int, val_task_fn, val_steps: int, log=print) -> list[dict]:
    """PPO for `cfg.iterations`, validated every `every` iterations (and before the first)."""
    _require_algo(cfg, "ppo")
    runner = _make_runner(cfg, None)
    actor = runner.alg.actor
    per_it = cfg.steps_per_env * cfg.num_envs
    rows = [_row("ppo", 0, 0, 0.0, actor, val_task_fn, val_steps)]
    done, wall = 0, 0.0
    while done < cfg.iterations:
        n = min(every, cfg.iterations - done)
        t0 = time.time()
        runner.learn(n, init_at_random_ep_len=(done == 0))
        wall += time.time() - t0
        done += n
        rows.append(_row("ppo", done, done * per_it, wall, actor, val_task_fn, val_steps))
        log(f"ppo {rows[-1]}")
    return rows


def apg_curve(cfg: TrainConfig, apg: APGConfig, every: int, val_task_fn, val_steps: int, log=print) -> list[dict]:
    """APG for `cfg.iterations`, validated every `every` iterations (and before the first)."""
    _require_algo(cfg, "apg")
    t0 = time.time()
    _, actor, critic = _networks(cfg)
    task = QuadTask(training_task_config(cfg), task_spec(cfg.outer_loop(), cfg.commands()))

    def observe(obs):
        actor.update_normalization(obs)
        critic.update_normalization(obs)

    wall = time.time() - t0
    rows = [_row("apg", 0, 0, 0.0, actor, val_task_fn, val_steps)]  # the networks PPO starts from
    t0 = time.time()
    observe(task.observations())
    trainer = APGTrainer(task, actor, critic, apg, observe=observe, inputs=apg_inputs(cfg),
                         penalty=saturation_penalty(cfg.apg_saturation_penalty))
    wall += time.time() - t0
    while trainer.iteration < cfg.iterations:
        t0 = time.time()
        for _ in range(min(every, cfg.iterations - trainer.iteration)):
            trainer.step(cfg.iterations)
        wall += time.time() - t0
        rows.append(_row("apg", trainer.iteration, trainer.env_steps, wall, actor, val_task_fn, val_steps))
        log(f"apg {rows[-1]}")
    return rows


def reach(rows: list[dict], target: float) -> dict | None:
    """The first row whose validation return is ≥ target (None if none)."""
    return next((r for r in rows if r["return"] >= target), None)


def compare(ppo: TrainConfig, apg_cfg: TrainConfig, apg: APGConfig = APG_DEFAULTS, ppo_every: int = 25,
            apg_every: int = 5, val_envs: int = 128, val_steps: int = 300, log=print) -> dict:
    """Both curves and where APG first reaches PPO's final validation return (env-steps and wall-time ratios)."""
    # the same validation flights (seed stream of ppo.seed) observed as each algorithm trains (ΔΩ or not)
    torch.manual_seed(ppo.seed)
    rows_apg = apg_curve(apg_cfg, apg, apg_every, lambda: validation_task(apg_cfg, val_envs), val_steps, log)
    rows_ppo = ppo_curve(ppo, ppo_every, lambda: validation_task(ppo, val_envs), val_steps, log)
    final = rows_ppo[-1]
    hit = reach(rows_apg, final["return"])
    out = {"ppo_final": final, "apg_final": rows_apg[-1], "apg_reaches_ppo_final": hit}
    if hit is not None and hit["env_steps"] > 0:
        out["env_step_ratio"] = final["env_steps"] / hit["env_steps"]
        out["wall_ratio"] = final["wall_s"] / max(hit["wall_s"], 1e-9)
    return {"rows": rows_ppo + rows_apg, "summary": out}


def write_curves(rows: list[dict], out: Path) -> list[Path]:
    """curves.csv, curves.png and TensorBoard logs (out/tb/<algo>) of the rows; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from torch.utils.tensorboard import SummaryWriter

    out.mkdir(parents=True, exist_ok=True)
    with open(out / "curves.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for algo in ("ppo", "apg"):
        rs = [r for r in rows if r["algo"] == algo]
        for i, (y, label) in enumerate((("return", "validation return"), ("rmse", "validation RMSE [m]"))):
            for j, (x, xl) in enumerate((("env_steps", "env-steps"), ("wall_s", "training wall time [s]"))):
                pts = [r for r in rs if r[x] > 0 or x == "wall_s"]  # log env-steps: the start is the wall plot's
                axes[i][j].plot([r[x] for r in pts], [r[y] for r in pts], "o-", label=algo.upper())
                axes[i][j].set_xlabel(xl)
                axes[i][j].set_ylabel(label)
                axes[i][j].set_xscale("log" if x == "env_steps" else "linear")
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=110)
    plt.close(fig)
    start = time.time()
    for algo in ("ppo", "apg"):
        writer = SummaryWriter(str(out / "tb" / algo))
        for r in (r for r in rows if r["algo"] == algo):
            for k in ("return", "rmse", "heading_deg", "success"):
                writer.add_scalar(f"validation/{k}", r[k], r["env_steps"], walltime=start + r["wall_s"])
        writer.close()
    return [out / "curves.csv", out / "curves.png", out / "tb"]


__all__ = ["FIELDS", "apg_curve", "compare", "ppo_curve", "reach", "write_curves"]
