"""Resolve a run's values from its named setting and the explicit CLI flags (`eval/run.py`).

Every flag that a setting bundles defaults to "unset" (None) on the command line; `resolve` takes the
setting's value for each unset one, so an explicit flag always wins. Rules beyond "flag, else setting":

* `--trajectory random` (or unset) means the setting's sampler ("primitive" in `paper`, "chain" in `clean`);
  every other name is taken as is.
* `--reference_vehicle` unset: the explicit `--vehicle` if given (the designer knows the vehicle flown),
  else the setting's reference vehicle.
* `--gains NAME` picks a built-in gain set (`classical.gain_sets`), `--gains FILE.json` per-controller gains
  from a file on top of the setting's gain set: gains the file does not name, and controllers it does not
  name, keep the setting's values.
* `--motor_noise` unset: the setting's noise; in `--delay_margin` only if the setting puts noise on the
  delay-margin flights.
* `--serial`: no stacking of controllers in one batch and no controller worker processes.

`Resolved.record()` is what the results files store: the setting's name and fields and every resolved value.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from classical.gain_sets import GAIN_SETS, gain_set, gain_set_names
from diffquad.evaluation.settings import Setting


class ResolveError(ValueError):
    """A flag value the resolution rejects (the CLI exits 2 with this message)."""


@dataclass
class Resolved:
    """The values one run uses (see the module docstring)."""

    setting: Setting
    vehicle: str
    reference_vehicle: str
    trajectory: str
    seed: int
    motor_noise: float
    motor_noise_clip: bool
    initial_rotors: str
    gains_source: str
    gains: dict[str, dict[str, Any]]
    controller_options: dict[str, dict[str, Any]]
    scenario_options: dict[str, Any]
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
    extra: dict[str, Any] = field(default_factory=dict)

    def record(self) -> dict[str, Any]:
        """JSON-able: {"setting": name, "setting_values": every field of the setting, "resolved": every value
        this run used}."""
        vals = {k: v for k, v in vars(self).items() if k not in ("setting", "extra")}
        return {"setting": self.setting.name, "setting_values": self.setting.as_dict(), "resolved": vals}


def load_gains_file(path: str, registered: list[str]) -> dict[str, dict]:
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


def resolve_gains(spec: str | None, setting: Setting, names: list[str], registered: list[str]
                  ) -> tuple[str, dict[str, dict]]:
    """(source, {controller: gains}) for `--gains spec` (None: the setting's set)."""
    if spec is None or spec in GAIN_SETS:
        set_name = setting.gains if spec is None else spec
        return set_name, {n: gain_set(set_name, n) for n in names}
    if not Path(spec).is_file():
        raise ResolveError(f"--gains: no such file {spec!r}, and no built-in gain set of that name; allowed "
                           f"sets: {', '.join(gain_set_names())}")
    data = load_gains_file(spec, registered)
    return spec, {n: {**gain_set(setting.gains, n), **data.get(n, {})} for n in names}


def _pick(explicit, default):
    return default if explicit is None else explicit


def resolve(a, setting: Setting, names: list[str], registered: list[str]) -> Resolved:
    """The run's values from parsed CLI args `a` (argparse namespace) and `setting`."""
    exp = a.experiment or "no"
    traj = setting.trajectory if a.trajectory in (None, "random") else a.trajectory
    vehicle = _pick(a.vehicle, setting.vehicle)
    reference = a.reference_vehicle or (a.vehicle if a.vehicle is not None else setting.reference_vehicle)
    noise = a.motor_noise
    if noise is None:
        noise = setting.motor_noise if (not a.delay_margin or setting.delay_margin_motor_noise) else 0.0
    source, gains = resolve_gains(a.gains, setting, names, registered)
    scen = setting.scenario_options_for(exp, when2fail=a.when2fail)
    return Resolved(
        setting=setting, vehicle=vehicle, reference_vehicle=reference, trajectory=traj,
        seed=_pick(a.seed, setting.seed), motor_noise=float(noise), motor_noise_clip=setting.motor_noise_clip,
        initial_rotors=setting.initial_rotors, gains_source=source, gains=gains,
        controller_options={n: setting.options_for(n) for n in names}, scenario_options=scen,
        fail_threshold=_pick(a.fail_threshold, setting.fail_threshold), when2fail_stop=setting.when2fail_stop,
        when2fail_fresh_draws=setting.when2fail_fresh_draws,
        max_intensity=_pick(a.max_intensity, setting.max_intensity),
        intensity_step=_pick(a.intensity_step, setting.intensity_step),
        e_th=_pick(a.e_th, setting.e_th), hover_offset=setting.hover_offset, circle_ramp_s=setting.circle_ramp_s,
        stack=not a.serial, workers=1 if a.serial else a.workers,
    )


__all__ = ["ResolveError", "Resolved", "load_gains_file", "resolve", "resolve_gains"]
