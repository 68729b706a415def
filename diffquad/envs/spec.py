"""`PolicySpec`: what `QuadTask` needs to know of the policy it trains (the task itself names no policy).

A spec gives the sizes, the action map u → per-rotor actions a ∈ [−1, 1] (the task turns a into rotor speeds
ω = ω_max sqrt((a + 1)/2), thrust linear in a), the privileged vector (for a critic or a teacher; optional)
and a factory of the observation builder, an `Observer` made once per task:

    observer.reset(put, n, generator)   after each reset of n envs: draw their per-episode values from
                                        `generator` and merge them into full-batch tensors with
                                        `put(full [B, ...], new [n, ...]) -> [B, ...]`
    observer(task, ref) -> [B, obs_dim] the policy observation now (task.sim, task.prev_action,
                                        task.episode_length_buf, task.fresh [B] bool: envs not observed since
                                        their reset; ref: the reference `FlatRef` now)
    observer(task, ref, rows)           the same after a partial reset between steps (`QuadTask.reset_envs`):
                                        only the envs of the bool mask rows [B] are new; the observer must
                                        leave the state of the others as it was (the task keeps their rows)
    observer.tracking_errors(task, specific_force) -> dict   after a step: the errors [B] of the commands the
                                        policy follows, by name ("rate_error", "yaw_rate_error",
                                        "thrust_error"), each rewarded by its `RewardWeights` term; {} if none.
    observer.detach_()                  optional: cut the autograd history of the observer's own state
                                        (held commands, filters) where it keeps any; `QuadTask.detach_` calls it
                                        (back-propagation through the task in windows: `diffquad.optim.apg`).

See `policies.xadap.step.task_spec` (xadap) and `policies.example` (an MLP from the tracking error).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Protocol

from torch import Tensor


class Observer(Protocol):
    def reset(self, put: Callable[[Tensor, Tensor], Tensor], n: int, generator) -> None: ...

    def __call__(self, task: Any, ref: Any, rows: Tensor | None = None) -> Tensor: ...

    def tracking_errors(self, task: Any, specific_force: Tensor) -> dict[str, Tensor]: ...


@dataclass(frozen=True)
class PolicySpec:
    """obs_dim, num_actions: sizes of the "policy" observation and of u; action_map: u [B, num_actions] →
    per-rotor actions a [B,4] in [−1, 1]; observer: task → `Observer`; priv_dim and privileged
    (true `QuadParams`, `Disturbances`, steady wind [B,3] m/s or None) → [B, priv_dim]: the "priv" group
    (priv_dim 0: none)."""

    obs_dim: int
    num_actions: int
    action_map: Callable[[Tensor], Tensor]
    observer: Callable[[Any], Observer]
    priv_dim: int = 0
    privileged: Callable[..., Tensor] | None = None

    def __post_init__(self) -> None:
        for name in ("obs_dim", "num_actions"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"PolicySpec.{name} must be an integer ≥ 1, got {v!r}")
        if isinstance(self.priv_dim, bool) or not isinstance(self.priv_dim, int) or self.priv_dim < 0:
            raise ValueError(f"PolicySpec.priv_dim must be an integer ≥ 0, got {self.priv_dim!r}")
        if (self.priv_dim > 0) != (self.privileged is not None):
            raise ValueError("PolicySpec: give both priv_dim > 0 and privileged, or neither")
        for name in ("action_map", "observer"):
            if not callable(getattr(self, name)):
                raise ValueError(f"PolicySpec.{name} must be callable, got {getattr(self, name)!r}")


__all__ = ["Observer", "PolicySpec"]
