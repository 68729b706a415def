"""RL environments over `QuadSim`: a framework-free task (`QuadTask`: randomisation on reset, observation
groups, reward terms, termination) of any policy described by a `PolicySpec`, and thin adapters for rsl-rl
(`RslRlVecEnv`) and torchrl (`TorchRLEnv`).

The adapters import their frameworks lazily, so `import diffquad.envs` stays light.
"""

from __future__ import annotations

from diffquad.envs.randomization import DisturbanceMix, VehicleFamily
from diffquad.envs.spec import PolicySpec
from diffquad.envs.task import QuadTask, RewardWeights, TaskConfig

_LAZY = {"RslRlVecEnv": "diffquad.envs.rsl_rl_env", "TorchRLEnv": "diffquad.envs.torchrl_env"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'diffquad.envs' has no attribute {name!r}")


__all__ = ["DisturbanceMix", "PolicySpec", "QuadTask", "RewardWeights", "RslRlVecEnv", "TaskConfig", "TorchRLEnv", "VehicleFamily"]
