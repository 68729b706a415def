"""The example policy's interface with the task: its observation and its `PolicySpec`.

Observation (18): position error p − p_ref (3, m, world), velocity error v − v_ref (3, m/s, world), the
rotation matrix body → world (9, row-major), body rates Ω (3, rad/s, body). Action: four per-rotor actions
u ∈ [−1, 1] (clipped), rotor speed ω = ω_max sqrt((u + 1)/2).
"""

from __future__ import annotations

import torch
from torch import Tensor

from diffquad.core.rotation import quat_to_rotmat
from diffquad.envs.spec import PolicySpec

OBS_DIM = 18
NUM_ACTIONS = 4


def observation(state, ref) -> Tensor:
    """The 18 inputs [B,18] from a `QuadState` and the reference `FlatRef` (module docstring)."""
    R = quat_to_rotmat(state.quat)
    return torch.cat((state.pos - ref.pos, state.vel - ref.vel, R.flatten(1), state.omega), -1)


def action_map(u: Tensor) -> Tensor:
    """Per-rotor actions [B,4]: the policy's outputs clipped to [−1, 1]."""
    return u.clamp(-1.0, 1.0)


class Observer:
    """The example's `Observer` of a `QuadTask`: no per-episode draws, no commands to track (the reward is the
    task's position, smoothness, alive and crash terms)."""

    def reset(self, put, n: int, generator) -> None:
        pass

    def __call__(self, task, ref, rows=None) -> Tensor:  # stateless: a partial reset's rows need no care
        return observation(task.sim.state, ref)

    def tracking_errors(self, task, specific_force: Tensor) -> dict[str, Tensor]:
        return {}


def task_spec() -> PolicySpec:
    """The example's `PolicySpec` for `diffquad.envs.QuadTask`."""
    return PolicySpec(obs_dim=OBS_DIM, num_actions=NUM_ACTIONS, action_map=action_map, observer=lambda task: Observer())


__all__ = ["NUM_ACTIONS", "OBS_DIM", "Observer", "action_map", "observation", "task_spec"]
