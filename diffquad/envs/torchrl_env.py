"""torchrl `EnvBase` adapter of `QuadTask` (imports torchrl; optional).

Specs (batch [N]): one observation entry per group of the task ("policy", "critic", and "priv" and "history"
where the task has them; xadap's: [N,12], [N,13], [N,29]), action [N, num_actions] bounded in [−1, 1], reward [N,1],
done/terminated/truncated [N,1] bool. The task does
not reset finished envs itself here: torchrl's "_reset" mask does (`QuadTask.reset_envs`), so the step after
a done still shows the terminal observation. Seeds: `_set_seed` rebuilds the task's generator.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from diffquad.envs.spec import PolicySpec
from diffquad.envs.task import QuadTask, TaskConfig


class TorchRLEnv(EnvBase):
    """torchrl view of a `QuadTask` built from `config` and the policy's `spec` (auto-reset off)."""

    def __init__(self, config: TaskConfig, spec: PolicySpec) -> None:
        task = QuadTask(config, spec, auto_reset=False)
        super().__init__(device=task.device, batch_size=torch.Size([task.num_envs]))
        self.task = task
        N = task.num_envs
        obs = task.observations()
        self.observation_spec = Composite(
            {k: Unbounded(shape=(N, v.shape[-1]), dtype=torch.float32, device=self.device) for k, v in obs.items()},
            shape=(N,),
        )
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=(N, task.num_actions), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(N, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            {k: Unbounded(shape=(N, 1), dtype=torch.bool, device=self.device)
             for k in ("done", "terminated", "truncated")},
            shape=(N,),
        )

    def _obs_td(self, obs: dict, extra: dict | None = None) -> TensorDict:
        d = {k: v.clone() for k, v in obs.items()}
        if extra:
            d.update(extra)
        return TensorDict(d, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDict | None = None, **kwargs) -> TensorDict:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            obs = self.task.reset()
        else:
            obs = self.task.reset_envs(mask.reshape(-1).to(self.device))
        z = torch.zeros(self.batch_size[0], 1, dtype=torch.bool, device=self.device)
        return self._obs_td(obs, {"done": z, "terminated": z.clone(), "truncated": z.clone()})

    def _step(self, tensordict: TensorDict) -> TensorDict:
        obs, reward, terminated, truncated = self.task.step(tensordict.get("action"))
        return self._obs_td(obs, {
            "reward": reward[:, None], "done": (terminated | truncated)[:, None],
            "terminated": terminated[:, None], "truncated": truncated[:, None],
        })

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.task.generator.manual_seed(int(seed))


__all__ = ["TorchRLEnv"]
