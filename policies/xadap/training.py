"""Training of xadap: phase 1 with the privileged latent (`TrainConfig.algo`: analytic policy gradients, the
default, in `policies.xadap.apg_training`, or rsl-rl's PPO here), phase 2 the adaptation module.

Layout of an output folder DIR:
  DIR/phase1/   runner checkpoints `model_<it>.pt` (rsl-rl's format) and TensorBoard logs
  DIR/phase2/   `adaptation.pt` (resumable state) and TensorBoard logs (`adaptation/loss`,
                `adaptation/position_error`, `perf/env_steps_per_s`)
  DIR/xadap.pt  the deployable policy (same format as the shipped `policies/checkpoints/xadap.pt`)
  DIR/summary.json  iterations, env-steps, env-steps/s and wall time per phase
Phase 1 (PPO): actor = `XAdapActor` on groups policy+priv, critic MLP on policy+priv+critic. Phase 2 (RMA):
`policies.xadap.phase2`. Both resume from their files and keep their progress on SIGINT/SIGTERM (`run_guard`;
then `Interrupted`). Every file is written atomically.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from diffquad.envs.randomization import DisturbanceMix, VehicleFamily
from diffquad.envs.task import QuadTask, RewardWeights, TaskConfig
from diffquad.evaluation import run_guard
from diffquad.evaluation.results import atomic_write_text
from policies.xadap.checkpoint import provenance, save_policy
from policies.xadap.checks import require_int, require_number, require_widths
from policies.xadap.outer_loop import TiltPrioritizedLoop
from policies.xadap.runner_files import atomic_runner_save, latest_runner_checkpoint, load_latest, runner_checkpoints
from policies.xadap.step import CommandConfig, task_spec

#: initial output bias of the actor: the hover action of a vehicle with thrust-to-weight ≈ 3.3
HOVER_ACTION_GUESS = -0.4
#: phase 1's algorithms: analytic policy gradients through the closed loop (`apg_training`) or rsl-rl's PPO
ALGOS = ("apg", "ppo")
#: per algorithm, the values of the `TrainConfig` fields left at None: APG's 80 windows of 256 envs with one
#: 64-wide hidden layer, 8 adaptation channels, the latent every 10 periods, 3000 phase-2 steps and T/W 1.8-5
#: (chosen on "xadap-validation", docs/xadap.md); PPO's 400 iterations of 1024 envs × 16 steps with the
#: 128 × 128 networks it was measured with
ALGO_DEFAULTS = {
    "apg": {"num_envs": 256, "iterations": 80, "head_hidden": (64,), "state_hidden": (64,), "adaptation_channels": 8,
            "latent_every": 10, "adaptation_steps": 3000, "thrust_to_weight": (1.8, 5.0)},
    "ppo": {"num_envs": 1024, "iterations": 400, "head_hidden": (128, 128), "state_hidden": (128, 128),
            "adaptation_channels": 16, "latent_every": 5, "adaptation_steps": 1500, "thrust_to_weight": (2.0, 5.0)},
}


@dataclass(frozen=True)
class TrainConfig:
    """Defaults of `python train/xadap.py` and of `train()` (one set: the CLI's defaults are these fields).
    Fields left at None become `ALGO_DEFAULTS[algo]`'s on construction (so `dataclasses.replace(cfg, algo=...)`
    keeps the values already resolved: give them anew)."""

    #: phase 1's algorithm (`ALGOS`; `--algo`)
    algo: str = "apg"
    num_envs: int | None = None
    #: with 3 PPO epochs a PPO iteration costs ≈ 1.0 s at 1024 envs on 2 cores (docs/benchmarks.md)
    iterations: int | None = None
    steps_per_env: int = 16
    adaptation_steps: int | None = None
    adaptation_envs: int = 512
    adaptation_batch: int = 256
    adaptation_lr: float = 1e-3
    history: int = 50
    #: the adaptation latent's refresh period (control periods), in phase 2 and deployed (`--latent_every`)
    latent_every: int | None = None
    seed: int = 0
    device: str = "cpu"
    save_interval: int = 50
    learning_rate: float = 1e-3
    init_std: float = 0.1
    entropy_coef: float = 0.002
    #: the deployed networks' sizes (`--head_hidden`, `--state_hidden`, `--channels`: the adaptation encoder's
    #: embedding and Conv1d channels)
    head_hidden: tuple[int, ...] | None = None
    state_hidden: tuple[int, ...] | None = None
    adaptation_channels: int | None = None
    critic_hidden: tuple[int, ...] = (128, 128)
    #: per-episode multiplier range of the 50 rad/s motor noise (default: `DisturbanceMix`'s)
    motor_noise_gain: tuple[float, float] = DisturbanceMix.motor_noise_gain
    #: the vehicle family's thrust-to-weight range (`VehicleFamily.thrust_to_weight`; `--thrust_to_weight LO HI`)
    thrust_to_weight: tuple[float, float] | None = None
    #: share of episodes with a horizontal mean wind, and whether it carries Dryden gusts (`EpisodeWind`;
    #: off by default: wind in training cost precision at this budget, docs/xadap.md)
    wind_prob: float = DisturbanceMix.wind_prob
    wind_gusts: bool = DisturbanceMix.wind_gusts
    #: step phase 1's simulator through torch.compile (eager where compiling fails); off: with a fresh cache its
    #: first iterations cost 14-180 s each on 2 loaded cores (docs/benchmarks.md), more than it saves
    compile_sim: bool = False
    #: ΔΩ among the policy's inputs (`CommandConfig.rate_change`; both algorithms): the policy learns from it to
    #: damp its own attitude on slow motors (what a deployed rate damping patched)
    rate_change_obs: bool = True
    #: `--algo apg` only: the gradient factor of the ΔΩ inputs on their way back into the state
    #: (`apg_training.rate_change_inputs`; 0: held as data, their values and the weights' gradient unchanged)
    apg_rate_change_grad: float = 0.0
    #: `--algo apg` only: the weight of `apg_training.saturation_penalty` in the actor loss (0: none; with it 1
    #: all three seeds learned on "apg-validation", docs/apg.md)
    apg_saturation_penalty: float = 1.0
    #: PPO's passes over each rollout and mini-batches per pass (3 epochs: half 5's cost; docs/benchmarks.md)
    learning_epochs: int = 3
    mini_batches: int = 4
    #: the outer loop's heading integral k_ψ (1/s², `TiltPrioritizedLoop.yaw_integral_gain`; 0: none), trained and
    #: deployed; `--heading_integral` (docs/xadap.md, "PPO": not the default)
    yaw_integral_gain: float = 0.0
    #: the reward's yaw-rate term (`RewardWeights.yaw_rate`, `yaw_rate_scale` rad/s); `--yaw_rate_reward W SCALE`
    yaw_rate_reward: float = RewardWeights.yaw_rate
    yaw_rate_reward_scale: float = RewardWeights.yaw_rate_scale

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; allowed: {', '.join(ALGOS)}")
        for name, value in ALGO_DEFAULTS[self.algo].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        for name in ("num_envs", "iterations", "steps_per_env", "adaptation_steps", "adaptation_envs",
                     "adaptation_batch", "save_interval", "latent_every", "history", "learning_epochs",
                     "mini_batches", "adaptation_channels"):
            require_int(name, getattr(self, name))
        require_int("seed", self.seed, low=0)
        for name in ("head_hidden", "state_hidden", "critic_hidden"):
            require_widths(name, getattr(self, name))
        self.disturbance_mix()  # validates the ranges
        self.vehicles()
        self.outer_loop()  # the heading integral's gain
        require_number("yaw_rate_reward", self.yaw_rate_reward)
        require_number("yaw_rate_reward_scale", self.yaw_rate_reward_scale, positive=True, unit="rad/s")
        require_number("apg_rate_change_grad", self.apg_rate_change_grad, high=1.0)
        require_number("apg_saturation_penalty", self.apg_saturation_penalty)
        if self.wind_gusts and not self.wind_prob > 0:
            raise ValueError(f"wind_gusts gives the training's wind gusts, but wind_prob is {self.wind_prob!r}: "
                             "no episode has wind (give wind_prob > 0, e.g. --wind_prob 0.3)")

    def outer_loop(self) -> TiltPrioritizedLoop:
        """The outer loop the task trains with and DIR/xadap.pt deploys (one object for both)."""
        return TiltPrioritizedLoop(yaw_integral_gain=float(self.yaw_integral_gain))

    def rewards(self) -> RewardWeights:
        """The training task's reward: `RewardWeights`' defaults with this config's yaw-rate term."""
        return RewardWeights(yaw_rate=float(self.yaw_rate_reward), yaw_rate_scale=float(self.yaw_rate_reward_scale))

    def commands(self) -> CommandConfig:
        """The command hold and observation filter the task trains with and DIR/xadap.pt deploys."""
        return CommandConfig(rate_change=self.rate_change_obs)

    def vehicles(self) -> VehicleFamily:
        """The training task's `VehicleFamily`: its defaults with this config's thrust-to-weight range."""
        return VehicleFamily(thrust_to_weight=tuple(float(x) for x in self.thrust_to_weight))

    def disturbance_mix(self) -> DisturbanceMix:
        """The training task's `DisturbanceMix`: its defaults with this config's noise and wind fields."""
        return DisturbanceMix(motor_noise_gain=tuple(self.motor_noise_gain), wind_prob=float(self.wind_prob),
                              wind_gusts=bool(self.wind_gusts))


