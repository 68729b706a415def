"""The tensors an object graph holds, as numbered slots: what makes a stateful closed loop a pure function.

`walk(roots)` visits the objects of a flight (simulator, controller, allocator, reference, sensor noise)
attribute by attribute, item by item, and lists every tensor it holds as a path from a root (`Slots.paths`),
the unique tensors among them (one input per tensor object, however many paths reach it), and every other
value it meets (flags, floats, the names of the classes and functions it passes through) as the structure
(`Slots.structure`), which with the tensors' shapes, dtypes and devices fixes what one control period
computes. `get` and `put` read and replace the object at a path (rebuilding the tuples and named tuples on
the way, bypassing frozen dataclasses), so a period can run on placeholder tensors and its new state be
read back.
"""

from __future__ import annotations

import enum
import types
from dataclasses import dataclass, field

import torch
from torch import Tensor

Path = tuple  # (root name, (kind, key), ...) with kind "a" (attribute) or "i" (item)
_ATOMS = (type(None), bool, int, float, complex, str, bytes)
_NAMED = (torch.dtype, torch.device, torch.layout, torch.memory_format)


@dataclass
class Slots:
    """paths: every path to a tensor, in walk order; index[j]: the unique tensor path j holds (into
    `tensors`); tensors: the unique tensors; structure: (path, description) of everything else met; atoms:
    (path, value) of the numbers, flags and strings among it (to put back after a trace)."""

    paths: list[Path]
    index: list[int]
    tensors: list[Tensor]
    structure: list[tuple[Path, str]]
    atoms: list[tuple[Path, object]] = field(default_factory=list)  # the numbers, flags, strings met

    def tensors_per_path(self) -> list[Tensor]:
        """The tensor at each path, in `paths` order."""
        return [self.tensors[u] for u in self.index]

    def signature(self, arranged=None) -> list:
        """What fixes the traced graph besides the code: the structure, which path holds which unique tensor,
        and each tensor's shape, strides, dtype, device and whether it requires grad (the strides of
        `arranged(t)`, the tensor as the graph takes it, where given)."""
        strides = [(t if arranged is None else arranged(t)).stride() for t in self.tensors]
        metas = [(tuple(t.shape), st, str(t.dtype), str(t.device), t.requires_grad)
                 for t, st in zip(self.tensors, strides)]
        return [[_show(p), s] for p, s in self.structure] + [[_show(p), j] for p, j in zip(self.paths, self.index)] \
            + [list(map(str, m)) for m in metas]


def _show(path: Path) -> str:
    return "/".join([str(path[0])] + [f"{k}:{v!r}" for k, v in path[1:]])


def _describe(obj) -> str | None:
    """A value's description in the structure (None: an object walked into)."""
    if isinstance(obj, _ATOMS):
        return f"{type(obj).__name__}:{obj!r}"
    if isinstance(obj, _NAMED):
        return f"{type(obj).__name__}:{obj}"
    if isinstance(obj, enum.Enum):
        return f"enum:{type(obj).__qualname__}.{obj.name}"
    if isinstance(obj, torch.Generator):
        return "generator"
    if isinstance(obj, (types.FunctionType, types.BuiltinFunctionType, type)):
        return f"fn:{getattr(obj, '__module__', '')}.{getattr(obj, '__qualname__', obj)}"
    if isinstance(obj, types.MethodType):
        return f"method:{obj.__func__.__module__}.{obj.__func__.__qualname__}"
    if isinstance(obj, types.ModuleType):
        return f"module:{obj.__name__}"
    return None


def _children(obj):
    """(kind, key, child) of a container or an object with attributes."""
    if isinstance(obj, dict):
        return [("i", k, v) for k, v in obj.items()]
    if isinstance(obj, (list, tuple)):
        return [("i", i, v) for i, v in enumerate(obj)]
    out = [("a", k, v) for k, v in sorted(vars(obj).items())] if hasattr(obj, "__dict__") else []
    for cls in type(obj).__mro__:
        for k in getattr(cls, "__slots__", ()):
            if k != "__dict__" and hasattr(obj, k):
                out.append(("a", k, getattr(obj, k)))
    return out


def walk(roots: dict[str, object]) -> Slots:
    """The slots of the objects `roots` (name → object). A cycle is cut where it closes (and noted)."""
    s = Slots([], [], [], [], [])
    seen: dict[int, int] = {}

    def visit(obj, path: Path, stack: frozenset) -> None:
        if isinstance(obj, Tensor):
            if id(obj) not in seen:
                seen[id(obj)] = len(s.tensors)
                s.tensors.append(obj)
            s.paths.append(path)
            s.index.append(seen[id(obj)])
            return
        d = _describe(obj)
        if d is not None:
            s.structure.append((path, d))
            if isinstance(obj, _ATOMS):
                s.atoms.append((path, obj))
            return
        if id(obj) in stack:
            s.structure.append((path, "cycle"))
            return
        s.structure.append((path, f"type:{type(obj).__module__}.{type(obj).__qualname__}"))
        inner = stack | {id(obj)}
        for kind, key, child in _children(obj):
            visit(child, path + ((kind, key),), inner)

    for name, obj in roots.items():
        visit(obj, (name,), frozenset())
    return s


def get(roots: dict[str, object], path: Path):
    """The object at `path`."""
    obj = roots[path[0]]
    for kind, key in path[1:]:
        obj = obj[key] if kind == "i" else getattr(obj, key)
    return obj


def put(roots: dict[str, object], path: Path, value) -> None:
    """Replace the object at `path` with `value` (a tuple on the way is rebuilt and put in its parent)."""
    if len(path) == 1:
        roots[path[0]] = value
        return
    parent = get(roots, path[:-1])
    kind, key = path[-1]
    if kind == "a":
        object.__setattr__(parent, key, value)  # also through a frozen dataclass
    elif isinstance(parent, tuple):
        items = list(parent)
        items[key] = value
        put(roots, path[:-1], type(parent)(*items) if hasattr(parent, "_fields") else type(parent)(items))
    else:
        parent[key] = value
