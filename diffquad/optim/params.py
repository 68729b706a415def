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
* `Ball(radius, dim)`: x = radius · z for vectors of `dim` components (the last `dim` entries of a parameter's
  shape), each kept within ‖x‖ ≤ radius by projecting z onto the unit ball (a disturbance budget).

A parameter with `per_trial=True` has the trials as the first entry of its shape ([B, …]): one value per
trial, each trial's loss depending on its own slice only (the adversarial search, `diffquad.optim.adversary`);
`ParamSpace.select` merges two points trial by trial.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class Log:
    """x = exp(z) for x > 0; lo ≤ x ≤ hi kept by projection (lo ≥ 0, hi may be inf). `hi` may be a tuple,
    one upper bound per component of the parameter (e.g. per body axis)."""

    lo: float = 0.0
    hi: float | tuple[float, ...] = math.inf
    name = "log"

    def __post_init__(self) -> None:
        his = self.hi if isinstance(self.hi, tuple) else (self.hi,)
        if not (his and self.lo >= 0 and all(h > self.lo for h in his)):
            raise ValueError(f"Log bounds need 0 ≤ lo < hi, got ({self.lo}, {self.hi})")

    def forward(self, z: Tensor) -> Tensor:
        return torch.exp(z)

    def inverse(self, x: Tensor) -> Tensor:
        if not bool((x > 0).all()):
            raise ValueError(f"a log-space parameter must be > 0, got {x.tolist()}")
        return torch.log(x)

    def project(self, z: Tensor) -> Tensor:
        lo = -math.inf if self.lo == 0 else math.log(self.lo)
        if not isinstance(self.hi, tuple):
            return z.clamp(lo, math.inf if math.isinf(self.hi) else math.log(self.hi))
        if z.shape[-1] != len(self.hi):
            raise ValueError(f"a Log with {len(self.hi)} upper bounds got {z.shape[-1]} components")
        hi = torch.tensor([math.log(h) if math.isfinite(h) else math.inf for h in self.hi], dtype=z.dtype,
                          device=z.device)
        return torch.minimum(z.clamp_min(lo), hi)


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


@dataclass(frozen=True)
class Ball:
    """x = radius · z for vectors of `dim` components, ‖x‖ ≤ radius kept by projection (z onto the unit ball,
    vector by vector). A parameter's size must be a multiple of `dim`."""

    radius: float = 1.0
    dim: int = 3
    name = "ball"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"Ball radius must be a finite number > 0, got {self.radius!r}")
        if isinstance(self.dim, bool) or not isinstance(self.dim, int) or self.dim < 1:
            raise ValueError(f"Ball dim must be an integer ≥ 1, got {self.dim!r}")

    lo = property(lambda self: -self.radius)
    hi = property(lambda self: self.radius)

    def forward(self, z: Tensor) -> Tensor:
        return self.radius * z

    def inverse(self, x: Tensor) -> Tensor:
        return x / self.radius

    def project(self, z: Tensor) -> Tensor:
        v = z.reshape(z.shape[:-1] + (-1, self.dim))
        n = v.norm(dim=-1, keepdim=True)
        return (v / n.clamp_min(1.0)).reshape(z.shape)


Transform = Log | Logit | Affine | Ball


@dataclass(frozen=True)
class Param:
    """One named parameter of shape `shape` (() for a scalar) and its transform; `per_trial`: shape[0] is the
    trial index (one value per trial)."""

    name: str
    shape: tuple[int, ...]
    transform: Transform = Log()
    per_trial: bool = False

    def __post_init__(self) -> None:
        if self.per_trial and not self.shape:
            raise ValueError(f"per-trial parameter {self.name!r} needs a shape [B, …]")
        if isinstance(self.transform, Ball) and self.size % self.transform.dim:
            raise ValueError(f"parameter {self.name!r} of shape {self.shape} is not made of "
                             f"{self.transform.dim}-vectors")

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

    def trial_of(self) -> Tensor:
        """The trial index [D] (long) of every coordinate; every parameter must be per-trial, with the same
        number of trials."""
        if not all(p.per_trial for p in self.params):
            raise ValueError(f"trial_of needs per-trial parameters only; {self.names} are not all per-trial")
        trials = {p.shape[0] for p in self.params}
        if len(trials) != 1:
            raise ValueError(f"per-trial parameters disagree on the number of trials: {sorted(trials)}")
        return torch.cat([torch.arange(p.shape[0]).repeat_interleave(p.size // p.shape[0]) for p in self.params])

    def select(self, z_old: Tensor, z_new: Tensor, take_new: Tensor) -> Tensor:
        """z_new in the trials where take_new [B] (bool) is true, else z_old (per-trial parameters only)."""
        return torch.where(take_new.to(torch.bool).cpu()[self.trial_of()], z_new, z_old)

    def to_lists(self, z: Tensor) -> dict[str, list[float] | float]:
        """Plain-Python values of z [D] (for JSON)."""
        return {k: v.detach().cpu().double().tolist() for k, v in self.decode(z.detach()).items()}

    def describe(self) -> list[dict]:
        """One row per parameter: name, shape, transform and bounds (for logs and docs)."""
        rows = []
        for p in self.params:
            t = p.transform
            rows.append({"name": p.name, "shape": list(p.shape), "transform": t.name, "lo": _finite(t.lo),
                         "hi": [_finite(h) for h in t.hi] if isinstance(t.hi, tuple) else _finite(t.hi)})
        return rows


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None


__all__ = ["Affine", "Ball", "Log", "Logit", "Param", "ParamSpace", "Transform"]