#: the TrainConfig fields a continued run (--resume, or phase 2 alone) takes from the run's summary.json: the
#: network shapes and the task; a field the summary lacks (a run older than the field) has the value given here
RUN_FIELDS = {"head_hidden": (128, 128), "state_hidden": (128, 128), "critic_hidden": None, "adaptation_channels": 16,
              "latent_every": 5, "motor_noise_gain": (1.0, 1.0), "thrust_to_weight": (2.0, 5.0),
              "wind_prob": 0.0, "wind_gusts": False, "rate_change_obs": True, "yaw_integral_gain": 0.0,
              "yaw_rate_reward": RewardWeights.yaw_rate, "yaw_rate_reward_scale": RewardWeights.yaw_rate_scale,
              "apg_rate_change_grad": 0.0, "apg_saturation_penalty": 0.0}


def continued_config(cfg: TrainConfig, saved: dict) -> TrainConfig:
    """`cfg` with the `RUN_FIELDS` of a run's saved config (its summary.json "config"); None = keep cfg's."""
    kept = {k: saved[k] if k in saved else old for k, old in RUN_FIELDS.items()}
    return dataclasses.replace(cfg, **{k: tuple(v) if isinstance(v, (list, tuple)) else v
                                       for k, v in kept.items() if v is not None})


