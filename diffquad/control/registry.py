"""Controller registry: registry name → "module:Class", resolved lazily.

The mechanism lives here and names no controller. Controllers are declared by the packages that hold them, as
entry points of the group `diffquad.controllers` in `pyproject.toml` (`geo = "classical.geo:GeoController"`), and
`register()` adds more at run time (tests, user code). Everything else about a controller is declared by
its class (`diffquad.control.controller.Controller` lists the class attributes) and read here through
`info(name)`: its gains class, its built-in gain sets, its per-setting constructor option sets, which gains
are tuned and how, and its capabilities (`registry_order` places it in `--controller all`, entry points being
unordered, ties by name; `accepts_workers`: it receives `workers=`; `accepts_checkpoint`: a learned
controller that takes `checkpoint=`; `differentiable`: its closed loop can be differentiated).

A name whose module (or one of its dependencies) cannot be imported is simply not available.
"""

from __future__ import annotations

import copy
import importlib
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from importlib.metadata import entry_points
from types import MappingProxyType
from typing import Any

import torch

from diffquad.control.gains import Gains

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


_installed: tuple[tuple[str, ...], dict[str, str]] | None = None


def _entry_points() -> dict[str, str]:
    """The installed entry points of `ENTRY_POINT_GROUP`, read again whenever `sys.path` changed (scanning the
    installed distributions costs ~10 ms, and a run asks many times)."""
    global _installed
    key = tuple(sys.path)
    if _installed is None or _installed[0] != key:
        _installed = key, {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}
    return _installed[1]


def registered() -> dict[str, str | type]:
    """Every declared name → target: the installed entry points, then runtime registrations (which win)."""
    table: dict[str, str | type] = dict(_entry_points())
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
        return info(name).order, name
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


#: the gain / option set every controller has: its gains class's defaults, its constructor's defaults
DEFAULT_SET = "default"


@dataclass(frozen=True)
class ControllerInfo:
    """What controller `name`'s class declares (class attributes; the default where it declares nothing).

    gains_class: its `Gains` subclass (None: no gains); gain_sets: set name → gains mapping (`Gains.from_json`
    input, missing gains take the class defaults; "default" → {} always); option_sets: set name → constructor
    keyword arguments (a setting names a set, e.g. "paper"; "default" → {} always); tuned_gains: the gains a
    tuner moves unless told otherwise (empty: not tunable); gain_transforms: gain → `diffquad.optim.params`
    transform for gains not tuned in log space (e.g. a rate in (0, 1): `Logit(0, 1)`); differentiable: its
    closed loop can be differentiated (False: gradient-free tuning only); accepts_workers /
    accepts_checkpoint: it takes `workers=` / `checkpoint=`; order: its `registry_order`."""

    name: str
    cls: type
    gains_class: type[Gains] | None
    gain_sets: Mapping[str, Mapping[str, Any]]
    option_sets: Mapping[str, Mapping[str, Any]]
    tuned_gains: tuple[str, ...]
    gain_transforms: Mapping[str, Any]
    differentiable: bool
    accepts_workers: bool
    accepts_checkpoint: bool
    order: int

    def gain_set(self, set_name: str) -> dict[str, Any]:
        """A copy of the gains mapping of set `set_name` ({}: the class defaults, also for a set it lacks)."""
        return copy.deepcopy(dict(self.gain_sets.get(set_name, {})))

    def options(self, set_name: str) -> dict[str, Any]:
        """A copy of the constructor options of option set `set_name` ({} for a set it lacks)."""
        return copy.deepcopy(dict(self.option_sets.get(set_name, {})))


def _sets(cls: type, attr: str) -> Mapping[str, Mapping[str, Any]]:
    table = getattr(cls, attr, None) or {}
    if not isinstance(table, Mapping) or not all(isinstance(v, Mapping) for v in table.values()):
        raise ValueError(f"{cls.__name__}.{attr} must map set names to mappings, got {table!r}")
    return MappingProxyType({DEFAULT_SET: MappingProxyType({}), **{k: MappingProxyType(dict(v))
                                                                  for k, v in table.items()}})


def info(name: str) -> ControllerInfo:
    """What controller `name` declares (see `ControllerInfo`); errors as `controller_class`."""
    cls = controller_class(name)
    gains_cls = getattr(cls, "gains_class", None)
    tuned = tuple(getattr(cls, "tuned_gains", ()) or ())
    return ControllerInfo(
        name=name, cls=cls, gains_class=gains_cls, gain_sets=_sets(cls, "gain_sets"),
        option_sets=_sets(cls, "option_sets"), tuned_gains=tuned if gains_cls is not None else (),
        gain_transforms=MappingProxyType(dict(getattr(cls, "gain_transforms", None) or {})),
        differentiable=bool(getattr(cls, "differentiable", True)),
        accepts_workers=bool(getattr(cls, "accepts_workers", False)),
        accepts_checkpoint=bool(getattr(cls, "accepts_checkpoint", False)),
        order=int(getattr(cls, "registry_order", 1000)))


def gain_set_names(names: list[str] | None = None) -> list[str]:
    """"default" and every gain set the controllers `names` declare (None: every available controller), in
    order of first appearance."""
    out = [DEFAULT_SET]
    for n in available_controllers() if names is None else names:
        out += [s for s in info(n).gain_sets if s not in out]
    return out


def option_set_names(names: list[str] | None = None) -> list[str]:
    """"default" and every option set the controllers `names` declare (None: every available controller)."""
    out = [DEFAULT_SET]
    for n in available_controllers() if names is None else names:
        out += [s for s in info(n).option_sets if s not in out]
    return out


def learned_controllers() -> list[str]:
    """Available controllers that take a `checkpoint` (learned policies), in `registry_order`."""
    return [n for n in available_controllers() if info(n).accepts_checkpoint]


def tunable_controllers() -> list[str]:
    """Available controllers with a gains class and default tuned gains, in `registry_order`."""
    return [n for n in available_controllers() if info(n).tuned_gains]


def make_controller(name: str, *, gains: Any = None, dt: float = 0.01, device="cpu", dtype=torch.float32,
                    workers: int = 1, **kw: Any):
    """Instantiate controller `name` with `gains` (None: defaults; a gains object, a dict, a JSON path or
    string: the class parses it), control period `dt` (s), `device`, `dtype`, `workers` (passed only to classes
    with `accepts_workers`) and any extra keyword arguments of its constructor."""
    i = info(name)
    if i.accepts_workers:
        kw["workers"] = workers
    return i.cls(gains=gains, dt=dt, device=device, dtype=dtype, **kw)


__all__ = [
    "DEFAULT_SET",
    "ENTRY_POINT_GROUP",
    "ControllerInfo",
    "available_controllers",
    "controller_class",
    "gain_set_names",
    "info",
    "learned_controllers",
    "make_controller",
    "option_set_names",
    "ordered_names",
    "register",
    "registered",
    "tunable_controllers",
    "unregister",
]
