"""Controller registry: registry name → "module:Class", resolved lazily.

The mechanism lives here and names no controller. Controllers are declared by the packages that hold them, as
entry points of the group `diffquad.controllers` in `pyproject.toml` (`geo = "classical.geo:GeoController"`), and
`register()` adds more at run time (tests, user code). A class sets `registry_order` (int, smaller first) to place
itself in `--controller all` (entry points are unordered); ties break by name. A class that can spread its work
over processes sets `accepts_workers = True` and receives `workers=`.

A name whose module (or one of its dependencies) cannot be imported is simply not available.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any

import torch

#: entry-point group that declares controllers
ENTRY_POINT_GROUP = "diffquad.controllers"

_runtime: dict[str, str | type] = {}


def register(name: str, target: str | type) -> None:
    """Register `target` ("module:Class" or a class) as controller `name` (replaces an earlier entry)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"controller name must be a non-empty string, got {name!r}")
    if not (isinstance(target, type) or (isinstance(target, str) and ":" in target)):
        raise ValueError(f"controller {name!r}: target must be a class or 'module:Class', got {target!r}")
    _runtime[name] = target


def unregister(name: str) -> None:
    """Remove a controller added with `register` (entry points stay)."""
    _runtime.pop(name, None)


def registered() -> dict[str, str | type]:
    """Every declared name → target: the installed entry points, then runtime registrations (which win)."""
    table: dict[str, str | type] = {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}
    table.update(_runtime)
    return table


def controller_class(name: str) -> type:
    """The class registered as `name` (imports its module). Unknown name → `ValueError` listing the allowed
    names; a known name whose module cannot be imported → `ImportError`."""
    table = registered()
    if name not in table:
        raise ValueError(f"unknown controller {name!r}; allowed: {ordered_names(table)}")
    target = table[name]
    if isinstance(target, type):
        return target
    module, _, cls = target.partition(":")
    try:
        return getattr(importlib.import_module(module), cls)
    except (ImportError, AttributeError) as e:
        raise ImportError(f"controller {name!r} ({target}) is not available: {e}") from e


def _order_key(name: str, table: dict[str, str | type]) -> tuple[int, str]:
    try:
        return int(getattr(controller_class(name), "registry_order", 1000)), name
    except ImportError:
        return 10**9, name


def ordered_names(table: dict[str, str | type] | None = None) -> list[str]:
    """Every declared name, in `registry_order` (unimportable ones last)."""
    table = registered() if table is None else table
    return sorted(table, key=lambda n: _order_key(n, table))


def available_controllers() -> list[str]:
    """Declared names whose class imports, in `registry_order`: what `--controller all` runs."""
    out = []
    for name in ordered_names():
        try:
            controller_class(name)
        except ImportError:
            continue
        out.append(name)
    return out


def make_controller(name: str, *, gains: Any = None, dt: float = 0.01, device="cpu", dtype=torch.float32,
                    workers: int = 1, **kw: Any):
    """Instantiate controller `name` with `gains` (None: defaults; a gains object, a dict, a JSON path or
    string: the class parses it), control period `dt` (s), `device`, `dtype`, `workers` (passed only to classes
    with `accepts_workers`) and any extra keyword arguments of its constructor."""
    cls = controller_class(name)
    if getattr(cls, "accepts_workers", False):
        kw["workers"] = workers
    return cls(gains=gains, dt=dt, device=device, dtype=dtype, **kw)


__all__ = [
    "ENTRY_POINT_GROUP",
    "available_controllers",
    "controller_class",
    "make_controller",
    "ordered_names",
    "register",
    "registered",
    "unregister",
]