def ppo_config(cfg: TrainConfig) -> dict:
    """The rsl-rl OnPolicyRunner configuration (a fresh dict: the runner mutates it)."""
    return {
        "num_steps_per_env": cfg.steps_per_env,
        "save_interval": cfg.save_interval,
        "obs_groups": {"actor": ["policy", "priv"], "critic": ["policy", "priv", "critic"]},
        "actor": {
            "class_name": "policies.xadap.actor:XAdapActor", "hidden_dims": list(cfg.head_hidden),
            "state_hidden": list(cfg.state_hidden), "activation": "tanh",
            "obs_normalization": True,
            "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": cfg.init_std, "std_type": "log"},
        },
        "critic": {"class_name": "MLPModel", "hidden_dims": list(cfg.critic_hidden), "activation": "tanh",
                   "obs_normalization": True},
        "algorithm": {
            "class_name": "PPO", "learning_rate": cfg.learning_rate, "num_learning_epochs": cfg.learning_epochs,
            "num_mini_batches": cfg.mini_batches,
            "gamma": 0.99, "lam": 0.95, "entropy_coef": cfg.entropy_coef, "clip_param": 0.2, "desired_kl": 0.01,
            "schedule": "adaptive", "max_grad_norm": 1.0, "value_loss_coef": 1.0, "use_clipped_value_loss": True,
        },
        "logger": "tensorboard",
        "check_for_nan": True,
    }


