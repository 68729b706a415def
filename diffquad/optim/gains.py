"""A registered controller's gains as an optimisation problem: which gains, in which space, and the gains file.

What is tuned is declared by the controller class (`diffquad.control.registry.info`): `tuned_gains` (the gains
a tuner moves unless told otherwise; docs/tuning.md tabulates them), `gain_transforms` (a gain tuned in another
space than log, e.g. a rate in (0, 1) through `Logit(0, 1)`) and `differentiable` (False: gradient-free methods
only). Every other gain keeps its starting value; `tuned=` selects others; a gain that may be 0 must start > 0
to be tuned in log space. Log-space gains are kept inside `LOG_BOUNDS` by projection.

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


def check_controller(name: str) -> registry.ControllerInfo:
    """What controller `name` declares, if it can be tuned (a gains class and default tuned gains), else
    `ValueError` listing the allowed names."""
    try:
        info = registry.info(name)
    except (ValueError, ImportError):
        info = None
    if info is None or not info.tuned_gains:
        raise ValueError(f"controller {name!r} cannot be tuned; allowed: "
                         f"{', '.join(registry.tunable_controllers())}")
    return info


def gains_class(name: str) -> type[Gains]:
    return check_controller(name).gains_class


def transform(name: str, gain_name: str):
    """The transform of gain `gain_name` of controller `name` (`LOG_BOUNDS` unless the class declares one)."""
    return check_controller(name).gain_transforms.get(gain_name, LOG_BOUNDS)


def parse_gains(name: str, data: Any) -> Gains:
    """`name`'s gains from a mapping / JSON text / path. Accepts the gains file format (`{"<name>": {...}}`),
    the `Gains.to_json` format and a plain gains mapping. Unknown or invalid gains → `ValueError`."""
    cls = gains_class(name)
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


def tuned_names(name: str, tuned: Sequence[str] | None = None) -> tuple[str, ...]:
    """The gains tuned for `name` (default: its class's `tuned_gains`); unknown names → `ValueError`."""
    info = check_controller(name)
    names = tuple(info.tuned_gains if tuned is None else tuned)
    bad = [n for n in names if n not in info.gains_class.SHAPES]
    if bad or not names:
        raise ValueError(f"cannot tune {bad or 'nothing'} of {name!r}; its gains: "
                         f"{', '.join(info.gains_class.SHAPES)}")
    return names


def gain_space(name: str, tuned: Sequence[str] | None = None) -> ParamSpace:
    """The parameter space of `name`'s tuned gains (shapes from the gains class, transforms as declared)."""
    cls = gains_class(name)
    return ParamSpace([Param(n, cls.SHAPES[n], transform(name, n)) for n in tuned_names(name, tuned)])


def scaled(name: str, gains: Gains, names: Sequence[str], factor: float) -> Gains:
    """A copy of controller `name`'s `gains` with the gains `names` multiplied by `factor` (> 0);
    Logit-transformed gains are scaled and kept below their upper bound."""
    if not (factor > 0):
        raise ValueError(f"init_scale must be > 0, got {factor!r}")
    changes = {}
    for n in names:
        v = getattr(gains, n).detach() * factor
        t = transform(name, n)
        if isinstance(t, Logit):
            v = v.clamp(max=t.lo + 0.999 * (t.hi - t.lo))
        changes[n] = v
    return gains.replace(**changes)


def make_builder(name: str, base: Gains, device="cpu", dtype=torch.float32, **controller_kw: Any):
    """build(values, trials) → `Flight` of a fresh `name` controller with `base` gains, the tuned ones replaced
    by `values` (tensors keep their graph)."""
    cls = gains_class(name)

    def build(values: Mapping[str, Tensor], trials) -> Flight:
        gains = cls._unchecked({**base.as_dict(), **values})
        ctrl = registry.make_controller(name, gains=gains, dt=trials.dt, device=device, dtype=dtype,
                                        **controller_kw)
        return Flight(controller=ctrl, trials=trials)

    return build


def gains_with(base: Gains, values: Mapping[str, Any]) -> Gains:
    """A validated copy of `base` with `values` (tensors or lists) in place of its gains."""
    return base.replace(**{k: torch.as_tensor(v, dtype=torch.float64).detach() for k, v in values.items()})


def gains_file_dict(name: str, gains: Gains) -> dict[str, dict]:
    """`{"<name>": {gain: value}}`: the format `eval/run.py --gains` reads."""
    return {name: gains.to_dict()}


def write_gains_file(path: str | os.PathLike, name: str, gains: Gains) -> Path:
    """Write the gains file atomically; refuses to overwrite (`FileExistsError`)."""
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists; tuning never overwrites a gains file")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(gains_file_dict(name, gains), indent=2) + "\n")
    os.replace(tmp, path)
    return path


__all__ = ["LOG_BOUNDS", "check_controller", "gain_space", "gains_class", "gains_file_dict", "gains_with",
           "make_builder", "parse_gains", "scaled", "transform", "tuned_names", "write_gains_file"]
