"""One run record: `resolve(setting, controllers, **overrides)` → `RunConfig`, frozen and validated.

`resolve` is the one place a run's values come from: evaluation (`eval/run.py`, the harness functions given
keyword arguments), gain tuning (`diffquad.optim.tune`), the comparison after tuning and the Python API all
call it, and every results or run file stores the record it returns (`RunConfig.record()`). A setting
(`diffquad.evaluation.settings`) is data; `Overrides` are what a caller sets over it. Every setting-backed
override defaults to "unset" (None) and takes the setting's value; the other fields (number of trials, trial
length, control period, device, ...) have their one default in `Overrides`. Rules beyond "override, else
setting":

* `setting` None: `DEFAULT_SETTING` ("paper"), for the CLIs and the Python API alike.
* `trajectory="random"` (or unset) means the setting's sampler ("primitive" in `paper`, "random", the
  primitive chain, in `clean`); every other name is taken as is.
* `reference_vehicle` unset: the explicit `vehicle` if given (the designer knows the vehicle flown), else the
  setting's reference vehicle.
* `gains=NAME` picks a gain set the controllers declare (`gain_sets` of each class; "default": the gains
  classes' defaults; a controller lacking the set flies its defaults), `gains=FILE.json` per-controller gains
  from a file on top of the setting's gain set: gains the file does not name, and controllers it does not
  name, keep the setting's values.
* the constructor options of each controller: its class's option set named by the setting (`options`).
* `motor_noise` unset: the setting's noise; in the delay-margin run mode only if the setting puts noise on
  the delay-margin flights.
* `scenario_options` are merged over the setting's scenario variants of the experiment (and, in the
  when2fail run mode, its when2fail variants).

`RunConfig.record()` is what the results files store: the setting's name and fields and every value of the
record (schema in docs/eval.md, "Output files").
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import torch

from diffquad.control import registry
from diffquad.core.vehicles import VEHICLES
from diffquad.evaluation.config import InputError, check_choice, check_float, check_int
from diffquad.evaluation.metrics import E_MAX
from diffquad.evaluation.settings import INITIAL_ROTORS, WHEN2FAIL_STOPS, Setting, get_setting
from diffquad.scenarios import SCENARIO_CLASSES
from diffquad.trajectories import TRAJECTORIES

#: the run modes of `resolve(run_mode=...)`
MODES = ("normal", "when2fail", "delay_margin")
COMPILE_MODES = (False, True, "aoti")  # eager; torch.compile; the cached AOTInductor period (`fly`'s compile)

#: a value `resolve` rejects is an `InputError` (the CLIs exit 2 with its message)
ResolveError = InputError


@dataclass(frozen=True)
class Overrides:
    """What a caller sets over a setting. Setting-backed values (None: the setting's): experiment ("no" when
    unset), trajectory, vehicle, reference_vehicle, motor_noise (rad/s), gains (a set name or a file), seed,
    fail_threshold, max_intensity, intensity_step, e_th (m). The rest have their one default here:
    `run_mode` "normal", "when2fail" or "delay_margin"; `stack`: fly all controllers in one batch; `workers`:
    worker processes of controllers that take them; `num_trials` paired trials of `duration` s at control
    period `dt` s; `intensity` None (normal-mode ranges) or a when2fail intensity; `e_max` (m) failure
    threshold; `compile`: the compiled closed loop (`COMPILE_MODES`, as `fly` takes them); `device` /
    `dtype`; `trajectory_options` for the trajectory sampler; `scenario_options` for `make_scenario`, over the
    setting's."""

    experiment: str | None = None
    trajectory: str | None = None
    vehicle: str | None = None
    reference_vehicle: str | None = None
    motor_noise: float | None = None
    gains: str | None = None
    seed: int | None = None
    fail_threshold: float | None = None
    max_intensity: float | None = None
    intensity_step: float | None = None
    e_th: float | None = None
    run_mode: str = "normal"
    stack: bool = True
    workers: int = 1
    num_trials: int = 100
    intensity: float | None = None
    dt: float = 0.01
    duration: float = 5.0
    e_max: float = E_MAX
    compile: bool | str = False
    device: torch.device | str = "cpu"
    dtype: torch.dtype = torch.float32
    trajectory_options: Mapping[str, Any] = field(default_factory=dict)
    scenario_options: Mapping[str, Any] = field(default_factory=dict)


_OVERRIDES = tuple(f.name for f in dataclasses.fields(Overrides))


def _frozen(d: Mapping[str, Mapping[str, Any]]) -> Mapping[str, Mapping[str, Any]]:
    return MappingProxyType({k: MappingProxyType(dict(v)) for k, v in d.items()})