def task_config(cfg: TrainConfig, num_envs: int, history: int = 0, seed_offset: int = 0,
                compile: bool = False) -> TaskConfig:
    return TaskConfig(num_envs=num_envs, history=history, seed=cfg.seed + seed_offset, device=cfg.device,
                      disturbances=cfg.disturbance_mix(), compile=compile, rewards=cfg.rewards(),
                      vehicles=cfg.vehicles())


def distributed_device(device: str, environ=None) -> tuple[str, int, int]:
    """(device, global rank, world size) of this process. Alone: `device` unchanged, rank 0 of 1. Under torchrun
    (WORLD_SIZE > 1) rsl-rl trains one GPU per process over NCCL, so the device must be "cuda" or
    "cuda:<LOCAL_RANK>" and becomes the latter; anything else is a ValueError that says so."""
    env = os.environ if environ is None else environ
    world = int(env.get("WORLD_SIZE", "1"))
    if world <= 1:
        return device, 0, 1
    rank, local = int(env.get("RANK", "0")), int(env.get("LOCAL_RANK", "0"))
    own = f"cuda:{local}"
    if device not in ("cuda", own):
        raise ValueError(f"--device {device!r} under torchrun (WORLD_SIZE={world}): every process trains on its own "
                         f"GPU (this one: {own}), so give --device cuda; rsl-rl's multi-process training runs over "
                         "NCCL, on CUDA only")
    return own, rank, world


#: seed offset of each torchrun rank's task (rank r draws its vehicles and disturbances from seed + r · this)
RANK_SEED_STRIDE = 1009


def _make_runner(cfg: TrainConfig, log_dir: str | None, num_envs: int | None = None, task: TaskConfig | None = None,
                 rank: int = 0):
    """An rsl-rl OnPolicyRunner on the xadap task (`task`: another task config, e.g. for tests). The networks
    start from `cfg.seed` on every rank; the task of rank r from seed + r · RANK_SEED_STRIDE."""
    from rsl_rl.runners import OnPolicyRunner

    from diffquad.envs.rsl_rl_env import RslRlVecEnv

    torch.manual_seed(cfg.seed)
    task = task or task_config(cfg, num_envs or cfg.num_envs, seed_offset=rank * RANK_SEED_STRIDE,
                               compile=cfg.compile_sim)
    env = RslRlVecEnv(QuadTask(task, task_spec(cfg.outer_loop(), cfg.commands())))
    runner = OnPolicyRunner(env, copy.deepcopy(ppo_config(cfg)), log_dir=log_dir, device=cfg.device)
    runner.save = atomic_runner_save(runner)
    with torch.no_grad():  # collective near hover of a mid-range vehicle (a = 2/(T/W) − 1 ≈ −0.4), not at 0
        runner.alg.actor.mlp[-1].bias.zero_()
        runner.alg.actor.mlp[-1].bias[0] = HOVER_ACTION_GUESS
    return runner


def train_phase1(cfg: TrainConfig, out: Path, resume: bool = False, log=print, rank: int = 0,
                 world_size: int = 1) -> dict:
    """PPO to `cfg.iterations` total iterations (continuing the latest checkpoint with `resume`); `rank`: this
    process's torchrun rank of `world_size` (rsl-rl averages the gradients and lets rank 0 alone write; the
    env-steps counted are every process's)."""
    folder = out / "phase1"
    folder.mkdir(parents=True, exist_ok=True)
    last = latest_runner_checkpoint(folder)
    if last is not None and not resume:  # phase 2 takes the latest checkpoint: two runs must not share a folder
        raise ValueError(f"{str(folder)!r} already holds {last.name} of an earlier run: continue it with --resume, "
                         "or train into a new --out")
    runner = _make_runner(cfg, str(folder), rank=rank)
    done = 0
    if last is not None:
        last = load_latest(runner, folder, log)
        done = runner.current_learning_iteration + 1  # model_<it>.pt is saved after iteration it
        runner.current_learning_iteration = done
        log(f"phase 1: resumed {last.name} at iteration {done}")
    todo = max(cfg.iterations - done, 0)
    t0 = time.time()
    if todo:
        _stop_after_iteration_on_signal(runner, folder, cfg.iterations, rank)
        with run_guard.deferred():  # a signal ends the iteration in flight, then saves (see the hook)
            runner.learn(todo, init_at_random_ep_len=(done == 0))
    wall = time.time() - t0
    if world_size > 1 and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()  # phase 2 runs on rank 0 alone
    steps = todo * cfg.steps_per_env * cfg.num_envs * world_size
    return {"algo": "ppo", "iterations": todo, "total_iterations": cfg.iterations, "env_steps": steps,
            "wall_s": round(wall, 1), "env_steps_per_s": round(steps / wall, 1) if wall > 0 else None,
            "num_envs": cfg.num_envs, "processes": world_size}


