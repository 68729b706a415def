"""rsl-rl `VecEnv` adapter of `QuadTask` (imports rsl_rl and tensordict; load it only for training).

Observation groups become TensorDict entries ("policy", "critic", and "priv" and "history" when the task
has them); `extras["time_outs"]` marks truncations (bootstrapped by PPO), `extras["log"]` holds the mean of every
reward term and tracking error of the step (logged by the runner as `Episode/<name>`; tensors, so no sync).
"""

from __future__ import annotations

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from diffquad.envs.task import QuadTask


class RslRlVecEnv(VecEnv):
    """`VecEnv` over a `QuadTask`; `episode_length_buf` is the task's own counter (the runner may randomise it)."""

    def __init__(self, task: QuadTask) -> None:
        if not isinstance(task, QuadTask):
            raise ValueError(f"task must be a QuadTask, got {type(task).__name__}")
        self.task = task
        self.num_envs = task.num_envs
        self.num_actions = task.num_actions
        self.max_episode_length = task.max_episode_length
        self.device = task.device
        self.cfg = {"task": repr(task.cfg)}

    @property
    def episode_length_buf(self) -> torch.Tensor:
        return self.task.episode_length_buf

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor) -> None:
        self.task.episode_length_buf = value.to(self.task.device, torch.long)

    def _td(self, obs: dict) -> TensorDict:
        return TensorDict(dict(obs), batch_size=[self.num_envs], device=self.device)

    def get_observations(self) -> TensorDict:
        return self._td(self.task.observations())

    def step(self, actions: torch.Tensor):
        obs, reward, terminated, truncated = self.task.step(actions)
        log = {f"reward/{k}": v.mean() for k, v in self.task.last_reward_terms.items()}
        log.update({f"error/{k}": v.nan_to_num(0.0).mean() for k, v in self.task.last_errors.items()})
        extras = {"time_outs": truncated, "log": log}
        return self._td(obs), reward, terminated | truncated, extras


__all__ = ["RslRlVecEnv"]
