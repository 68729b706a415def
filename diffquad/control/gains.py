"""The gains base class of every controller: a dataclass of tensors (subclass of `Gains`).

* Every field is a tensor of a declared per-gain shape (`Gains.SHAPES`, e.g. (3,) for a per-axis gain, () for a
  scalar). A value may also carry one leading batch dim, (N, *shape), for per-env gains (N must be 1 or the
  controller's batch size B; checked at `reset`). A Python number given for a vector gain is broadcast.
* Construction validates: wrong shape, non-finite, negative (or, for `POSITIVE` gains, non-positive) values
  raise `ValueError` naming the gain and the expected shape/range. Validation reads values (a host sync):
  it happens at construction / `from_json` only, never inside a control loop.
* `to(device, dtype)` returns a copy on another device/dtype without re-validating; tensors that require
  grad keep their graph (a no-op `.to` returns the very same tensor), so gains can be tuned by gradient:
  ``g = GeoGains().requires_grad_()``; fly; loss.backward(); ``g.kx.grad``.
* `to_json` / `from_json` (a path, a JSON string or a dict) round-trip the values as nested lists.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import Tensor


def _tensor_default(*values: float):
    """A dataclass field default: a fresh float tensor of `values` (one number → scalar tensor)."""
    if len(values) == 1:
        return dataclasses.field(default_factory=lambda: torch.tensor(float(values[0])))
    return dataclasses.field(default_factory=lambda: torch.tensor([float(v) for v in values]))


gain = _tensor_default


@dataclass(eq=False)
class Gains:
    """Base class of every controller's gains. Subclasses declare their fields (with `gain(...)` defaults)
    and extend `SHAPES` (name → per-gain shape) and, optionally, `POSITIVE` (gains that must be > 0; the
    others must be ≥ 0). `DOC` (name → unit/meaning) is used in error messages and docs."""

    SHAPES: ClassVar[dict[str, tuple[int, ...]]] = {}
    POSITIVE: ClassVar[frozenset[str]] = frozenset()
    DOC: ClassVar[dict[str, str]] = {}

    def __post_init__(self) -> None:
        for f in fields(self):
            setattr(self, f.name, self._convert(f.name, getattr(self, f.name)))
        self.validate()

    # ------------------------------------------------------------------ validation
    @classmethod
    def _expected(cls, name: str) -> str:
        shape = cls.SHAPES[name]
        tail = ", ".join(map(str, shape))
        per_env = f"(N, {tail})" if shape else "(N,)"
        return f"{tuple(shape)} (or {per_env} per env)"

    @classmethod
    def _convert(cls, name: str, value: Any) -> Tensor:
        if name not in cls.SHAPES:
            raise ValueError(f"{cls.__name__}: gain {name!r} has no declared shape")
        shape = cls.SHAPES[name]
        try:
            if isinstance(value, Tensor):
                t = value if value.is_floating_point() else value.to(torch.get_default_dtype())
            else:
                t = torch.as_tensor(value, dtype=torch.get_default_dtype())
        except (TypeError, ValueError, RuntimeError) as e:
            raise ValueError(f"{cls.__name__}.{name}: cannot convert {value!r} to a tensor ({e})") from None
        if t.dim() == 0 and len(shape) > 0:
            t = t.expand(shape).clone()  # one number for every component (clone keeps any graph)
        ok = tuple(t.shape) == tuple(shape) or (t.dim() == len(shape) + 1 and tuple(t.shape[1:]) == tuple(shape)
                                                 and t.shape[0] >= 1)
        if not ok:
            raise ValueError(
                f"{cls.__name__}.{name} has shape {tuple(t.shape)}; expected {cls._expected(name)}"
            )
        return t

    def validate(self) -> Gains:
        """Check shapes, finiteness and signs; raise `ValueError` naming the gain. Returns self."""
        for f in fields(self):
            name = f.name
            t = getattr(self, name)
            if not isinstance(t, Tensor):
                raise ValueError(f"{type(self).__name__}.{name} must be a tensor, got {type(t).__name__}")
            shape = self.SHAPES[name]
            if not (tuple(t.shape) == tuple(shape) or
                    (t.dim() == len(shape) + 1 and tuple(t.shape[1:]) == tuple(shape))):
                raise ValueError(
                    f"{type(self).__name__}.{name} has shape {tuple(t.shape)}; expected {self._expected(name)}"
                )
            v = t.detach()
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"{type(self).__name__}.{name} has non-finite values {v.tolist()}")
            if name in self.POSITIVE:
                if not bool((v > 0).all()):
                    raise ValueError(
                        f"{type(self).__name__}.{name} must be > 0 (shape {self._expected(name)}), got {v.tolist()}"
                    )
            elif not bool((v >= 0).all()):
                raise ValueError(
                    f"{type(self).__name__}.{name} must be ≥ 0 (shape {self._expected(name)}), got {v.tolist()}"
                )
        return self

    def check_batch(self, batch: int) -> None:
        """Raise `ValueError` if a per-env gain's leading dim is neither 1 nor `batch` (shape-only, no sync)."""
        for name, t in self.items():
            if t.dim() == len(self.SHAPES[name]) + 1 and t.shape[0] not in (1, batch):
                raise ValueError(
                    f"{type(self).__name__}.{name} has per-env shape {tuple(t.shape)} but the batch has {batch} envs"
                )

    # ------------------------------------------------------------------ plumbing
    @classmethod
    def _unchecked(cls, values: Mapping[str, Tensor]):
        obj = object.__new__(cls)
        for k, v in values.items():
            object.__setattr__(obj, k, v)
        return obj

    def items(self) -> list[tuple[str, Tensor]]:
        return [(f.name, getattr(self, f.name)) for f in fields(self)]

    def as_dict(self) -> dict[str, Tensor]:
        return dict(self.items())

    def parameters(self) -> list[Tensor]:
        """The gain tensors, in field order (e.g. for an optimiser)."""
        return [t for _, t in self.items()]

    def to(self, device=None, dtype=None) -> Gains:
        """Copy on `device` / `dtype` (graph kept; no re-validation)."""
        return self._unchecked({k: v.to(device=device, dtype=dtype) for k, v in self.items()})

    def detach(self) -> Gains:
        return self._unchecked({k: v.detach() for k, v in self.items()})

    def clone(self) -> Gains:
        return self._unchecked({k: v.clone() for k, v in self.items()})

    def requires_grad_(self, flag: bool = True) -> Gains:
        """Make every gain a leaf that requires grad (in place: fields are replaced by detached clones
        where needed). Returns self."""
        for k, v in self.items():
            if not v.is_leaf:
                v = v.detach().clone()
            object.__setattr__(self, k, v.requires_grad_(flag))
        return self

    def replace(self, **changes: Any) -> Gains:
        """A validated copy with some gains replaced."""
        return dataclasses.replace(self, **changes)

    def view(self, name: str) -> Tensor:
        """Gain `name` shaped to broadcast against a batched per-axis quantity [B, 3] (scalars → [..., 1])."""
        t = getattr(self, name)
        return t.unsqueeze(-1) if len(self.SHAPES[name]) == 0 else t

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict[str, Any]:
        """Plain-Python values (nested lists / floats)."""
        return {k: v.detach().cpu().tolist() for k, v in self.items()}

    def to_json(self, path: str | os.PathLike | None = None, indent: int = 2) -> str:
        """JSON text of the gains (`{"type": class name, "gains": {...}}`); written to `path` if given."""
        text = json.dumps({"type": type(self).__name__, "gains": self.to_dict()}, indent=indent)
        if path is not None:
            Path(path).write_text(text + "\n")
        return text

    @classmethod
    def from_json(cls, src: str | os.PathLike | Mapping[str, Any], device=None, dtype=None):
        """Gains from a JSON file path, a JSON string or a dict (either `{"type": ..., "gains": {...}}` or the
        gains mapping itself). Missing gains take the defaults; unknown ones raise `ValueError`."""
        if isinstance(src, Mapping):
            data = dict(src)
        else:
            text = str(src)
            if not text.lstrip().startswith("{"):
                text = Path(text).read_text()
            try:
                data = json.loads(text)
            except json.JSONDecodeError as e:
                raise ValueError(f"{cls.__name__}.from_json: invalid JSON ({e})") from None
        if "gains" in data and isinstance(data["gains"], Mapping):
            kind = data.get("type")
            if kind is not None and kind != cls.__name__:
                raise ValueError(f"{cls.__name__}.from_json: the file holds {kind!r} gains")
            data = dict(data["gains"])
        unknown = set(data) - set(cls.SHAPES)
        if unknown:
            raise ValueError(f"unknown {cls.__name__} gain(s) {sorted(unknown)}; allowed: {sorted(cls.SHAPES)}")
        dtype = dtype or torch.get_default_dtype()
        values = {k: torch.as_tensor(v, dtype=dtype, device=device) if not isinstance(v, Tensor) else v
                  for k, v in data.items()}
        out = cls(**values)
        return out.to(device=device, dtype=dtype) if (device is not None or dtype is not None) else out

    def __repr__(self) -> str:
        def fmt(t: Tensor) -> str:
            v = t.detach().cpu().tolist()
            return repr([round(x, 6) for x in v]) if isinstance(v, list) and v and not isinstance(v[0], list) \
                else (f"{v:.6g}" if isinstance(v, float) else repr(v))
        return f"{type(self).__name__}(" + ", ".join(f"{k}={fmt(v)}" for k, v in self.items()) + ")"


def as_gains(cls: type[Gains], value: Any) -> Gains:
    """`value` as an instance of `cls`: None → defaults, an instance (or subclass instance) as is, a dict /
    path / JSON string through `cls.from_json`."""
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if isinstance(value, Gains):
        raise ValueError(f"expected {cls.__name__}, got {type(value).__name__}")
    if isinstance(value, (Mapping, str, os.PathLike)):
        return cls.from_json(value)
    raise ValueError(f"cannot make {cls.__name__} from {type(value).__name__}")


__all__ = ["Gains", "as_gains", "gain"]
