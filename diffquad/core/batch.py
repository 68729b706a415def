"""Batch helpers: selecting a subset of envs (the one helper every stateful part — simulator, filters,
controllers — uses) and the env-dim combinators (tile, index, concatenate, select) of batched dataclasses."""

from __future__ import annotations

import dataclasses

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


def repeat_envs(t: Tensor, k: int) -> Tensor:
    """`t` [B, ...] tiled `k` times along the env dim → [k·B, ...] (copy j holds envs j·B … (j+1)·B − 1)."""
    return t.repeat(k, *([1] * (t.dim() - 1)))


class Batched:
    """Mixin for dataclasses whose tensor fields share a leading env dim: `map`, `repeat`, `[idx]`, `cat`,
    `where`, applied to every tensor field (None and non-tensor fields are kept as they are, from the first
    item for `cat` / from `self` for `where`). Subclasses override `_map_other` for fields that are batched
    objects but not tensors."""

    def _map_other(self, name: str, value, fn_name: str, *args):
        return value

    def map(self, fn):
        """A copy with `fn(tensor)` applied to every tensor field."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = fn(v) if isinstance(v, Tensor) else v
        return dataclasses.replace(self, **out)

    def repeat(self, k: int):
        """Every env tiled `k` times (see `repeat_envs`)."""
        out = self.map(lambda t: repeat_envs(t, k))
        other = {f.name: self._map_other(f.name, getattr(self, f.name), "repeat", k)
                 for f in dataclasses.fields(self) if not isinstance(getattr(self, f.name), Tensor)}
        return dataclasses.replace(out, **other)

    def __getitem__(self, idx):
        """The envs `idx` (a slice, index tensor or bool mask) of every tensor field."""
        return self.map(lambda t: t[idx])

    @classmethod
    def cat(cls, items):
        """Envs of `items` one after the other (tensor fields must be present in all or none)."""
        items = list(items)
        first = items[0]
        out = {}
        for f in dataclasses.fields(first):
            v = getattr(first, f.name)
            out[f.name] = torch.cat([getattr(x, f.name) for x in items], 0) if isinstance(v, Tensor) else v
        return dataclasses.replace(first, **out)

    def where(self, mask: Tensor, other):
        """`self` in the envs where `mask` [B] is true, else `other` (tensor fields present in both)."""
        out = {}
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            out[f.name] = merge_envs(mask, a, b) if isinstance(a, Tensor) else a
        return dataclasses.replace(self, **out)
