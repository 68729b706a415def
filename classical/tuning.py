"""Which gains of each classical controller are tuned, how, and the gains files of `train/tune_gains.py`.

Tuned by default (everything else keeps its starting value):

| controller | tuned gains (numbers) | transform |
|---|---|---|
| `geo` | kx, kv, kR, kw (12) | log |
| `geo-a` | geo's 12 + gamma_x (3), c_x (1), gamma_R (3), c_R (1) = 20 | log |
| `l1geo` | geo's 12 + as_v (3), as_w (3) = 18 (the predictor's Hurwitz poles, 1/s) | log |
| `indi-a` | geo's 12 + lms_rate (4) = 16 | log; lms_rate logit in (0, 1) |
| `mpc` (gradient-free only) | w_pos, w_vel, w_att, w_rate (12) | log |
| `l1mpc` (gradient-free only) | mpc's 12 + as_v, as_w (6) = 18 | log |

Excluded by default, because they are bounds, filter settings or regularisers rather than feedback gains (a
gradient through them says little and a tuner would happily open a bound): geo-a's bound_x, bound_R (box
bounds of the estimates); l1geo's w_thrust, w_moment1, w_moment2 (low-pass bandwidths); indi-a's
filter_cutoff (Butterworth cutoff), lms_eps (regulariser), eff_min, eff_max (effectiveness bounds); mpc's
w_thrust and terminal_scale. `tuned=` selects others; a gain that may be 0 must start > 0 to be tuned in log
space. Log-space gains are kept inside [1e-3, 1e5] by projection.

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

from classical.gains import Gains
from diffquad.control.registry import controller_class, make_controller
from diffquad.optim.params import Log, Logit, Param, ParamSpace
from diffquad.optim.rollout import Flight

_GEO = ("kx", "kv", "kR", "kw")
_MPC = ("w_pos", "w_vel", "w_att", "w_rate")
#: controller → gains tuned by default
TUNED: dict[str, tuple[str, ...]] = {
    "geo": _GEO,
    "geo-a": (*_GEO, "gamma_x", "c_x", "gamma_R", "c_R"),
    "l1geo": (*_GEO, "as_v", "as_w"),
    "indi-a": (*_GEO, "lms_rate"),
    "mpc": _MPC,
    "l1mpc": (*_MPC, "as_v", "as_w"),
}
#: controllers whose closed loop cannot be differentiated (an optimisation solver inside): gradient-free only
GRADIENT_FREE_ONLY = ("mpc", "l1mpc")
#: gains with a transform other than log space
TRANSFORMS = {"lms_rate": Logit(0.0, 1.0)}
#: projection box of the log-space gains
LOG_BOUNDS = Log(1e-3, 1e5)


def check_controller(name: str) -> str:
    """`name` if it has a tuning table, else `ValueError` listing the allowed names."""
    if name not in TUNED:
        raise ValueError(f"controller {name!r} cannot be tuned; allowed: {', '.join(TUNED)}")
    return name


def gains_class(name: str) -> type[Gains]:
    return controller_class(check_controller(name)).gains_class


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
    elif data and all(k in TUNED for k in data):
        raise ValueError(f"the gains file holds {sorted(data)}, not {name!r}")
    return cls.from_json(dict(data))


def tuned_names(name: str, tuned: Sequence[str] | None = None) -> tuple[str, ...]:
    """The gains tuned for `name` (default `TUNED[name]`); unknown names → `ValueError`."""
    cls = gains_class(name)
    names = tuple(TUNED[name] if tuned is None else tuned)
    bad = [n for n in names if n not in cls.SHAPES]
    if bad or not names:
        raise ValueError(f"cannot tune {bad or 'nothing'} of {name!r}; its gains: {', '.join(cls.SHAPES)}")
    return names


def gain_space(name: str, tuned: Sequence[str] | None = None) -> ParamSpace:
    """The parameter space of `name`'s tuned gains (shapes from the gains class, transforms as documented)."""
    cls = gains_class(name)
    return ParamSpace([Param(n, cls.SHAPES[n], TRANSFORMS.get(n, LOG_BOUNDS)) for n in tuned_names(name, tuned)])


def scaled(gains: Gains, names: Sequence[str], factor: float) -> Gains:
    """A copy with the gains `names` multiplied by `factor` (> 0); Logit-transformed gains are scaled and
    kept below their upper bound."""
    if not (factor > 0):
        raise ValueError(f"init_scale must be > 0, got {factor!r}")
    changes = {}
    for n in names:
        v = getattr(gains, n).detach() * factor
        t = TRANSFORMS.get(n)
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
        ctrl = make_controller(name, gains=gains, dt=trials.dt, device=device, dtype=dtype, **controller_kw)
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


__all__ = ["GRADIENT_FREE_ONLY", "TRANSFORMS", "TUNED", "check_controller", "gain_space", "gains_class",
           "gains_file_dict", "gains_with", "make_builder", "parse_gains", "scaled", "tuned_names",
           "write_gains_file"]
