"""Trial sampling: the paired trials of one run (vehicles, reference models, disturbances, trajectories).

Paired comparison: the scenario and the trajectories are sampled once per run from generators seeded with the
run seed, and every controller flies exactly the same trials (same vehicles, reference models, disturbances,
wind gusts and trajectories), each in a fresh `QuadSim`.

Trials: `num_trials` envs in one batch, `duration` s from rest at the origin (hover rotor speeds; the
simulator's latency buffer starts filled with the hover command), control at 1/dt Hz. Sampled trajectories
are kept within the vehicle's thrust: `max_accel = ACCEL_MARGIN · T_max / m` of the nominal vehicle (envs
beyond it are resampled).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.core.state import QuadState
from diffquad.evaluation.config import InputError, generator
from diffquad.evaluation.resolve import RunConfig
from diffquad.scenarios import ScenarioSample, make_scenario
from diffquad.trajectories import Trajectory, make_trajectory

#: sampled trajectories keep their peak mass-normalised thrust below this fraction of the vehicle's T_max / m
ACCEL_MARGIN = 0.9


@dataclass(eq=False)
class Trials:
    """One set of paired trials: everything every controller flies, sampled once from `config`.

    `true_params` / `reference_params` [B] (the simulated vehicle and the model the controllers are built
    with), `sample` the scenario draw (its `disturbances` are rebuilt for every simulator, so each gets a
    fresh wind model with the same gusts), `trajectory` [B], `init_state` [B] or None (hover at the origin).
    """

    config: RunConfig
    nominal: QuadParams
    sample: ScenarioSample
    true_params: QuadParams
    reference_params: QuadParams
    trajectory: Trajectory
    init_state: QuadState | None = None

    # the run's identity, read by results files and plots
    experiment = property(lambda self: self.config.experiment)
    trajectory_name = property(lambda self: self.config.trajectory)
    intensity = property(lambda self: self.config.intensity)
    num_trials = property(lambda self: self.config.num_trials)
    seed = property(lambda self: self.config.seed)
    vehicle = property(lambda self: self.config.vehicle)
    dt = property(lambda self: self.config.dt)
    duration = property(lambda self: self.config.duration)
    motor_noise = property(lambda self: self.config.motor_noise)
    scenario_options = property(lambda self: dict(self.config.scenario_options))

    @property
    def device(self) -> torch.device:
        return self.nominal.device

    @property
    def dtype(self) -> torch.dtype:
        return self.nominal.dtype

    def disturbances(self) -> Disturbances:
        """A fresh `Disturbances` of the sample (a new wind model, same gusts), with the run's motor noise."""
        d = self.sample.disturbances(self.nominal, self.dt)
        if not self.motor_noise:
            return d
        return dataclasses.replace(d, motor_noise_std=self.motor_noise, motor_noise_clip=self.config.motor_noise_clip)

    def describe(self) -> dict[str, Tensor]:
        """Per-trial scenario values on the CPU (each [B] or [B,k])."""
        return {k: v.detach().cpu() for k, v in self.sample.describe().items()}


def make_trials(config: RunConfig | None = None, /, *, seed_offset: int = 0, **fields: Any) -> Trials:
    """Sample the trials of `config` (or of `RunConfig.build(config, **fields)`; see the module docstring).
    `seed_offset` ≠ 0 draws the scenario from another stream of the same seed (when2fail's fresh draws at
    every intensity); the trajectories never change. `InputError` for bad names or values."""
    cfg = RunConfig.build(config, **fields)
    try:
        scenario = make_scenario(cfg.experiment, **cfg.scenario_options)
        cfg = cfg.replace(intensity=scenario.check_intensity(cfg.intensity))
    except (ValueError, RuntimeError) as e:
        raise InputError(str(e)) from None
    nominal = QuadParams.preset(cfg.vehicle, 1, device=cfg.device, dtype=cfg.dtype)
    designer = nominal if cfg.reference_vehicle in (None, cfg.vehicle) else \
        QuadParams.preset(cfg.reference_vehicle, 1, device=cfg.device, dtype=cfg.dtype)
    sample = scenario.sample(cfg.num_trials, generator(cfg.seed, "scenario", offset=seed_offset), cfg.intensity,
                             device=cfg.device, dtype=cfg.dtype)
    traj = sample_trajectory(cfg.trajectory, cfg.num_trials, nominal, cfg.seed, cfg.duration,
                             cfg.trajectory_options)
    true_params = sample.true_params(nominal)
    return Trials(config=cfg, nominal=nominal, sample=sample, true_params=true_params,
                  reference_params=sample.reference_params(designer), trajectory=traj,
                  init_state=initial_state(true_params, cfg.initial_rotors))


def initial_state(params: QuadParams, initial_rotors: str) -> QuadState | None:
    """At rest at the origin: None (the simulator's hover state) for "hover", rotors at 0 rad/s for "zero"."""
    if initial_rotors == "hover":
        return None
    s = QuadState.hover(params)
    return QuadState(pos=s.pos, vel=s.vel, quat=s.quat, omega=s.omega, rotor=torch.zeros_like(s.rotor))


def max_accel_of(nominal: QuadParams) -> float:
    """The trajectory thrust limit (m/s²) of a vehicle: ACCEL_MARGIN · T_max / m (of env 0)."""
    return ACCEL_MARGIN * float((nominal.max_thrust() / nominal.mass)[0])


def sample_trajectory(name: str, batch: int, nominal: QuadParams, seed: int, duration: float,
                      options: dict[str, Any] | None = None) -> Trajectory:
    """`batch` trajectories `name` from the run's trajectory stream, within `nominal`'s thrust limit (unless
    `options` sets `max_accel`), on `nominal`'s device and dtype."""
    kw = dict(options or {})
    kw.setdefault("max_accel", max_accel_of(nominal))
    try:
        return make_trajectory(name, batch, generator=generator(seed, "trajectory"), device=nominal.device,
                               dtype=nominal.dtype, duration=duration, **kw)
    except RuntimeError as e:  # resampling could not satisfy the vehicle's limits
        raise InputError(f"cannot sample {name!r} trajectories this vehicle can fly: {e}") from None
    except ValueError as e:  # a bad trajectory option
        raise InputError(f"trajectory {name!r}: {e}") from None


__all__ = ["ACCEL_MARGIN", "Trials", "make_trials", "max_accel_of", "sample_trajectory"]
