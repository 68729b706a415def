"""Bounded parameter spaces: named tensors ↔ one flat unconstrained vector z that optimisers move.

Every tuned quantity is a `Param` (a name, a per-parameter shape and a `Transform`). A `ParamSpace` packs the
parameters, in order, into z [D] (float64 on the CPU by default) and unpacks z back into a dict of tensors,
differentiably, so a loss computed from the decoded values has d loss / d z by autograd.

Transforms (value x ↔ coordinate z):

* `Log(lo, hi)`: x = exp(z), for strictly positive quantities (controller gains): Adam steps in z are relative
  changes of x, so gains of very different magnitudes (kx ≈ 16, kR ≈ 200) move alike. The box
  lo ≤ x ≤ hi (default (0, ∞)) is kept by *projection* (`project` clamps z after every optimiser step), so the
  gradient is never zeroed inside the box.
* `Logit(lo, hi)`: x = lo + (hi − lo) σ(z), for quantities confined to an open interval (a rate in (0, 1), a
  disturbance inside its range); never leaves the interval, no projection needed.
* `Affine(lo, hi, scale)`: x = scale · z, clamped by projection to [lo, hi] (signed quantities).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class Log:
    """x = exp(z) for x > 0; lo ≤ x ≤ hi kept by projection (lo ≥ 0, hi may be inf)."""

    lo: float = 0.0
    hi: float = math.inf
    name = "log"

    def __post_init__(self) -> None:
        if not (self.lo >= 0 and self.hi > self.lo):
            raise ValueError(f"Log bounds need 0 ≤ lo < hi, got ({self.lo}, {self.hi})")

    def forward(self, z: Tensor) -> Tensor:
        return torch.exp(z)

    def inverse(self, x: Tensor) -> Tensor:
        if not bool((x > 0).all()):
            raise ValueError(f"a log-space parameter must be > 0, got {x.tolist()}")
        return torch.log(x)

    def project(self, z: Tensor) -> Tensor:
        lo = -math.inf if self.lo == 0 else math.log(self.lo)
        hi = math.inf if math.isinf(self.hi) else math.log(self.hi)
        return z.clamp(lo, hi)


@dataclass(frozen=True)
class Logit:
    """x = lo + (hi − lo) · sigmoid(z): always strictly inside (lo, hi)."""

    lo: float = 0.0
    hi: float = 1.0
    name = "logit"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lo) and math.isfinite(self.hi) and self.hi > self.lo):
            raise ValueError(f"Logit bounds need finite lo < hi, got ({self.lo}, {self.hi})")

    def forward(self, z: Tensor) -> Tensor:
        return self.lo + (self.hi - self.lo) * torch.sigmoid(z)

    def inverse(self, x: Tensor) -> Tensor:
        u = (x - self.lo) / (self.hi - self.lo)
        if not bool(((u > 0) & (u < 1)).all()):
            raise ValueError(f"a parameter in ({self.lo}, {self.hi}) must lie strictly inside, got {x.tolist()}")
        return torch.log(u) - torch.log1p(-u)

    def project(self, z: Tensor) -> Tensor:
        return z


@dataclass(frozen=True)
class Affine:
    """x = scale · z, with lo ≤ x ≤ hi kept by projection."""

    lo: float = -math.inf
    hi: float = math.inf
    scale: float = 1.0
    name = "affine"

    def __post_init__(self) -> None:
        if not (self.hi > self.lo and self.scale > 0):
            raise ValueError(f"Affine needs lo < hi and scale > 0, got ({self.lo}, {self.hi}, {self.scale})")

    def forward(self, z: Tensor) -> Tensor:
        return self.scale * z

    def inverse(self, x: Tensor) -> Tensor:
        return x / self.scale

    def project(self, z: Tensor) -> Tensor:
        return z.clamp(self.lo / self.scale, self.hi / self.scale)


Transform = Log | Logit | Affine


@dataclass(frozen=True)
class Param:
    """One named parameter of shape `shape` (() for a scalar) and its transform."""

    name: str
    shape: tuple[int, ...]
    transform: Transform = Log()

    @property
    def size(self) -> int:
        return math.prod(self.shape)


class ParamSpace:
    """An ordered set of `Param`s ↔ a flat coordinate vector z [D] (see the module docstring)."""

    def __init__(self, params: Sequence[Param]) -> None:
        params = list(params)
        if not params:
            raise ValueError("a parameter space needs at least one parameter")
        names = [p.name for p in params]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate parameter names in {names}")
        self.params = params
        self.offsets: list[int] = []
        d = 0
        for p in params:
            self.offsets.append(d)
            d += p.size
        self.dim = d

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.params]

    def encode(self, values: Mapping[str, Tensor | Sequence[float] | float], dtype=torch.float64) -> Tensor:
        """z [D] (CPU, `dtype`) of the given values (each of its parameter's shape; a number is broadcast)."""
        missing = [p.name for p in self.params if p.name not in values]
        if missing:
            raise ValueError(f"missing value(s) for {missing}; the space holds {self.names}")
        parts = []
        for p in self.params:
            x = torch.as_tensor(values[p.name], dtype=dtype).detach().cpu()
            if x.dim() == 0 and p.shape:
                x = x.expand(p.shape)
            if tuple(x.shape) != tuple(p.shape):
                raise ValueError(f"parameter {p.name!r} has shape {tuple(x.shape)}; expected {p.shape}")
            parts.append(p.transform.inverse(x).reshape(-1))
        return self.project(torch.cat(parts))

    def decode(self, z: Tensor) -> dict[str, Tensor]:
        """The values of z [..., D] (differentiable): name → tensor [..., *shape]."""
        if z.shape[-1] != self.dim:
            raise ValueError(f"z has {z.shape[-1]} coordinates; the space has {self.dim}")
        out = {}
        lead = tuple(z.shape[:-1])
        for p, o in zip(self.params, self.offsets):
            out[p.name] = p.transform.forward(z[..., o:o + p.size]).reshape(lead + tuple(p.shape))
        return out

    def project(self, z: Tensor) -> Tensor:
        """z with every coordinate clamped into its transform's box (a new tensor)."""
        parts = [p.transform.project(z[..., o:o + p.size]) for p, o in zip(self.params, self.offsets)]
        return torch.cat(parts, -1)

    def to_lists(self, z: Tensor) -> dict[str, list[float] | float]:
        """Plain-Python values of z [D] (for JSON)."""
        return {k: v.detach().cpu().double().tolist() for k, v in self.decode(z.detach()).items()}

    def describe(self) -> list[dict]:
        """One row per parameter: name, shape, transform and bounds (for logs and docs)."""
        rows = []
        for p in self.params:
            t = p.transform
            rows.append({"name": p.name, "shape": list(p.shape), "transform": t.name,
                         "lo": t.lo if math.isfinite(t.lo) else None, "hi": t.hi if math.isfinite(t.hi) else None})
        return rows


__all__ = ["Affine", "Log", "Logit", "Param", "ParamSpace", "Transform"]