def _stop_after_iteration_on_signal(runner, folder: Path, total: int, rank: int) -> None:
    """After every PPO iteration (rsl-rl logs it once the update is done), a pending SIGINT/SIGTERM saves
    model_<it>.pt of that iteration (rank 0) and raises `run_guard.Interrupted`: --resume loses nothing."""
    log_iteration = runner.logger.log

    def log_then_check(*args, **kw):
        log_iteration(*args, **kw)
        if run_guard.requested() is None:
            return
        it = runner.current_learning_iteration
        if rank:
            raise run_guard.Interrupted(f"phase 1 stopped after iteration {it + 1} (rank {rank})")
        path = folder / f"model_{it}.pt"
        runner.save(str(path))
        if runner.logger.writer is not None:
            runner.logger.stop_logging_writer()
        raise run_guard.Interrupted(f"phase 1 saved {path} (iteration {it + 1} of {total}); continue with --resume")

    runner.logger.log = log_then_check


@contextlib.contextmanager
def _one_process():
    """rsl-rl's runner joins torchrun's process group when WORLD_SIZE > 1: loading the phase-1 actor (and phase 2,
    which rank 0 runs alone) must not."""
    saved = os.environ.pop("WORLD_SIZE", None)
    try:
        yield
    finally:
        if saved is not None:
            os.environ["WORLD_SIZE"] = saved


def load_phase1_actor(cfg: TrainConfig, out: Path):
    """The trained phase-1 actor (eval mode) from the latest runner checkpoint in out/phase1."""
    if latest_runner_checkpoint(out / "phase1") is None:
        raise ValueError(f"no phase-1 checkpoint (model_<it>.pt) in {str(out / 'phase1')!r}: run phase 1 first")
    with _one_process():
        # a runner to load weights into: its task is never stepped, so it needs no compiled simulator
        runner = _make_runner(dataclasses.replace(cfg, compile_sim=False), None, num_envs=8)
    last = load_latest(runner, out / "phase1")
    actor = runner.alg.actor
    actor.eval()
    return actor, last


def save_deployable(path: Path, policy, cfg: TrainConfig, meta: dict) -> Path:
    """DIR/xadap.pt: the policy with exactly the training's deployment settings (outer loop, command hold,
    observation filter, latent refresh, control period)."""
    c = cfg.commands()
    return save_policy(path, policy, cfg.outer_loop(), TaskConfig().dt, meta, cfg.latent_every, c.command_every,
                       c.accel_cutoff_hz, c.rate_change)


