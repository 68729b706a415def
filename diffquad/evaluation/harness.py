"""The evaluation harness (controller-agnostic): paired Monte-Carlo trials, when2fail sweeps, delay margins.

Controllers come in as a dict name → *spec*, where a spec is a zero-argument factory returning a fresh
`Controller` (preferred: every flight starts from a fresh controller) or a `Controller` instance (reused; it
is `reset` before every flight). This module never imports a controller package.

Paired comparison: the scenario and the trajectories are sampled once per run from generators seeded with
`seed`, and every controller flies exactly the same trials (same vehicles, reference models, disturbances,
wind gusts and trajectories), each in a fresh `QuadSim`. Seeds: the trajectories, the scenario and the
simulator (motor noise) each get their own stream derived from `seed` (`derive_seed`), so for one seed the
trajectories are the same in every experiment. Draws are made on the CPU, so a seed gives the same trials on
every device (up to rounding).

Trials: `num_trials` envs in one batch, `duration` s from rest at the origin (hover rotor speeds; the
simulator's latency buffer starts filled with the hover command), control at 1/dt Hz. Sampled trajectories
are kept within the vehicle's thrust: `max_accel = ACCEL_MARGIN · T_max / m` of the nominal vehicle (envs
beyond it are resampled). By default all controllers of a run are flown in ONE batch (controller k drives envs
k·B … (k+1)·B − 1 of a simulator whose batch is the trials tiled; identical, to rounding, to one simulator
per controller, and about twice as fast on a CPU); `stack=False` flies them one after the other.

Metrics (`diffquad.evaluation.metrics`), once at the end of a flight: position RMSE over the whole trial, mean wrapped
heading error (deg), max position error, failed = error > e_max (5 m) at any instant or the state went
non-finite (the simulator freezes such an env and flags it; a divergence is a failed trial, never a crash).
Summary means/stds are over the successful trials.

when2fail: intensities 0, step, 2·step, … ≤ max_intensity (each from the same seed: common random numbers
along the sweep); a controller stops after the first intensity whose success rate is below `fail_threshold`.

Delay margin (paper §III-B.4): on the nominal vehicle without other disturbances, for each trajectory of
`DELAY_TRAJECTORIES` the delay is raised in steps of one control period (0.01 s at 100 Hz) from 0 to
`max_delay` until max ‖e‖ > e_th; the margin is the last delay that stayed within e_th (0 if already the
undelayed flight exceeds it, `max_delay` if no delay does). All delays (and all trajectories) of a
controller fly as one batch, env k with latency k control periods and a fresh simulator and controller
state; the first failing delay is then read off, which gives exactly the sequential definition.
Trajectories: "hover" (start offset `HOVER_OFFSET` m along (1, 1, 1)/√3 from the hover point, so it is a
test at all), "circle" (radius 2 m, 0.2 Hz) and three random primitive chains of rising difficulty,
"random_easy" / "random_medium" / "random_hard": one chain drawn from the seed with the "random" sampling
bounds (displacement, velocity, acceleration) scaled by 0.2 / 0.35 / 0.5 — the same path shape at rising
size, speed and acceleration (the full-size "random" chains are too aggressive to fly within 0.5 m even
without delay).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch
from torch import Tensor

from diffquad.evaluation import metrics
from diffquad.control.allocation import Allocator
from diffquad.control.controller import ROTOR_SPEEDS, Command, Controller, Observation
from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.core.sim import QuadSim
from diffquad.core.state import QuadState
from diffquad.core.vehicles import VEHICLES
from diffquad.evaluation.closed_loop import Recording, fly
from diffquad.scenarios import SCENARIOS, ScenarioSample, make_scenario
from diffquad.trajectories import TRAJECTORIES, FlatRef, Trajectory, make_trajectory

#: a controller factory (zero arguments → fresh `Controller`) or a `Controller` instance
ControllerSpec = Callable[[], Controller] | Controller

#: a trial fails when the position error exceeds this (m) at any instant (the paper's rule)
E_MAX = 5.0
#: sampled trajectories keep their peak mass-normalised thrust below this fraction of the vehicle's T_max / m
ACCEL_MARGIN = 0.9
#: initial position offset (m) of the hover trajectory in the delay-margin test
HOVER_OFFSET = 0.2
#: the delay-margin trajectories; random_* scale the "random" sampling bounds by these factors
RANDOM_LEVELS = {"random_easy": 0.2, "random_medium": 0.35, "random_hard": 0.5}
DELAY_TRAJECTORIES = ("hover", "circle", *RANDOM_LEVELS)
#: default when2fail sweep (max_intensity, intensity_step) per experiment (units: see scenarios.INTENSITY)
WHEN2FAIL_DEFAULTS: dict[str, tuple[float, float]] = {
    "no": (0.0, 1.0),
    "wind": (5.0, 1.0),
    "payload": (2.0, 0.5),
    "force": (5.0, 1.0),
    "torque": (0.5, 0.1),
    "rotoreff": (0.9, 0.1),
    "latency": (0.2, 0.02),
    "uncertainty": (0.9, 0.1),
}

_STREAMS = {"trajectory": 1, "scenario": 2, "sim": 3}


class InputError(ValueError):
    """A bad argument of a harness entry point (a name, a value, a scenario option, a trajectory that cannot
    be sampled within the vehicle's limits). A `ValueError`; the CLI turns exactly these into exit status 2."""


def derive_seed(seed: int, stream: str) -> int:
    """An independent 63-bit seed for `stream` ("trajectory", "scenario", "sim") of the run seed."""
    ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, (int(seed) >> 32) & 0xFFFFFFFF, _STREAMS[stream]])
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def _generator(seed: int, stream: str) -> torch.Generator:
    g = torch.Generator(device="cpu")
    g.manual_seed(derive_seed(seed, stream))
    return g


