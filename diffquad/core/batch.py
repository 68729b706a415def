"""Selecting a subset of the batch: the one helper every stateful part (simulator, filters, controllers) uses."""

from __future__ import annotations

import torch
from torch import Tensor


def env_mask(env_ids, batch: int, device) -> Tensor:
    """Bool mask [batch] of `env_ids`: None (all), an index tensor or list, or a bool mask [batch]."""
    if env_ids is None:
        return torch.ones(batch, dtype=torch.bool, device=device)
    ids = torch.as_tensor(env_ids, device=device)
    if ids.dtype == torch.bool:
        if ids.shape != (batch,):
            raise ValueError(f"env mask must have shape ({batch},), got {tuple(ids.shape)}")
        return ids
    return torch.zeros(batch, dtype=torch.bool, device=device).index_fill(0, ids.long().reshape(-1), True)


def merge_envs(mask: Tensor, new: Tensor, old: Tensor | None) -> Tensor:
    """`new` where mask [B] is true, else `old` (None: all new)."""
    if old is None or old.shape != new.shape or old.dtype != new.dtype or old.device != new.device:
        return new
    return torch.where(mask.reshape(mask.shape + (1,) * (new.dim() - 1)), new, old)