def _run_summary(summary_file: Path, cfg: TrainConfig, phases, resume: bool, log):
    """(the run folder's summary so far, the config to train with: a continued run keeps its own sizes and
    task, phase 2 alone also the run's phase-1 algorithm and sizes); `ValueError` for a folder that is not a
    run's, a phase 1 already there without --resume or a resume of phase 1 with the other algo."""
    out = summary_file.parent
    try:
        summary = json.loads(summary_file.read_text()) if summary_file.is_file() else {}
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{str(summary_file)!r} cannot be read ({type(e).__name__}): is {str(out)!r} an xadap "
                         "run folder?") from None
    saved = summary.get("config") or {}
    run_algo = summary.get("algo", saved.get("algo", "ppo"))  # a run older than the field: PPO's
    if saved and resume and "1" in phases and run_algo != cfg.algo:
        raise ValueError(f"{str(out)!r} holds a phase 1 trained with --algo {run_algo}: continue it with that "
                         f"--algo, not {cfg.algo}")
    if saved and (resume or "1" not in phases):  # continue with the run's own sizes and task
        run_cfg = continued_config(cfg, saved)
        if "1" not in phases:  # phase 2 alone records the phase 1 it builds on
            run_cfg = dataclasses.replace(run_cfg, algo=run_algo, num_envs=saved.get("num_envs", cfg.num_envs),
                                          iterations=saved.get("iterations", cfg.iterations))
        if run_cfg != cfg:
            log(f"using the network sizes and task of the run in {str(out)!r}: "
                f"{ {k: getattr(run_cfg, k) for k in RUN_FIELDS} }")
            cfg = run_cfg
    last = latest_runner_checkpoint(out / "phase1")
    if "1" in phases and not resume and last is not None:  # before anything of that run is touched
        raise ValueError(f"{str(out / 'phase1')!r} already holds {last.name} of an earlier run: continue it with "
                         "--resume, or train into a new --out")
    return summary, cfg


def train(cfg: TrainConfig, out: Path, phases: tuple[str, ...] = ("1", "2"), resume: bool = False,
          export_to: Path | None = None, log=print, rank: int = 0, world_size: int = 1, apg=None,
          command: str | None = None) -> dict:
    """Run the requested phases into `out` and write out/xadap.pt (after phase 2) and out/summary.json;
    `command`: the command line to record in the file's meta.

    rank > 0 (a torchrun worker): phase 1 only, writing nothing (rank 0 writes, then runs phase 2 alone); returns {}.
    Phase 1 runs `cfg.algo`: "apg" (`policies.xadap.apg_training`, with `apg` its `APGConfig`) or "ppo".
    """
    t_start, made = time.time(), provenance(command)  # the tree as the run starts
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary_file = out / "summary.json"
    summary, cfg = _run_summary(summary_file, cfg, phases, resume, log)
    if rank:  # read-only above: the same sizes and task as rank 0
        if "1" in phases:
            train_phase1(cfg, out, resume, log, rank, world_size)
        return {}
    summary["config"] = dataclasses.asdict(cfg)
    summary["algo"] = cfg.algo  # phase 2 alone: the run's (`_run_summary`)

    def write_summary() -> None:
        atomic_write_text(summary_file, json.dumps(summary, indent=2))

    write_summary()  # the run's sizes and task first: an interrupted run resumes with them
    if "1" in phases:
        if cfg.algo == "apg":
            from policies.xadap.apg_training import train_phase1_apg

            summary["phase1"] = train_phase1_apg(cfg, out, resume, log, apg)
        else:
            summary["phase1"] = train_phase1(cfg, out, resume, log, rank, world_size)
        write_summary()
    if "2" in phases:
        from policies.xadap.phase2 import train_phase2

        policy, summary["phase2"] = train_phase2(cfg, out, resume, log)
        walls = [summary.get(k, {}).get("wall_s") or 0.0 for k in ("phase1", "phase2")]
        meta = {**made, "wall_s": round(time.time() - t_start, 1), "phases_wall_s": walls,
                "seed": cfg.seed, "phase1": summary.get("phase1"), "phase2": summary["phase2"],
                "config": dataclasses.asdict(cfg)}
        for path in (out / "xadap.pt", export_to):
            if path is not None:
                save_deployable(path, policy, cfg, meta)
                log(f"wrote {path}")
        write_summary()
    return summary


__all__ = ["ALGOS", "ALGO_DEFAULTS", "RANK_SEED_STRIDE", "RUN_FIELDS", "TrainConfig", "continued_config", "distributed_device",
           "latest_runner_checkpoint", "load_latest", "load_phase1_actor", "ppo_config", "runner_checkpoints", "train",
           "train_phase1"]