# ====================================================================== validation helpers
def _check_choice(kind: str, value: Any, allowed: Sequence[str]) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise InputError(f"unknown {kind} {value!r}; allowed: {', '.join(allowed)}")
    return value


def _check_int(name: str, value: Any, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise InputError(f"{name} must be an integer ≥ {lo}, got {value!r}")
    return int(value)


def _check_float(name: str, value: Any, lo: float = 0.0, strict: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(v) or v < lo or (strict and v == lo):
        raise InputError(f"{name} must be a finite number {'>' if strict else '≥'} {lo:g}, got {value!r}")
    return v


def _resolve(spec: ControllerSpec, name: str, dt: float) -> Controller:
    """A fresh controller from a factory, or the instance itself."""
    ctrl = spec() if isinstance(spec, type) or not isinstance(spec, Controller) else spec
    if not isinstance(ctrl, Controller):
        raise TypeError(f"controller {name!r}: expected a Controller or a factory returning one, got "
                         f"{type(ctrl).__name__}")
    if abs(float(ctrl.dt) - dt) > 1e-12:
        raise InputError(f"controller {name!r} runs at dt = {ctrl.dt} s but the simulation at dt = {dt} s")
    return ctrl


def _check_controllers(controllers: Mapping[str, ControllerSpec]) -> dict[str, ControllerSpec]:
    if not isinstance(controllers, Mapping) or not controllers:
        raise InputError("controllers must be a non-empty dict name → factory (or Controller)")
    return dict(controllers)


# ====================================================================== trials
@dataclass(eq=False)
class Trials:
    """One set of paired trials: everything every controller flies, sampled once.

    `true_params` / `reference_params` [B] (the simulated vehicle and the model the controllers are built
    with), `sample` the scenario draw (its `disturbances` are rebuilt for every simulator, so each gets a
    fresh wind model with the same gusts), `trajectory` [B], `init_state` [B] or None (hover at the origin).
    """

    experiment: str
    trajectory_name: str
    intensity: float | None
    num_trials: int
    seed: int
    vehicle: str
    dt: float
    duration: float
    nominal: QuadParams
    sample: ScenarioSample
    true_params: QuadParams
    reference_params: QuadParams
    trajectory: Trajectory
    init_state: QuadState | None = None
    scenario_options: dict[str, Any] = field(default_factory=dict)
    motor_noise: float = 0.0

    @property
    def device(self) -> torch.device:
        return self.nominal.device

    @property
    def dtype(self) -> torch.dtype:
        return self.nominal.dtype

    def disturbances(self) -> Disturbances:
        """A fresh `Disturbances` of the sample (a new wind model, same gusts), with the run's motor noise."""
        d = self.sample.disturbances(self.nominal, self.dt)
        return dataclasses.replace(d, motor_noise_std=self.motor_noise) if self.motor_noise else d

    def describe(self) -> dict[str, Tensor]:
        """Per-trial scenario values on the CPU (each [B] or [B,k])."""
        return {k: v.detach().cpu() for k, v in self.sample.describe().items()}


def make_trials(
    experiment: str,
    trajectory: str = "random",
    num_trials: int = 100,
    seed: int = 0,
    intensity: float | None = None,
    *,
    vehicle: str = "large_quad",
    dt: float = 0.01,
    duration: float = 5.0,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    trajectory_options: Mapping[str, Any] | None = None,
    **scenario_options: Any,
) -> Trials:
    """Sample the trials of one run (see the module docstring). ValueError for bad names or values.

    `motor_noise` (rad/s, in `scenario_options`, default 0) adds N(0, σ²) to the rotor speeds every control
    period in every scenario (the paper's code uses σ = 50 rad/s); it is not a scenario range."""
    motor_noise = _check_float("motor_noise", scenario_options.pop("motor_noise", 0.0), strict=False)
    _check_choice("experiment", experiment, SCENARIOS)
    _check_choice("trajectory", trajectory, TRAJECTORIES)
    _check_choice("vehicle", vehicle, VEHICLES)
    B = _check_int("num_trials", num_trials, 1)
    seed = _check_int("seed", seed, 0)
    dt = _check_float("dt", dt, strict=True)
    duration = _check_float("duration", duration, strict=True)
    try:
        scenario = make_scenario(experiment, **scenario_options)
        intensity = scenario.check_intensity(intensity)
        device = torch.device(device)
    except (ValueError, RuntimeError) as e:
        raise InputError(str(e)) from None
    nominal = QuadParams.preset(vehicle, 1, device=device, dtype=dtype)
    sample = scenario.sample(B, _generator(seed, "scenario"), intensity, device=device, dtype=dtype)
    traj = _make_trajectory(trajectory, B, nominal, seed, device, dtype, duration, trajectory_options or {})
    return Trials(
        experiment=experiment, trajectory_name=trajectory, intensity=intensity, num_trials=B, seed=seed,
        vehicle=vehicle, dt=dt, duration=duration, nominal=nominal, sample=sample,
        true_params=sample.true_params(nominal), reference_params=sample.reference_params(nominal),
        trajectory=traj, scenario_options=dict(scenario_options), motor_noise=motor_noise,
    )


def max_accel_of(nominal: QuadParams) -> float:
    """The trajectory thrust limit (m/s²) of a vehicle: ACCEL_MARGIN · T_max / m (of env 0)."""
    return ACCEL_MARGIN * float((nominal.max_thrust() / nominal.mass)[0])


def _make_trajectory(name, batch, nominal, seed, device, dtype, duration, options) -> Trajectory:
    kw = dict(options)
    kw.setdefault("max_accel", max_accel_of(nominal))
    try:
        return make_trajectory(name, batch, generator=_generator(seed, "trajectory"), device=device, dtype=dtype,
                               duration=duration, **kw)
    except RuntimeError as e:  # resampling could not satisfy the vehicle's limits
        raise InputError(f"cannot sample {name!r} trajectories this vehicle can fly: {e}") from None
    except ValueError as e:  # a bad trajectory option
        raise InputError(f"trajectory {name!r}: {e}") from None


# ====================================================================== flying
class _TiledWind:
    """`WindModel` of K tiled copies of a batch: every copy sees the inner model's gusts."""

    def __init__(self, inner, copies: int, batch: int) -> None:
        self.inner, self.copies, self.batch = inner, copies, batch

    def reset(self, env_ids: Tensor | None = None) -> None:
        if env_ids is None:
            self.inner.reset(None)
        else:
            ids = torch.as_tensor(env_ids)
            ids = ids.nonzero().reshape(-1) if ids.dtype == torch.bool else ids.long().reshape(-1)
            self.inner.reset(torch.unique(ids % self.batch))

    def step(self, dt: float) -> Tensor:
        w = self.inner.step(dt)
        return w.repeat(self.copies, 1)


def _tile_disturbances(d: Disturbances, k: int, batch: int) -> Disturbances:
    def rep(t: Tensor | None) -> Tensor | None:
        return None if t is None else t.repeat(k, *([1] * (t.dim() - 1)))

    return Disturbances(
        force=rep(d.force), force_switch=rep(d.force_switch), torque=rep(d.torque),
        torque_switch=rep(d.torque_switch), payload_mass=rep(d.payload_mass),
        payload_offset=rep(d.payload_offset), payload_switch=rep(d.payload_switch),
        wind=None if d.wind is None else _TiledWind(d.wind, k, batch), latency_steps=rep(d.latency_steps),
        motor_noise_std=d.motor_noise_std,
    )


def _slice_ref(ref: FlatRef, sl: slice) -> FlatRef:
    return FlatRef(**{f.name: getattr(ref, f.name)[sl] for f in fields(FlatRef)})


class _StackedController:
    """K controllers side by side: controller k drives envs k·B … (k+1)·B − 1. Each allocates with its own
    slice of the reference model, so the stack outputs rotor speeds."""

    name = "stack"
    output_level = ROTOR_SPEEDS

    def __init__(self, controllers: Sequence[Controller], batch: int) -> None:
        self.controllers = list(controllers)
        self.batch = batch
        self.dt = float(self.controllers[0].dt)
        self.slices = [slice(k * batch, (k + 1) * batch) for k in range(len(self.controllers))]
        self.allocators: list[Allocator] = []

    def reset(self, reference_params: QuadParams, env_ids: Tensor | None = None) -> None:
        if env_ids is not None:
            raise NotImplementedError("the stacked controller only resets all envs")
        self.allocators = []
        for c, sl in zip(self.controllers, self.slices):
            ref = reference_params[sl]
            c.reset(ref)
            self.allocators.append(Allocator(ref))

    def set_trajectory(self, trajectory) -> None:
        for c in self.controllers:
            if hasattr(c, "set_trajectory"):
                c.set_trajectory(trajectory)

    def trial_stats(self) -> dict[str, Tensor]:
        """Per-env counters of the controllers that have them (NaN in the other controllers' envs)."""
        per = [c.trial_stats() if hasattr(c, "trial_stats") else {} for c in self.controllers]
        keys = sorted({k for d in per for k in d})
        out = {}
        for k in keys:
            parts = []
            for d in per:
                v = d.get(k)
                parts.append(torch.full((self.batch,), float("nan")) if v is None else v.detach().cpu().double())
            out[k] = torch.cat(parts, 0)
        return out

    def __call__(self, obs: Observation, ref: FlatRef) -> Command:
        out = []
        for c, sl, alloc in zip(self.controllers, self.slices, self.allocators):
            o = Observation(state=obs.state[sl], specific_force=obs.specific_force[sl],
                            rotor_speeds=obs.rotor_speeds[sl], t=obs.t[sl])
            out.append(alloc.rotor_speeds(c(o, _slice_ref(ref, sl)), c.output_level))
        return Command(rotor_speeds=torch.cat(out, 0))


class _TiledTrajectory:
    """A trajectory evaluated for K tiled copies of its batch (per-env time of the whole tiled batch); ticks an
    optional progress bar once per call (`fly` calls it once per control step)."""

    def __init__(self, traj, copies: int, bar=None) -> None:
        self.traj, self.copies, self.bar = traj, copies, bar
        self.batch = traj.batch_size * copies

    def __call__(self, t) -> FlatRef:
        if self.bar is not None:
            self.bar.update(1)
        if self.copies == 1:
            return self.traj(t)
        B = self.traj.batch_size
        t = torch.as_tensor(t)
        ref = self.traj(t if t.dim() == 0 else t[:B])  # every copy runs on the same clock
        return FlatRef(**{f.name: _repeat(getattr(ref, f.name), self.copies) for f in fields(FlatRef)})


def _repeat(x: Tensor, k: int) -> Tensor:
    return x.repeat(k, *([1] * (x.dim() - 1)))


def _make_sim(true_params: QuadParams, dt: float, d: Disturbances, seed: int, init: QuadState | None) -> QuadSim:
    g = torch.Generator(device=true_params.device)
    g.manual_seed(derive_seed(seed, "sim"))
    sim = QuadSim(true_params, dt, disturbances=d, generator=g)
    sim.reset(state=init)
    return sim


def _recording_to_cpu(rec: Recording) -> Recording:
    return Recording(**{k: ({n: x.detach().cpu() for n, x in v.items()} if k == "stats" else v.detach().cpu())
                        for k, v in vars(rec).items()})


def fly_controllers(
    controllers: Mapping[str, ControllerSpec],
    *,
    true_params: QuadParams,
    reference_params: QuadParams,
    disturbances: Callable[[], Disturbances],
    trajectory: Trajectory,
    dt: float,
    duration: float,
    seed: int = 0,
    init_state: QuadState | None = None,
    stack: bool = True,
    progress=None,
) -> dict[str, Recording]:
    """Fly every controller on the same batch (fresh simulator and controller each, or all stacked in one
    simulator) and return its `Recording` (on the device). `disturbances()` builds a fresh `Disturbances`.
    `progress`: an optional tqdm-like bar, ticked once per control step of each flight."""
    names = list(controllers)
    ctrls = {n: _resolve(controllers[n], n, dt) for n in names}
    if len({id(c) for c in ctrls.values()}) < len(ctrls):
        raise InputError("the same controller instance appears under several names; pass factories instead")
    B = true_params.batch_size
    d0 = disturbances()
    if stack and len(names) > 1 and d0.motor_noise_std == 0:
        K = len(names)
        sim = _make_sim(true_params.repeat(K), dt, _tile_disturbances(d0, K, B), seed,
                        None if init_state is None else init_state.map(lambda t: _repeat(t, K)))
        stacked = _StackedController([ctrls[n] for n in names], B)
        try:
            rec = fly(sim, stacked, _TiledTrajectory(trajectory, K, progress), reference_params.repeat(K), duration)
        finally:
            _close(ctrls.values())
        return {n: rec[slice(k * B, (k + 1) * B)] for k, n in enumerate(names)}
    out = {}
    try:
        for i, n in enumerate(names):
            d = d0 if i == 0 else disturbances()
            sim = _make_sim(true_params, dt, d, seed, init_state)
            out[n] = fly(sim, ctrls[n], _TiledTrajectory(trajectory, 1, progress), reference_params, duration)
    finally:
        _close(ctrls.values())
    return out


def _close(controllers) -> None:
    """Release controller resources (e.g. MPC worker processes) once their flights are done."""
    for c in controllers:
        if hasattr(c, "close"):
            c.close()


def steps_per_flight(duration: float, dt: float) -> int:
    """Calls of the trajectory per `fly` (one per control step plus the final sample): for progress bars."""
    return round(duration / dt) + 1


# ====================================================================== metrics of one controller
@dataclass(eq=False)
class ControllerResult:
    """Per-trial metrics [B] (CPU; float64 / bool) and the summary of one controller's run; `recording` on
    the CPU when kept."""

    name: str
    pos_rmse: Tensor
    heading_err_deg: Tensor
    max_err: Tensor
    failed: Tensor
    diverged: Tensor
    summary: dict[str, Any]
    recording: Recording | None = None
    stats: dict[str, Tensor] = field(default_factory=dict)


def score(name: str, rec: Recording, e_max: float = E_MAX, keep_recording: bool = True) -> ControllerResult:
    """Metrics of one recording (one host sync at the end)."""
    finite = (~rec.diverged)[None].expand(rec.pos.shape[0], -1)
    rmse = metrics.position_rmse(rec.pos, rec.pos_des)
    head = metrics.heading_error_deg(rec.yaw, rec.yaw_des)
    emax = metrics.max_position_error(rec.pos, rec.pos_des)
    fail = metrics.failed(rec.pos, rec.pos_des, finite, e_max=e_max)
    rmse, head, emax = (x.detach().to("cpu", torch.float64) for x in (rmse, head, emax))
    fail, div = fail.cpu(), rec.diverged.cpu()
    return ControllerResult(
        name=name, pos_rmse=rmse, heading_err_deg=head, max_err=emax, failed=fail, diverged=div,
        summary=metrics.summarize(rmse, head, fail),
        recording=_recording_to_cpu(rec) if keep_recording else None,
        stats={k: v.detach().to("cpu", torch.float64) for k, v in rec.stats.items()},
    )


# ====================================================================== evaluate
@dataclass(eq=False)
class EvalResult:
    """A normal (or fixed-intensity) run: the trials and each controller's results (in the given order)."""

    trials: Trials
    controllers: dict[str, ControllerResult]
    wall_s: float = 0.0

    @property
    def experiment(self) -> str:
        return self.trials.experiment

    def scenario_values(self) -> dict[str, Tensor]:
        return self.trials.describe()


def _progress(progress: bool | Any, total: int, desc: str):
    if progress is False or progress is None:
        return None
    if progress is True:
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit="step", leave=False, dynamic_ncols=True, mininterval=0.5)
    return progress  # a caller's bar


def evaluate(
    controllers: Mapping[str, ControllerSpec],
    experiment: str = "no",
    trajectory: str = "random",
    num_trials: int = 100,
    seed: int = 0,
    intensity: float | None = None,
    device: torch.device | str = "cpu",
    vehicle: str = "large_quad",
    dt: float = 0.01,
    duration: float = 5.0,
    progress: bool | Any = False,
    *,
    dtype: torch.dtype = torch.float32,
    e_max: float = E_MAX,
    stack: bool = True,
    keep_recordings: bool = True,
    trajectory_options: Mapping[str, Any] | None = None,
    **scenario_options: Any,
) -> EvalResult:
    """Run `num_trials` paired trials of `experiment` for every controller (see the module docstring).

    intensity None = normal mode (each disturbance from its normal-mode ranges), a number = the when2fail
    intensity; `scenario_options` go to `make_scenario` (e.g. mode="scaled", delay=0.05). Deterministic: the
    same arguments give identical numbers. ValueError for bad names/values."""
    t0 = time.perf_counter()
    controllers = _check_controllers(controllers)
    trials = make_trials(experiment, trajectory, num_trials, seed, intensity, vehicle=vehicle, dt=dt,
                         duration=duration, device=device, dtype=dtype, trajectory_options=trajectory_options,
                         **scenario_options)
    res = _evaluate_trials(controllers, trials, progress, e_max=e_max, stack=stack, keep_recordings=keep_recordings)
    res.wall_s = time.perf_counter() - t0
    return res


def _evaluate_trials(controllers, trials: Trials, progress, *, e_max, stack, keep_recordings,
                     desc: str | None = None) -> EvalResult:
    n_flights = 1 if stack else len(controllers)
    bar = _progress(progress, n_flights * steps_per_flight(trials.duration, trials.dt),
                    desc or f"{trials.experiment}: {', '.join(controllers)}")
    try:
        recs = fly_controllers(
            controllers, true_params=trials.true_params, reference_params=trials.reference_params,
            disturbances=trials.disturbances, trajectory=trials.trajectory, dt=trials.dt,
            duration=trials.duration, seed=trials.seed, init_state=trials.init_state, stack=stack, progress=bar)
    finally:
        if bar is not None and progress is True:
            bar.close()
    results = {n: score(n, r, e_max, keep_recordings) for n, r in recs.items()}
    return EvalResult(trials=trials, controllers=results)


# ====================================================================== when2fail
@dataclass(eq=False)
class When2FailResult:
    """`curves[name]`: one point per tested intensity ({intensity, success_rate, pos_rmse_mean,
    heading_err_mean_deg, …}); `runs[i]` the `EvalResult` (metrics only) of `intensities[i]`."""

    experiment: str
    trajectory: str
    num_trials: int
    seed: int
    fail_threshold: float
    intensities: list[float]
    curves: dict[str, list[dict[str, Any]]]
    runs: list[EvalResult]
    scenario_options: dict[str, Any] = field(default_factory=dict)
    wall_s: float = 0.0


def intensity_grid(max_intensity: float, intensity_step: float) -> list[float]:
    """0, step, 2·step, … ≤ max_intensity (rounded to 12 digits)."""
    mx = _check_float("max_intensity", max_intensity)
    st = _check_float("intensity_step", intensity_step, strict=True)
    n = math.floor(mx / st + 1e-9)
    return [round(i * st, 12) for i in range(n + 1)]


def when2fail(
    controllers: Mapping[str, ControllerSpec],
    experiment: str,
    trajectory: str = "random",
    num_trials: int = 100,
    seed: int = 0,
    max_intensity: float | None = None,
    intensity_step: float | None = None,
    fail_threshold: float = 0.1,
    device: torch.device | str = "cpu",
    vehicle: str = "large_quad",
    dt: float = 0.01,
    duration: float = 5.0,
    progress: bool | Any = False,
    *,
    dtype: torch.dtype = torch.float32,
    e_max: float = E_MAX,
    stack: bool = True,
    trajectory_options: Mapping[str, Any] | None = None,
    **scenario_options: Any,
) -> When2FailResult:
    """Raise the intensity from 0 to `max_intensity` in `intensity_step` (defaults: `WHEN2FAIL_DEFAULTS`);
    a controller stops after its success rate drops below `fail_threshold`. Intensities the scenario does
    not allow (uncertainty: I < 1) end the sweep early."""
    t0 = time.perf_counter()
    controllers = _check_controllers(controllers)
    _check_choice("experiment", experiment, SCENARIOS)
    d_max, d_step = WHEN2FAIL_DEFAULTS[experiment]
    grid = intensity_grid(d_max if max_intensity is None else max_intensity,
                          d_step if intensity_step is None else intensity_step)
    thr = _check_float("fail_threshold", fail_threshold)
    if thr > 1:
        raise InputError(f"fail_threshold must be in [0, 1], got {fail_threshold!r}")
    try:
        scenario = make_scenario(experiment, **{k: v for k, v in scenario_options.items() if k != "motor_noise"})
    except ValueError as e:
        raise InputError(str(e)) from None
    allowed = []
    for x in grid:
        try:
            scenario.check_intensity(x)
        except ValueError:
            break
        allowed.append(x)
    active = dict(controllers)
    curves: dict[str, list[dict[str, Any]]] = {n: [] for n in controllers}
    runs, tested = [], []
    bar = _progress(progress, 0, f"when2fail {experiment}")
    for x in allowed:
        if not active:
            break
        trials = make_trials(experiment, trajectory, num_trials, seed, x, vehicle=vehicle, dt=dt, duration=duration,
                             device=device, dtype=dtype, trajectory_options=trajectory_options, **scenario_options)
        if bar is not None:
            bar.total = (bar.total or 0) + (1 if stack else len(active)) * steps_per_flight(duration, dt)
            bar.set_description(f"when2fail {experiment} I={x:g}")
            bar.refresh()
        res = _evaluate_trials(active, trials, bar, e_max=e_max, stack=stack, keep_recordings=False)
        runs.append(res)
        tested.append(x)
        for n, r in res.controllers.items():
            s = r.summary
            curves[n].append({"intensity": x, "success_rate": s["success_rate"], "pos_rmse_mean": s["pos_rmse_mean"],
                              "heading_err_mean_deg": s["heading_err_mean_deg"], "pos_rmse_std": s["pos_rmse_std"],
                              "heading_err_std_deg": s["heading_err_std_deg"], "n_trials": s["n_trials"],
                              "n_failed": s["n_failed"]})
            if s["success_rate"] < thr:
                del active[n]
    if bar is not None and progress is True:
        bar.close()
    return When2FailResult(experiment=experiment, trajectory=trajectory, num_trials=num_trials, seed=seed,
                           fail_threshold=thr, intensities=tested, curves=curves, runs=runs,
                           scenario_options=dict(scenario_options), wall_s=time.perf_counter() - t0)


# ====================================================================== delay margin
class _ConcatTrajectory:
    """Several trajectories side by side in one batch (env order: first trajectory's envs, then the next …)."""

    def __init__(self, parts: Sequence[Trajectory]) -> None:
        self.parts = list(parts)
        self.sizes = [p.batch_size for p in self.parts]
        self.batch_size = sum(self.sizes)
        self.duration = max(p.duration for p in self.parts)

    def __call__(self, t) -> FlatRef:
        t = torch.as_tensor(t)
        if t.dim() == 0:
            refs = [p(t) for p in self.parts]
        else:
            refs = [p(tt) for p, tt in zip(self.parts, torch.split(t, self.sizes))]
        return FlatRef(**{f.name: torch.cat([getattr(r, f.name) for r in refs], 0) for f in fields(FlatRef)})


def delay_trajectory(name: str, batch: int, nominal: QuadParams, seed: int, duration: float,
                     device, dtype) -> Trajectory:
    """One of `DELAY_TRAJECTORIES`, the same path for all `batch` envs."""
    _check_choice("delay-margin trajectory", name, DELAY_TRAJECTORIES)
    if name in RANDOM_LEVELS:
        s = RANDOM_LEVELS[name]
        one = _make_trajectory("random", 1, nominal, seed, device, dtype, duration,
                               {"max_displacement": 1.5 * s, "max_vel": 2.0 * s, "max_acc": 2.0 * s})
    else:
        one = _make_trajectory(name, 1, nominal, seed, device, dtype, duration, {})
    return one[torch.zeros(batch, dtype=torch.long)]


@dataclass(eq=False)
class DelayMarginResult:
    """`margins[name][traj]` (s), `mean`/`min` over trajectories; `max_err[name][traj]` [n_delays] (m, inf
    where the flight diverged); `first_fail[name][traj]` index of the first failing delay or None; recordings
    [T+1, n_delays] per (name, traj) on the CPU when kept."""

    e_th: float
    max_delay: float
    delays: list[float]
    trajectories: list[str]
    margins: dict[str, dict[str, float]]
    mean: dict[str, float]
    min: dict[str, float]
    max_err: dict[str, dict[str, list[float]]]
    first_fail: dict[str, dict[str, int | None]]
    recordings: dict[str, dict[str, Recording]] = field(default_factory=dict)
    hover_offset: float = HOVER_OFFSET
    seed: int = 0
    wall_s: float = 0.0


def delay_margin(
    controllers: Mapping[str, ControllerSpec],
    seed: int = 0,
    max_delay: float = 0.5,
    e_th: float = 0.5,
    device: torch.device | str = "cpu",
    vehicle: str = "large_quad",
    dt: float = 0.01,
    duration: float = 5.0,
    progress: bool | Any = False,
    *,
    dtype: torch.dtype = torch.float32,
    trajectories: Sequence[str] = DELAY_TRAJECTORIES,
    hover_offset: float = HOVER_OFFSET,
    stack: bool = True,
    keep_recordings: bool = True,
) -> DelayMarginResult:
    """Delay margin of every controller on each of `trajectories` (see the module docstring)."""
    t0 = time.perf_counter()
    controllers = _check_controllers(controllers)
    _check_choice("vehicle", vehicle, VEHICLES)
    seed = _check_int("seed", seed, 0)
    dt = _check_float("dt", dt, strict=True)
    duration = _check_float("duration", duration, strict=True)
    max_delay = _check_float("max_delay", max_delay)
    e_th = _check_float("e_th", e_th, strict=True)
    hover_offset = _check_float("hover_offset", hover_offset)
    trajectories = list(trajectories)
    if not trajectories:
        raise InputError("need at least one delay-margin trajectory")
    for name in trajectories:
        _check_choice("delay-margin trajectory", name, DELAY_TRAJECTORIES)
    device = torch.device(device)
    n_steps = math.floor(max_delay / dt + 1e-9)
    delays = [round(k * dt, 12) for k in range(n_steps + 1)]
    N, J = len(delays), len(trajectories)
    nominal = QuadParams.preset(vehicle, 1, device=device, dtype=dtype)
    params = nominal.expand(N * J)
    traj = _ConcatTrajectory([delay_trajectory(n, N, nominal, seed, duration, device, dtype) for n in trajectories])
    latency = torch.arange(N, device=device).repeat(J)
    init = QuadState.hover(params)
    if "hover" in trajectories:
        j = trajectories.index("hover")
        off = torch.full((3,), hover_offset / math.sqrt(3.0), device=device, dtype=dtype)
        pos = init.pos.clone()
        pos[j * N:(j + 1) * N] += off
        init = QuadState(pos=pos, vel=init.vel, quat=init.quat, omega=init.omega, rotor=init.rotor)
    bar = _progress(progress, (1 if stack else len(controllers)) * steps_per_flight(duration, dt),
                    f"delay margin: {', '.join(controllers)}")
    try:
        recs = fly_controllers(controllers, true_params=params, reference_params=params,
                               disturbances=lambda: Disturbances(latency_steps=latency.clone()), trajectory=traj,
                               dt=dt, duration=duration, seed=seed, init_state=init, stack=stack, progress=bar)
    finally:
        if bar is not None and progress is True:
            bar.close()
    margins, means, mins, errs, firsts, keep = {}, {}, {}, {}, {}, {}
    for name, rec in recs.items():
        err = metrics.max_position_error(rec.pos, rec.pos_des)
        err = torch.where(rec.diverged, torch.full_like(err, math.inf), err).detach().to("cpu", torch.float64)
        margins[name], errs[name], firsts[name], keep[name] = {}, {}, {}, {}
        for j, tname in enumerate(trajectories):
            e = err[j * N:(j + 1) * N].tolist()
            margins[name][tname] = metrics.delay_margin(e, delays, e_th)
            errs[name][tname] = e
            bad = [k for k, x in enumerate(e) if not (math.isfinite(x) and x <= e_th)]
            firsts[name][tname] = bad[0] if bad else None
            if keep_recordings:
                keep[name][tname] = _recording_to_cpu(rec[slice(j * N, (j + 1) * N)])
        vals = list(margins[name].values())
        means[name], mins[name] = round(sum(vals) / len(vals), 12), float(min(vals))
    return DelayMarginResult(e_th=e_th, max_delay=max_delay, delays=delays, trajectories=trajectories,
                             margins=margins, mean=means, min=mins, max_err=errs, first_fail=firsts,
                             recordings=keep if keep_recordings else {}, hover_offset=hover_offset, seed=seed,
                             wall_s=time.perf_counter() - t0)
