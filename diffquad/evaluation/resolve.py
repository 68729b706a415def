"""Resolve a run's values from its named setting and the explicit overrides (CLI flags, keyword arguments).

`resolve(setting, controllers, **overrides)` is the one resolver: evaluation (`eval/run.py`), gain tuning
(`diffquad.optim.tune`) and the Python API call it. Every override defaults to "unset" (None); `resolve` takes
the setting's value for each unset one, so an explicit value always wins. Rules beyond "override, else
setting":

* `trajectory="random"` (or unset) means the setting's sampler ("primitive" in `paper`, "chain" in `clean`);
  every other name is taken as is.
* `reference_vehicle` unset: the explicit `vehicle` if given (the designer knows the vehicle flown), else the
  setting's reference vehicle.
* `gains=NAME` picks a gain set the controllers declare (`gain_sets` of each class; "default": the gains
  classes' defaults; a controller lacking the set flies its defaults), `gains=FILE.json` per-controller gains
  from a file on top of the setting's gain set: gains the file does not name, and controllers it does not
  name, keep the setting's values.
* the constructor options of each controller: its class's option set named by the setting (`options`).
* `motor_noise` unset: the setting's noise; in the delay-margin mode only if the setting puts noise on the
  delay-margin flights.
* `serial=True`: no stacking of controllers in one batch and no controller worker processes.

`Resolved.record()` is what the results files store: the setting's name and fields and every resolved value.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from diffquad.control import registry
from diffquad.core.vehicles import VEHICLES
from diffquad.evaluation.config import RunConfig, check_choice, check_float, check_int
from diffquad.evaluation.settings import Setting, get_setting
from diffquad.scenarios import SCENARIO_CLASSES
from diffquad.trajectories import TRAJECTORIES

#: the run modes of `resolve(mode=...)`
MODES = ("normal", "when2fail", "delay_margin")


class ResolveError(ValueError):
    """A value the resolution rejects (the CLI exits 2 with this message)."""


@dataclass(frozen=True)
class Overrides:
    """What a caller sets over a setting (None: the setting's value). `mode`: "normal", "when2fail" or
    "delay_margin"; `serial`: no stacked batch, no worker processes; `workers`: worker processes of
    controllers that take them."""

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
    mode: str = "normal"
    serial: bool = False
    workers: int = 1


_OVERRIDES = tuple(f.name for f in dataclasses.fields(Overrides))


def _frozen(d: Mapping[str, Mapping[str, Any]]) -> Mapping[str, Mapping[str, Any]]:
    return MappingProxyType({k: MappingProxyType(dict(v)) for k, v in d.items()})


@dataclass(frozen=True)
class Resolved:
    """The values one run uses (see the module docstring); validated at construction (`ResolveError`).
    gains / controller_options: controller → gains mapping / constructor keyword arguments (read-only)."""

    setting: Setting
    controllers: tuple[str, ...]
    experiment: str
    mode: str
    vehicle: str
    reference_vehicle: str
    trajectory: str
    seed: int
    motor_noise: float
    motor_noise_clip: bool
    initial_rotors: str
    gains_source: str
    gains: Mapping[str, Mapping[str, Any]]
    controller_options: Mapping[str, Mapping[str, Any]]
    scenario_options: Mapping[str, Any]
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

    def __post_init__(self) -> None:
        try:
            check_choice("experiment", self.experiment, tuple(SCENARIO_CLASSES))
            check_choice("mode", self.mode, MODES)
            check_choice("trajectory", self.trajectory, TRAJECTORIES)
            check_choice("vehicle", self.vehicle, VEHICLES)
            check_choice("reference vehicle", self.reference_vehicle, VEHICLES)
            object.__setattr__(self, "seed", check_int("seed", self.seed, 0))
            object.__setattr__(self, "motor_noise", check_float("motor_noise", self.motor_noise))
            object.__setattr__(self, "workers", check_int("workers", self.workers, 1))
        except ValueError as e:
            raise ResolveError(str(e)) from None
        for name in ("gains", "controller_options"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        object.__setattr__(self, "scenario_options", MappingProxyType(dict(self.scenario_options)))
        object.__setattr__(self, "controllers", tuple(self.controllers))

    def record(self) -> dict[str, Any]:
        """JSON-able: {"setting": name, "setting_values": every field of the setting, "resolved": every value
        this run used}."""
        vals: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "setting":
                continue
            if f.name in ("gains", "controller_options"):
                v = {k: dict(x) for k, x in v.items()}
            elif isinstance(v, Mapping):
                v = dict(v)
            elif isinstance(v, tuple):
                v = list(v)
            vals[f.name] = v
        return {"setting": self.setting.name, "setting_values": self.setting.as_dict(), "resolved": vals}

    def run_config(self, **fields_: Any) -> RunConfig:
        """The `RunConfig` of this run's trials (vehicle, reference, trajectory, seed, motor noise, initial
        rotors, scenario options, stacking); `fields_` sets the rest (num_trials, duration, device, intensity,
        ...; `scenario_options` given here are merged over the resolved ones)."""
        scen = {**self.scenario_options, **dict(fields_.pop("scenario_options", None) or {})}
        return RunConfig(experiment=self.experiment, trajectory=self.trajectory, seed=self.seed,
                         vehicle=self.vehicle, reference_vehicle=self.reference_vehicle,
                         motor_noise=self.motor_noise, motor_noise_clip=self.motor_noise_clip,
                         initial_rotors=self.initial_rotors, stack=self.stack, scenario_options=scen,
                         **fields_)


def load_gains_file(path: str, registered: Sequence[str]) -> dict[str, dict]:
    """{controller: gains} of a JSON file; `ResolveError` for a missing / malformed file or unknown names."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as e:
        raise ResolveError(f"--gains: cannot read {path!r}: {e}") from None
    except json.JSONDecodeError as e:
        raise ResolveError(f"--gains: {path!r} is not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise ResolveError(f'--gains: {path!r} must hold a JSON object {{"<controller>": {{gains}}, ...}}, got '
                           f"{type(data).__name__}")
    for k, v in data.items():
        if k not in registered:
            raise ResolveError(f"--gains: unknown controller {k!r} in {path!r}; allowed: {', '.join(registered)}")
        if not isinstance(v, dict):
            raise ResolveError(f"--gains: the gains of {k!r} must be a JSON object, got {type(v).__name__}")
        for g, x in v.items():
            if not _numeric(x):
                raise ResolveError(f"--gains: {k}.{g} in {path!r} must be a number or a list of numbers, got {x!r}")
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
        raise ResolveError(f"--gains: no such file {spec!r}, and no built-in gain set of that name; allowed "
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
            overrides: Overrides | None = None, **kw: Any) -> Resolved:
    """The values of a run of `controllers` in `setting` (a name or a `Setting`; None: `DEFAULT_SETTING`)
    with `overrides` (an `Overrides`, or its fields as keyword arguments, which win over it). Unknown names,
    settings or values → `ResolveError` naming the value and what is allowed."""
    unknown = sorted(set(kw) - set(_OVERRIDES))
    if unknown:
        raise ResolveError(f"unknown override(s) {unknown}; allowed: {', '.join(_OVERRIDES)}")
    o = dataclasses.replace(overrides or Overrides(), **kw)
    try:
        setting = get_setting(setting)
    except ValueError as e:
        raise ResolveError(str(e)) from None
    names = list(dict.fromkeys(controllers))
    try:
        infos = {n: registry.info(n) for n in names}
    except (ValueError, ImportError) as e:
        raise ResolveError(str(e)) from None
    exp = o.experiment or "no"
    delay_margin = o.mode == "delay_margin"
    noise = o.motor_noise
    if noise is None:
        noise = setting.motor_noise if (not delay_margin or setting.delay_margin_motor_noise) else 0.0
    source, gains = resolve_gains(o.gains, setting, names)
    return Resolved(
        setting=setting, controllers=tuple(names), experiment=exp, mode=o.mode,
        vehicle=_pick(o.vehicle, setting.vehicle),
        reference_vehicle=o.reference_vehicle or _pick(o.vehicle, setting.reference_vehicle),
        trajectory=setting.trajectory if o.trajectory in (None, "random") else o.trajectory,
        seed=_pick(o.seed, setting.seed), motor_noise=noise, motor_noise_clip=setting.motor_noise_clip,
        initial_rotors=setting.initial_rotors, gains_source=source, gains=gains,
        controller_options={n: infos[n].options(setting.options) for n in names},
        scenario_options=setting.scenario_options_for(exp, when2fail=o.mode == "when2fail"),
        fail_threshold=_pick(o.fail_threshold, setting.fail_threshold), when2fail_stop=setting.when2fail_stop,
        when2fail_fresh_draws=setting.when2fail_fresh_draws,
        max_intensity=_pick(o.max_intensity, setting.max_intensity),
        intensity_step=_pick(o.intensity_step, setting.intensity_step),
        e_th=_pick(o.e_th, setting.e_th), hover_offset=setting.hover_offset, circle_ramp_s=setting.circle_ramp_s,
        stack=not o.serial, workers=1 if o.serial else o.workers,
    )


__all__ = ["recorded_gains", "MODES", "Overrides", "ResolveError", "Resolved", "load_gains_file", "resolve", "resolve_gains"]
