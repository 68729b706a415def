"""xadap's phase 1 by analytic policy gradients (`python train/xadap.py --algo apg`): the glue between
`diffquad.optim.apg` (the generic SHAC-style trainer) and xadap's networks and files.

The networks are PPO's (`training._make_runner`: `XAdapActor` on groups policy+priv, the same privileged
latent; the critic MLP on policy+priv+critic, here the SHAC critic), on the same task (observation,
randomisation, commander, reward values: `TrainConfig`'s; the reward kernels' gradient floored,
`APG_GRAD_FLOOR`). The actor acts deterministically (its Gaussian's mean); the running observation
normalisers of both networks are updated from every window's observations, as PPO's runner does from its
rollouts. Phase 1 writes `DIR/phase1/model_<it>.pt` in the rsl-rl runner format
(so phase 2 and `load_phase1_actor` read it unchanged) with the APG optimiser state, the iteration count and
the task's seed under the key "apg" (what --resume continues from), every `save_interval` iterations and at
the end; TensorBoard logs `apg/*` and `perf/env_steps_per_s` in DIR/phase1, and the run's validation
(`validation_task`: a seed stream of its own, SeedSequence-derived, disjoint from the training tasks' and from
`eval/run.py`'s trials) at the end.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import torch

from diffquad.envs.task import QuadTask, TaskConfig
from diffquad.evaluation import run_guard
from diffquad.optim.apg import APGConfig, APGTrainer, scale_grad, validate
from diffquad.optim.streams import stream_seed
from policies.xadap.interface import MIX, OBS_DIM
from policies.xadap.step import task_spec
from policies.xadap.training import (
    ALGO_DEFAULTS,
    TrainConfig,
    _make_runner,
    latest_runner_checkpoint,
    load_latest,
    task_config,
)

#: `--algo apg`'s default envs and iterations (`training.ALGO_DEFAULTS`; chosen on the validation streams)
APG_NUM_ENVS, APG_ITERATIONS = ALGO_DEFAULTS["apg"]["num_envs"], ALGO_DEFAULTS["apg"]["iterations"]
#: `--algo apg`'s SHAC settings (`APGConfig` with a larger actor step: 5e-3 reached the 1e-3 step's validation
#: return of 60 windows in 20; both steps fall linearly to 0 over the run)
APG_DEFAULTS = APGConfig(actor_lr=5e-3, linear_lr=True)
#: `RewardWeights.grad_floor` of the training task (the reward values are PPO's; only their gradient differs):
#: without it the exp(−|Ω_z − Ω_z,cmd| / 0.5) term's gradient vanished once the yaw rate was off by a few rad/s,
#: and a run could end with its heading lost
APG_GRAD_FLOOR = 0.2
#: ΔΩ's columns in the "policy" group (`interface.policy_observation`: its last 3)
RATE_CHANGE_COLUMNS = (OBS_DIM - 3, OBS_DIM)
#: iterations between phase-1 checkpoints
APG_SAVE_INTERVAL = 10
#: the validation flight at the end of phase 1: envs (at most the training's), periods
VALIDATION_ENVS = 128
VALIDATION_STEPS = 300


def validation_task(cfg: TrainConfig, num_envs: int = VALIDATION_ENVS) -> QuadTask:
    """The task of the validation flights: `cfg`'s task with a seed of its own stream ("apg-validation")."""
    tc = dataclasses.replace(task_config(cfg, num_envs), seed=stream_seed(cfg.seed, "apg-validation"))
    return QuadTask(tc, task_spec(cfg.outer_loop(), cfg.commands()))


def training_task_config(cfg: TrainConfig, seed_offset: int = 0) -> TaskConfig:
    """PPO's task of `cfg` (`task_config`) with the reward gradient floor `APG_GRAD_FLOOR`."""
    tc = task_config(cfg, cfg.num_envs, seed_offset=seed_offset)
    return dataclasses.replace(tc, rewards=dataclasses.replace(tc.rewards, grad_floor=APG_GRAD_FLOOR))