def _json(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {k: _json(x) for k, x in v.items()}
    if isinstance(v, (tuple, list)):
        return [_json(x) for x in v]
    if isinstance(v, (torch.device, torch.dtype)):
        return str(v)
    return v


@dataclass(frozen=True)
class RunConfig:
    """The values one run uses, built by `resolve` (module docstring; the fields are those of `Overrides`
    resolved against `setting`, plus what the setting alone decides: `motor_noise_clip`, `initial_rotors`,
    `when2fail_stop`, `when2fail_fresh_draws`, `hover_offset` m, `circle_ramp_s` s). `controllers`: the
    names the run was resolved for; `gains` / `controller_options`: controller → gains / constructor keyword
    arguments (read-only); `gains_source`: the gain set or file they came from.

    Validated at construction (`InputError`); `replace(**fields)` and `build(base, **fields)` make new,
    again validated records."""

    setting: Setting
    controllers: tuple[str, ...]
    experiment: str
    run_mode: str
    trajectory: str
    vehicle: str
    reference_vehicle: str
    seed: int
    num_trials: int
    intensity: float | None
    dt: float
    duration: float
    motor_noise: float
    motor_noise_clip: bool
    initial_rotors: str
    e_max: float
    gains_source: str
    gains: Mapping[str, Mapping[str, Any]]
    controller_options: Mapping[str, Mapping[str, Any]]
    scenario_options: Mapping[str, Any]
    trajectory_options: Mapping[str, Any]
    fail_threshold: float
    when2fail_stop: str
    when2fail_fresh_draws: bool
    max_intensity: float | None
    intensity_step: float | None
    e_th: float
    hover_offset: float
    circle_ramp_s: float
    stack: bool
    workers: int
    compile: bool | str
    device: torch.device
    dtype: torch.dtype

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen: normalise in place)
        check_choice("experiment", self.experiment, tuple(SCENARIO_CLASSES))  # live: register() works
        check_choice("run mode", self.run_mode, MODES)
        check_choice("trajectory", self.trajectory, TRAJECTORIES)
        check_choice("vehicle", self.vehicle, VEHICLES)
        check_choice("reference vehicle", self.reference_vehicle, VEHICLES)
        check_choice("initial_rotors", self.initial_rotors, INITIAL_ROTORS)
        check_choice("when2fail stop rule", self.when2fail_stop, WHEN2FAIL_STOPS)
        for name, lo in (("seed", 0), ("num_trials", 1), ("workers", 1)):
            set_(name, check_int(name, getattr(self, name), lo))
        for name, strict in (("dt", True), ("duration", True), ("e_max", True), ("motor_noise", False),
                             ("fail_threshold", False), ("e_th", True)):
            set_(name, check_float(name, getattr(self, name), strict=strict))
        for name in ("motor_noise_clip", "when2fail_fresh_draws", "stack"):
            set_(name, bool(getattr(self, name)))
        if self.compile not in COMPILE_MODES:
            raise InputError(f"compile must be one of {COMPILE_MODES}, got {self.compile!r}")
        try:
            set_("device", torch.device(self.device))
        except (RuntimeError, TypeError) as e:
            raise InputError(f"bad device {self.device!r}: {e}") from None
        for name in ("gains", "controller_options"):
            set_(name, _frozen(getattr(self, name)))
        for name in ("scenario_options", "trajectory_options"):
            set_(name, MappingProxyType(dict(getattr(self, name) or {})))
        set_("controllers", tuple(self.controllers))

    def record(self) -> dict[str, Any]:
        """JSON-able: {"setting": name, "setting_values": every field of the setting, "resolved": every other
        field of this record}."""
        vals = {f.name: _json(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name != "setting"}
        return {"setting": self.setting.name, "setting_values": self.setting.as_dict(), "resolved": vals}

    def replace(self, **fields_: Any) -> RunConfig:
        """A copy with `fields_` replaced (validated again; no setting rule is re-applied)."""
        return dataclasses.replace(self, **fields_)

    @classmethod
    def build(cls, base: RunConfig | None = None, **fields_: Any) -> RunConfig:
        """`base` with `fields_` replaced, or without `base` `resolve(setting, controllers, **fields_)`
        (`setting` and `controllers` may be among `fields_`). Names that are neither fields nor overrides are
        scenario options (merged over the record's), e.g. `mode="scaled"`, `delay=0.05`."""
        names = {f.name for f in dataclasses.fields(cls)} if base is not None else set(_OVERRIDES)
        known = {k: v for k, v in fields_.items() if k in names or (base is None and k in ("setting", "controllers"))}
        extra = {k: v for k, v in fields_.items() if k not in known}
        if base is None:
            if extra:
                known["scenario_options"] = {**known.get("scenario_options", {}), **extra}
            return resolve(known.pop("setting", None), known.pop("controllers", ()), **known)
        if extra:
            known["scenario_options"] = {**base.scenario_options, **known.get("scenario_options", {}), **extra}
        return dataclasses.replace(base, **known)


def load_gains_file(path: str, registered: Sequence[str]) -> dict[str, dict]:
    """{controller: gains} of a JSON file; `InputError` for a missing / malformed file or unknown names."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"--gains: cannot read {path!r}: {e}") from None
    except json.JSONDecodeError as e:
        raise InputError(f"--gains: {path!r} is not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise InputError(f'--gains: {path!r} must hold a JSON object {{"<controller>": {{gains}}, ...}}, got '
                           f"{type(data).__name__}")
    for k, v in data.items():
        if k not in registered:
            raise InputError(f"--gains: unknown controller {k!r} in {path!r}; allowed: {', '.join(registered)}")
        if not isinstance(v, dict):
            raise InputError(f"--gains: the gains of {k!r} must be a JSON object, got {type(v).__name__}")
        for g, x in v.items():
            if not _numeric(x):
                raise InputError(f"--gains: {k}.{g} in {path!r} must be a number or a list of numbers, got {x!r}")
    return data


def _numeric(x) -> bool:
    if isinstance(x, list):
        return bool(x) and all(_numeric(v) for v in x)
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def resolve_gains(spec: str | None, setting: Setting, names: Sequence[str],
                  registered: Sequence[str] | None = None) -> tuple[str, dict[str, dict]]:
    """(source, {controller: gains}) for `gains=spec` (None: the setting's set). `registered`: the names a gains
    file may hold (default: every registered controller)."""
    infos = {n: registry.info(n) for n in names}
    known = list(dict.fromkeys(s for i in infos.values() for s in i.gain_sets)) or [registry.DEFAULT_SET]
    if spec is None or spec in known or spec == setting.gains:
        set_name = setting.gains if spec is None else spec
        return set_name, {n: infos[n].gain_set(set_name) for n in names}
    if not Path(spec).is_file():
        raise InputError(f"--gains: no such file {spec!r}, and no built-in gain set of that name; allowed "
                           f"sets: {', '.join(known)}")
    data = load_gains_file(spec, list(registry.registered()) if registered is None else registered)
    return spec, {n: {**infos[n].gain_set(setting.gains), **data.get(n, {})} for n in names}


def recorded_gains(x):
    """Gains as recorded: float32 values at 7 significant digits (6.0533, not 6.053299903869629)."""
    if isinstance(x, dict):
        return {k: recorded_gains(v) for k, v in x.items()}
    if isinstance(x, list):
        return [recorded_gains(v) for v in x]
    return float(f"{x:.7g}") if isinstance(x, float) else x


def _pick(explicit, default):
    return default if explicit is None else explicit


def resolve(setting: str | Setting | None = None, controllers: Sequence[str] = (),
            overrides: Overrides | None = None, **kw: Any) -> RunConfig:
    """The record of a run of `controllers` in `setting` (a name or a `Setting`; None: `DEFAULT_SETTING`)
    with `overrides` (an `Overrides`, or its fields as keyword arguments, which win over it). Pure: the same
    arguments give an equal record. Unknown names, settings or values → `InputError` naming the value and
    what is allowed."""
    unknown = sorted(set(kw) - set(_OVERRIDES))
    if unknown:
        raise InputError(f"unknown override(s) {unknown}; allowed: {', '.join(_OVERRIDES)}")
    o = dataclasses.replace(overrides or Overrides(), **kw)
    try:
        setting = get_setting(setting)
        names = list(dict.fromkeys(controllers))
        infos = {n: registry.info(n) for n in names}
    except (ValueError, ImportError) as e:
        raise InputError(str(e)) from None
    exp = o.experiment or "no"
    noise = o.motor_noise
    if noise is None:
        noise = setting.motor_noise if (o.run_mode != "delay_margin" or setting.delay_margin_motor_noise) else 0.0
    source, gains = resolve_gains(o.gains, setting, names)
    scen = {**setting.scenario_options_for(exp, when2fail=o.run_mode == "when2fail"), **(o.scenario_options or {})}
    return RunConfig(
        setting=setting, controllers=tuple(names), experiment=exp, run_mode=o.run_mode,
        trajectory=setting.trajectory if o.trajectory in (None, "random") else o.trajectory,
        vehicle=_pick(o.vehicle, setting.vehicle),
        reference_vehicle=o.reference_vehicle or _pick(o.vehicle, setting.reference_vehicle),
        seed=_pick(o.seed, setting.seed), num_trials=o.num_trials, intensity=o.intensity, dt=o.dt,
        duration=o.duration, motor_noise=noise, motor_noise_clip=setting.motor_noise_clip,
        initial_rotors=setting.initial_rotors, e_max=o.e_max, gains_source=source, gains=gains,
        controller_options={n: infos[n].options(setting.options) for n in names},
        scenario_options=scen, trajectory_options=o.trajectory_options,
        fail_threshold=_pick(o.fail_threshold, setting.fail_threshold), when2fail_stop=setting.when2fail_stop,
        when2fail_fresh_draws=setting.when2fail_fresh_draws,
        max_intensity=_pick(o.max_intensity, setting.max_intensity),
        intensity_step=_pick(o.intensity_step, setting.intensity_step),
        e_th=_pick(o.e_th, setting.e_th), hover_offset=setting.hover_offset, circle_ramp_s=setting.circle_ramp_s,
        stack=o.stack, workers=o.workers, compile=o.compile, device=o.device, dtype=o.dtype,
    )


__all__ = ["MODES", "Overrides", "ResolveError", "RunConfig", "load_gains_file", "recorded_gains", "resolve",
           "resolve_gains"]
