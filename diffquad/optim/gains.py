"""A registered controller's gains as an optimisation problem: which gains, in which space; the gains file.

What is tuned is declared by the controller class (`diffquad.control.registry.info`): `tuned_gains` (the gains
a tuner moves unless told otherwise; docs/tuning.md tabulates them), `gain_transforms` (a gain tuned in
another space than log, e.g. a rate in (0, 1) through `Logit(0, 1)`) and `differentiable` (False:
gradient-free methods only). Every other gain keeps its starting value; `tuned=` selects others; a gain that may be 0 must start > 0
to be tuned in log space. Log-space gains are kept inside `LOG_BOUNDS` by projection.

Every function takes the controller as its registry name or as the `ControllerInfo` that `check_controller`
returns (look it up once, pass it on).

The gains file (`write_gains_file`) is exactly what `eval/run.py --gains` reads: `{"<controller>": {gain:
value, ...}}` with every gain of the controller (tuned and fixed).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from diffquad.control import registry
from diffquad.control.gains import Gains
from diffquad.optim.params import Log, Logit, Param, ParamSpace
from diffquad.optim.rollout import Flight

#: projection box of the log-space gains
LOG_BOUNDS = Log(1e-3, 1e5)


Controller = str | registry.ControllerInfo


def check_controller(ctl: Controller) -> registry.ControllerInfo:
    """What controller `ctl` declares, if it can be tuned (a gains class and default tuned gains), else
    `ValueError` listing the allowed names."""
    if isinstance(ctl, registry.ControllerInfo) and ctl.tuned_gains:
        return ctl
    name = ctl.name if isinstance(ctl, registry.ControllerInfo) else ctl
    try:
        info = registry.info(name)
    except (ValueError, ImportError):
        info = None
    if info is None or not info.tuned_gains:
        raise ValueError(f"controller {name!r} cannot be tuned; allowed: "
                         f"{', '.join(registry.tunable_controllers())}")
    return info


def gains_class(ctl: Controller) -> type[Gains]:
    return check_controller(ctl).gains_class


def transform(ctl: Controller, gain_name: str):
    """The transform of gain `gain_name` of controller `ctl` (`LOG_BOUNDS` unless the class declares one)."""
    return check_controller(ctl).gain_transforms.get(gain_name, LOG_BOUNDS)


def parse_gains(ctl: Controller, data: Any) -> Gains:
    """`ctl`'s gains from a mapping / JSON text / path. Accepts the gains file format (`{"<name>": {...}}`),
    the `Gains.to_json` format and a plain gains mapping. Unknown or invalid gains → `ValueError`."""
    info = check_controller(ctl)
    name, cls = info.name, info.gains_class
    if isinstance(data, (str, os.PathLike)):
        text = str(data)
        if not text.lstrip().startswith("{"):
            try:
                text = Path(text).read_text()
            except OSError as e:
                raise ValueError(f"cannot read gains file {str(data)!r}: {e}") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"gains file {str(data)[:80]!r} is not valid JSON ({e})") from None
    if not isinstance(data, Mapping):
        raise ValueError(f"gains must be a JSON object, got {type(data).__name__}")  # noqa: TRY004 (exit 2)
    if name in data:
        data = data[name]
        if not isinstance(data, Mapping):
            raise ValueError(f"the gains of {name!r} must be a JSON object, got {type(data).__name__}")
    elif data and all(k in registry.registered() for k in data):
        raise ValueError(f"the gains file holds {sorted(data)}, not {name!r}")
    return cls.from_json(dict(data))


def tuned_names(ctl: Controller, tuned: Sequence[str] | None = None) -> tuple[str, ...]:
    """The gains tuned for `ctl` (default: its class's `tuned_gains`); unknown names → `ValueError`."""
    info = check_controller(ctl)
    names = tuple(info.tuned_gains if tuned is None else tuned)
    bad = [n for n in names if n not in info.gains_class.SHAPES]
    if bad or not names:
        raise ValueError(f"cannot tune {bad or 'nothing'} of {info.name!r}; its gains: "
                         f"{', '.join(info.gains_class.SHAPES)}")
    return names


def gain_space(ctl: Controller, tuned: Sequence[str] | None = None) -> ParamSpace:
    """The parameter space of `ctl`'s tuned gains (shapes from the gains class, transforms as declared)."""
    info = check_controller(ctl)
    shapes = info.gains_class.SHAPES
    return ParamSpace([Param(n, shapes[n], transform(info, n)) for n in tuned_names(info, tuned)])


def scaled(ctl: Controller, gains: Gains, names: Sequence[str], factor: float) -> Gains:
    """A copy of controller `ctl`'s `gains` with the gains `names` multiplied by `factor` (> 0);
    Logit-transformed gains are scaled and kept below their upper bound."""
    if not (factor > 0):
        raise ValueError(f"init_scale must be > 0, got {factor!r}")
    info = check_controller(ctl)
    changes = {}
    for n in names:
        v = getattr(gains, n).detach() * factor
        t = transform(info, n)
        if isinstance(t, Logit):
            v = v.clamp(max=t.lo + 0.999 * (t.hi - t.lo))
        changes[n] = v
    return gains.replace(**changes)


def make_builder(ctl: Controller, base: Gains, device="cpu", dtype=torch.float32, **controller_kw: Any):
    """build(values, trials) → `Flight` of a fresh `ctl` controller with `base` gains, the tuned ones replaced
    by `values` (tensors keep their graph)."""
    info = check_controller(ctl)
    if info.accepts_workers:
        controller_kw.setdefault("workers", 1)

    def build(values: Mapping[str, Tensor], trials) -> Flight:
        gains = info.gains_class._unchecked({**base.as_dict(), **values})
        ctrl = info.cls(gains=gains, dt=trials.dt, device=device, dtype=dtype, **controller_kw)
        return Flight(controller=ctrl, trials=trials)

    return build


def gains_with(base: Gains, values: Mapping[str, Any]) -> Gains:
    """A validated copy of `base` with `values` (tensors or lists) in place of its gains."""
    return base.replace(**{k: torch.as_tensor(v, dtype=torch.float64).detach() for k, v in values.items()})


def gains_file_dict(ctl: Controller, gains: Gains) -> dict[str, dict]:
    """`{"<name>": {gain: value}}`: the format `eval/run.py --gains` reads."""
    return {ctl.name if isinstance(ctl, registry.ControllerInfo) else ctl: gains.to_dict()}


def write_gains_file(path: str | os.PathLike, ctl: Controller, gains: Gains) -> Path:
    """Write the gains file atomically; refuses to overwrite (`FileExistsError`)."""
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists; tuning never overwrites a gains file")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(gains_file_dict(ctl, gains), indent=2) + "\n")
    os.replace(tmp, path)
    return path


__all__ = ["LOG_BOUNDS", "check_controller", "gain_space", "gains_class", "gains_file_dict", "gains_with",
           "make_builder", "parse_gains", "scaled", "transform", "tuned_names", "write_gains_file"]