def rate_change_inputs(factor: float):
    """The trainer's `inputs` map (`APGTrainer`): the ΔΩ columns of the "policy" group with their gradient into
    the state × `factor` (0: held as data; the weights' gradient on ΔΩ is kept). ΔΩ = Ω_k − Ω_k−1 over one
    10-ms period is divided by its running standard deviation in the networks' normalisers (0.13-0.33 rad/s at
    the start of a run, Ω's 3-4 rad/s): its path back into the state carries 10-30× the gain of Ω's. Held as
    data (`TrainConfig.apg_rate_change_grad` 0, the default), one seed of three learned with ΔΩ observed, all
    three with `saturation_penalty` besides (docs/apg.md)."""
    if not 0.0 <= factor <= 1.0:
        raise ValueError(f"the ΔΩ gradient factor must be in [0, 1], got {factor!r}")
    a, b = RATE_CHANGE_COLUMNS

    def inputs(obs: dict) -> dict:
        x = obs["policy"]
        return {**obs, "policy": torch.cat((x[:, :a], scale_grad(x[:, a:b], factor), x[:, b:]), -1)}

    return inputs


def saturation_penalty(weight: float):
    """The trainer's `penalty` (`APGTrainer`): weight · Σ_rotors max(|a| − 1, 0)² of the per-rotor actions
    a = MIX u before their clip to [−1, 1] (`interface.MIX`): where the clip binds (a rotor cut at a = −1 or
    at ω_max) the task passes no gradient, this cost does. None for weight 0."""
    if not weight >= 0.0:
        raise ValueError(f"the saturation penalty weight must be ≥ 0, got {weight!r}")
    if weight == 0.0:
        return None

    def penalty(u: torch.Tensor) -> torch.Tensor:
        a = u @ torch.tensor(MIX, dtype=u.dtype, device=u.device).T
        return weight * ((a.abs() - 1.0).clamp_min(0.0) ** 2).sum(-1)

    return penalty


def apg_inputs(cfg: TrainConfig):
    """The trainer's `inputs` map of a run of `cfg`: `rate_change_inputs(cfg.apg_rate_change_grad)` when it
    observes ΔΩ (`cfg.rate_change_obs`), else None."""
    return rate_change_inputs(cfg.apg_rate_change_grad) if cfg.rate_change_obs else None


def _networks(cfg: TrainConfig):
    """The PPO runner's actor and critic (hover bias set), from a runner whose 8-env task is never stepped."""
    runner = _make_runner(dataclasses.replace(cfg, compile_sim=False), None, num_envs=8)
    return runner, runner.alg.actor, runner.alg.critic


def _resume_state(runner, folder: Path, log) -> dict:
    """Load the latest checkpoint into the runner's networks; its "apg" state (ValueError if it has none)."""
    last = load_latest(runner, folder, log)
    saved = torch.load(last, map_location="cpu", weights_only=False)
    if "apg" not in saved:
        raise ValueError(f"{str(last)!r} was written by PPO, not --algo apg: continue that run with --algo ppo")
    log(f"phase 1 (apg): resumed {last.name} at iteration {saved['apg']['trainer']['iteration']}")
    return saved["apg"]


def _save(runner, trainer: APGTrainer, folder: Path, seed_offset: int) -> Path:
    saved = runner.alg.save()
    saved["iter"] = trainer.iteration
    saved["infos"] = None
    saved["apg"] = {"trainer": trainer.state_dict(), "seed_offset": seed_offset}
    path = folder / f"model_{trainer.iteration}.pt"
    run_guard.atomic_torch_save(saved, path)
    return path


def _log_row(writer, row: dict, rate: float) -> None:
    for k in ("actor_loss", "grad_norm", "critic_loss", "mean_reward", "terminations"):
        if row[k] is not None:
            writer.add_scalar(f"apg/{k}", row[k], row["env_steps"])
    writer.add_scalar("perf/env_steps_per_s", rate, row["env_steps"])


def _iterate(trainer: APGTrainer, runner, total: int, folder: Path, offset: int, writer, log,
             save_interval: int) -> None:
    """Windows up to `total` iterations, logging and saving; a signal ends the window in flight, then saves."""
    t0, steps0 = time.time(), trainer.env_steps
    with run_guard.deferred():
        while trainer.iteration < total:
            row = trainer.step(total)
            rate = (trainer.env_steps - steps0) / max(time.time() - t0, 1e-9)
            _log_row(writer, row, rate)
            it = trainer.iteration
            if it % 5 == 0 or it == total:
                log(f"phase 1 (apg): iteration {it}/{total}  mean reward {row['mean_reward']:.3f}  "
                    f"grad norm {row['grad_norm']:.2f}  critic loss {row['critic_loss']:.3f}  {rate:,.0f} env-steps/s")
            if it % save_interval == 0 or it == total:
                _save(runner, trainer, folder, offset)
            if run_guard.requested() is not None:
                path = _save(runner, trainer, folder, offset)
                writer.close()
                raise run_guard.Interrupted(f"phase 1 saved {path} (iteration {it} of {total}); continue with --resume")


