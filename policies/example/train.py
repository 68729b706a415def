"""Train the example policy with rsl-rl's PPO runner on `QuadTask` and write it as a TorchScript file.

    python -m policies.example.train --out example.pt [--iterations 200] [--num_envs 512] [--seed 0]

The file holds the deterministic actor (observation normaliser and MLP: rsl-rl's own export), 18 inputs → 4
per-rotor actions; `policies.example.controller.ExampleMLPController` flies it.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import torch

from diffquad.envs.task import QuadTask, TaskConfig
from policies.example.policy import task_spec


def ppo_config(hidden: tuple[int, ...] = (64, 64)) -> dict:
    """rsl-rl OnPolicyRunner configuration: actor on the "policy" group, critic on "policy" + "critic"."""
    mlp = {"hidden_dims": list(hidden), "activation": "tanh", "obs_normalization": True}
    return {
        "num_steps_per_env": 16, "save_interval": 10**9,
        "obs_groups": {"actor": ["policy"], "critic": ["policy", "critic"]},
        "actor": {"class_name": "MLPModel", **mlp,
                  "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": 0.3, "std_type": "log"}},
        "critic": {"class_name": "MLPModel", **mlp},
        "algorithm": {"class_name": "PPO", "learning_rate": 1e-3, "num_learning_epochs": 5, "num_mini_batches": 4,
                      "gamma": 0.99, "lam": 0.95, "entropy_coef": 0.002, "clip_param": 0.2, "desired_kl": 0.01,
                      "schedule": "adaptive", "max_grad_norm": 1.0, "value_loss_coef": 1.0,
                      "use_clipped_value_loss": True},
        "logger": "tensorboard", "check_for_nan": True,
    }


def train(out: str | os.PathLike, iterations: int = 200, num_envs: int = 512, seed: int = 0,
          device: str = "cpu") -> Path:
    """PPO for `iterations` iterations of `num_envs` envs × 16 steps; writes the actor to `out`, returns its path."""
    from rsl_rl.runners import OnPolicyRunner

    from diffquad.envs.rsl_rl_env import RslRlVecEnv

    for name, v in (("iterations", iterations), ("num_envs", num_envs)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an integer ≥ 1, got {v!r}")
    torch.manual_seed(seed)
    env = RslRlVecEnv(QuadTask(TaskConfig(num_envs=num_envs, seed=seed, device=device), task_spec()))
    runner = OnPolicyRunner(env, ppo_config(), log_dir=None, device=device)
    with torch.no_grad():  # start near hover (a = 2/(T/W) − 1 ≈ −0.4 for a mid-range vehicle), not at half thrust
        runner.alg.actor.mlp[-1].bias.fill_(-0.4)
    runner.learn(iterations)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    runner.alg.actor.eval()
    torch.jit.script(runner.alg.actor.as_jit()).save(str(out))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m policies.example.train", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="TorchScript file to write")
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--num_envs", type=int, default=512)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args(argv)
    try:
        path = train(a.out, a.iterations, a.num_envs, a.seed, a.device)
    except ValueError as e:
        ap.error(str(e))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
