"""`QuadState`: the batched simulator state.

pos [B,3] m and vel [B,3] m/s of the body-frame origin in the world frame (z up); quat [B,4] (w, x, y, z),
body → world; omega [B,3] rad/s body rates in the body frame; rotor [B,4] rad/s rotor speeds.
A state returned by `rollout` carries a leading time dimension [T+1, B, ...] in every field.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

STATE_FIELDS = ("pos", "vel", "quat", "omega", "rotor")
_WIDTHS = {"pos": 3, "vel": 3, "quat": 4, "omega": 3, "rotor": 4}


@dataclass(eq=False)
class QuadState:
    """Batched state. The public constructor checks shapes and finiteness (a host sync: use it at API
    boundaries); internal code builds states with `QuadState.unchecked(...)`."""

    pos: Tensor
    vel: Tensor
    quat: Tensor
    omega: Tensor
    rotor: Tensor

    def __post_init__(self) -> None:
        self.validate()

    @classmethod
    def unchecked(cls, pos: Tensor, vel: Tensor, quat: Tensor, omega: Tensor, rotor: Tensor) -> "QuadState":
        """Construct without validation (no host sync): for the step loop."""
        s = object.__new__(cls)
        s.pos, s.vel, s.quat, s.omega, s.rotor = pos, vel, quat, omega, rotor
        return s

    def validate(self) -> "QuadState":
        """Raise `ValueError` naming the field for a non-tensor, a wrong shape, mixed dtype/device, a
        non-finite value or a quaternion that is not unit norm (tolerance 1e-3)."""
        lead = None
        for name in STATE_FIELDS:
            t = getattr(self, name)
            if not isinstance(t, Tensor):
                raise ValueError(f"QuadState field {name!r} must be a tensor, got {type(t).__name__}")
            if t.dim() < 2 or t.shape[-1] != _WIDTHS[name]:
                raise ValueError(
                    f"QuadState field {name!r} has shape {tuple(t.shape)}; expected (B, {_WIDTHS[name]})"
                )
            if lead is None:
                lead, dev, dt = t.shape[:-1], t.device, t.dtype
            elif t.shape[:-1] != lead:
                raise ValueError(f"QuadState field {name!r} has batch shape {tuple(t.shape[:-1])}, pos has {tuple(lead)}")
            elif t.device != dev or t.dtype != dt:
                raise ValueError(f"QuadState field {name!r} is {t.dtype} on {t.device}; pos is {dt} on {dev}")
            if not t.dtype.is_floating_point:
                raise ValueError(f"QuadState field {name!r} must be floating point, got {t.dtype}")
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"QuadState field {name!r} has non-finite values")
        norm = torch.linalg.vector_norm(self.quat.detach(), dim=-1)
        if not bool(((norm - 1).abs() < 1e-3).all()):
            raise ValueError(f"QuadState field 'quat' must be unit norm (w, x, y, z), got norms {norm.reshape(-1)[:4].tolist()}")
        return self

    # ------------------------------------------------------------------ constructors
    @classmethod
    def hover(cls, params, pos: Tensor | None = None) -> "QuadState":
        """At rest at the origin (or `pos` [B,3]), level, rotors at the hover speeds of `params`."""
        B, dev, dt = params.batch_size, params.device, params.dtype
        z3 = torch.zeros(B, 3, device=dev, dtype=dt)
        quat = torch.zeros(B, 4, device=dev, dtype=dt)
        quat[:, 0] = 1.0
        p = z3.clone() if pos is None else pos.to(device=dev, dtype=dt).expand(B, 3)
        return cls(pos=p, vel=z3.clone(), quat=quat, omega=z3.clone(), rotor=params.hover_rotor_speeds())

    # ------------------------------------------------------------------ plumbing
    @property
    def batch_size(self) -> int:
        return self.pos.shape[-2]

    @property
    def device(self) -> torch.device:
        return self.pos.device

    @property
    def dtype(self) -> torch.dtype:
        return self.pos.dtype

    def as_tuple(self) -> tuple[Tensor, ...]:
        return (self.pos, self.vel, self.quat, self.omega, self.rotor)

    def map(self, fn) -> "QuadState":
        return QuadState.unchecked(*(fn(t) for t in self.as_tuple()))

    def clone(self) -> "QuadState":
        return self.map(torch.clone)

    def detach(self) -> "QuadState":
        return self.map(torch.detach)

    def to(self, device=None, dtype=None) -> "QuadState":
        return self.map(lambda t: t.to(device=device, dtype=dtype))

    def __getitem__(self, idx) -> "QuadState":
        """Index the leading dimension (envs, or time for a rollout)."""
        return self.map(lambda t: t[idx])

    def flat(self) -> Tensor:
        """[..., 17] concatenation pos|vel|quat|omega|rotor."""
        return torch.cat(self.as_tuple(), -1)

    @classmethod
    def from_flat(cls, x: Tensor) -> "QuadState":
        parts = torch.split(x, [_WIDTHS[n] for n in STATE_FIELDS], -1)
        return cls.unchecked(*parts)

    def is_finite(self) -> Tensor:
        """Bool [...] per env: every field finite (no host sync)."""
        ok = torch.isfinite(self.pos).all(-1)
        for t in self.as_tuple()[1:]:
            ok = ok & torch.isfinite(t).all(-1)
        return ok

    @staticmethod
    def where(mask: Tensor, a: "QuadState", b: "QuadState") -> "QuadState":
        """Per env: a where mask [B] is true, else b."""
        m = mask[..., None]
        return QuadState.unchecked(*(torch.where(m, x, y) for x, y in zip(a.as_tuple(), b.as_tuple())))

    @staticmethod
    def stack(states: "list[QuadState]", dim: int = 0) -> "QuadState":
        return QuadState.unchecked(*(torch.stack(ts, dim) for ts in zip(*(s.as_tuple() for s in states))))


assert tuple(f.name for f in fields(QuadState)) == STATE_FIELDS