def train_phase1_apg(cfg: TrainConfig, out: Path, resume: bool = False, log=print,
                     apg: APGConfig | None = None, save_interval: int = APG_SAVE_INTERVAL) -> dict:
    """APG to `cfg.iterations` total iterations of `cfg.num_envs` envs (continuing the latest checkpoint with
    `resume`); returns the phase's numbers (as `train_phase1`'s, with the validation flight's). The ΔΩ inputs'
    gradient factor and the saturation penalty's weight are `cfg.apg_rate_change_grad` and
    `cfg.apg_saturation_penalty`."""
    from torch.utils.tensorboard import SummaryWriter

    t_begin = time.time()
    apg = APG_DEFAULTS if apg is None else apg
    folder = Path(out) / "phase1"
    folder.mkdir(parents=True, exist_ok=True)
    last = latest_runner_checkpoint(folder)
    if last is not None and not resume:
        raise ValueError(f"{str(folder)!r} already holds {last.name} of an earlier run: continue it with --resume, "
                         "or train into a new --out")
    runner, actor, critic = _networks(cfg)
    state = _resume_state(runner, folder, log) if last is not None else None
    # a resumed run's task starts from new draws: its seed moves on by the iterations done
    offset = 0 if state is None else state["seed_offset"] + 7919 * (state["trainer"]["iteration"] + 1)
    task = QuadTask(training_task_config(cfg, seed_offset=offset), task_spec(cfg.outer_loop(), cfg.commands()))
    actor.train()
    critic.train()

    def observe(obs):
        actor.update_normalization(obs)
        critic.update_normalization(obs)

    observe(task.observations())
    trainer = APGTrainer(task, actor, critic, dataclasses.replace(apg, random_start=apg.random_start and state is None),
                         observe=observe, inputs=apg_inputs(cfg), penalty=saturation_penalty(cfg.apg_saturation_penalty))
    if state is not None:
        trainer.load_state_dict(state["trainer"])
    start, steps0 = trainer.iteration, trainer.env_steps
    writer = SummaryWriter(str(folder), flush_secs=10)
    t0 = time.time()
    _iterate(trainer, runner, cfg.iterations, folder, offset, writer, log, save_interval)
    loop = time.time() - t0
    actor.eval()
    val = validate(validation_task(cfg, min(VALIDATION_ENVS, cfg.num_envs)), actor, VALIDATION_STEPS)
    writer.add_scalar("validation/return", val["return"], trainer.env_steps)
    writer.add_scalar("validation/rmse", val["rmse"], trainer.env_steps)
    writer.close()
    log(f"phase 1 (apg): validation return {val['return']:.2f}  RMSE {val['rmse']:.3f} m  "
        f"success {val['success']:.2f}")
    steps, wall = trainer.env_steps - steps0, time.time() - t_begin
    return {"algo": "apg", "iterations": trainer.iteration - start, "total_iterations": cfg.iterations,
            "env_steps": steps, "wall_s": round(wall, 1), "windows_s": round(loop, 1),
            "env_steps_per_s": round(steps / loop, 1) if loop > 0 else None,
            "num_envs": cfg.num_envs, "processes": 1, "horizon": apg.horizon, "validation": val,
            "apg": dataclasses.asdict(apg),
            "rate_change_grad": cfg.apg_rate_change_grad if cfg.rate_change_obs else None,
            "saturation_penalty": cfg.apg_saturation_penalty}


__all__ = ["APG_DEFAULTS", "APG_GRAD_FLOOR", "APG_ITERATIONS", "APG_NUM_ENVS", "APG_SAVE_INTERVAL", "RATE_CHANGE_COLUMNS", "VALIDATION_ENVS", "VALIDATION_STEPS",
           "apg_inputs", "rate_change_inputs", "saturation_penalty", "train_phase1_apg", "training_task_config",
           "validation_task"]
