"""The three experiments of the paper on top of trials and stacking: `evaluate` (normal mode or one intensity),
`when2fail` (intensity sweep) and `delay_margin`. Controller-agnostic: controllers come in as a dict name →
spec (a zero-argument factory, preferred, or a `Controller` instance that is reset before every flight).

Each takes a run record `RunConfig` (positional) and/or keywords (`RunConfig.build`: with no record, the
keywords are `resolve`'s, `setting` included, so the default setting's values fill the rest; names that are
neither are scenario options, e.g. mode="scaled", delay=0.05). The same arguments give identical numbers.
The when2fail and delay-margin conventions an argument leaves unset (None) are the record's.

Metrics (`diffquad.evaluation.metrics`), once at the end of a flight: position RMSE over the whole trial, mean
wrapped heading error (deg), max position error, failed = error > e_max (5 m) at any instant or the state went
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

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.core.state import QuadState
from diffquad.evaluation import metrics
from diffquad.evaluation.closed_loop import Recording
from diffquad.evaluation.config import InputError, check_choice, check_float, check_max_tilt
from diffquad.evaluation.resolve import RunConfig
from diffquad.evaluation.stacking import (
    ConcatTrajectory,
    ControllerSpec,
    check_controllers,
    fly_controllers,
    recording_to_cpu,
    steps_per_flight,
)
from diffquad.evaluation.trials import Trials, initial_state, make_trials, sample_trajectory
from diffquad.scenarios import make_scenario, when2fail_defaults
from diffquad.trajectories import Trajectory

#: initial position offset (m) of the hover trajectory in the delay-margin test
HOVER_OFFSET = 0.2
#: the delay-margin trajectories; random_* scale the "random" sampling bounds by these factors
RANDOM_LEVELS = {"random_easy": 0.2, "random_medium": 0.35, "random_hard": 0.5}
DELAY_TRAJECTORIES = ("hover", "circle", *RANDOM_LEVELS)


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


def score(name: str, rec: Recording, e_max: float = metrics.E_MAX, keep_recording: bool = True) -> ControllerResult:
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
        recording=recording_to_cpu(rec) if keep_recording else None,
        stats={k: v.detach().to("cpu", torch.float64) for k, v in rec.stats.items()},
    )


def _progress(progress: bool | Any, total: int, desc: str):
    if progress is False or progress is None:
        return None
    if progress is True:
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit="step", leave=False, dynamic_ncols=True, mininterval=0.5)
    return progress  # a caller's bar


def _close_bar(bar, progress) -> None:
    if bar is not None and progress is True:
        bar.close()


# ====================================================================== evaluate
@dataclass(eq=False)
class EvalResult:
    """A normal (or fixed-intensity) run: the trials and each controller's results (in the given order)."""

    trials: Trials
    controllers: dict[str, ControllerResult]
    wall_s: float = 0.0
    #: wall time (s) of the run's phases: "trials" (sampling them; `evaluate` only), "flight" (every flight,
    #: the artifact's load or build included), "scoring" (the metrics)
    phases: dict[str, float] = field(default_factory=dict)

    @property
    def experiment(self) -> str:
        return self.trials.experiment

    def scenario_values(self) -> dict[str, Tensor]:
        return self.trials.describe()


def evaluate(controllers: Mapping[str, ControllerSpec], config: RunConfig | None = None, /, *,
             progress: bool | Any = False, keep_recordings: bool = True, **fields: Any) -> EvalResult:
    """Run `num_trials` paired trials of the config's experiment for every controller (module docstring).
    intensity None = normal mode (each disturbance from its normal-mode ranges), a number = the when2fail
    intensity. `InputError` for bad names/values."""
    t0 = time.perf_counter()
    controllers = check_controllers(controllers)
    trials = make_trials(_record(config, "normal", fields))
    t1 = time.perf_counter()
    res = evaluate_trials(controllers, trials, progress, keep_recordings=keep_recordings)
    res.wall_s = time.perf_counter() - t0
    res.phases = {"trials": t1 - t0, **res.phases}
    return res


def _record(config: RunConfig | None, run_mode: str, fields: dict[str, Any]) -> RunConfig:
    """The run record of an experiment called with `config` and/or `fields` (no record: resolved in `run_mode`)."""
    return RunConfig.build(config, **({"run_mode": run_mode, **fields} if config is None else fields))


def evaluate_trials(controllers, trials: Trials, progress, *, keep_recordings: bool,
                    desc: str | None = None) -> EvalResult:
    """Fly and score `controllers` on already sampled `trials`."""
    cfg = trials.config
    n_flights = 1 if cfg.stack else len(controllers)
    bar = _progress(progress, n_flights * steps_per_flight(cfg.duration, cfg.dt),
                    desc or f"{cfg.experiment}: {', '.join(controllers)}")
    t0 = time.perf_counter()
    try:
        recs = fly_controllers(
            controllers, true_params=trials.true_params, reference_params=trials.reference_params,
            disturbances=trials.disturbances, trajectory=trials.trajectory, dt=cfg.dt,
            duration=cfg.duration, seed=cfg.seed, init_state=trials.init_state, stack=cfg.stack, progress=bar,
            compile=cfg.compile)
    finally:
        _close_bar(bar, progress)
    t1 = time.perf_counter()
    results = {n: score(n, r, cfg.e_max, keep_recordings) for n, r in recs.items()}
    return EvalResult(trials=trials, controllers=results,
                      phases={"flight": t1 - t0, "scoring": time.perf_counter() - t1})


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
    fresh_draws: bool = False
    stop_rule: str = "below"
    #: the sweep was interrupted (SIGINT/SIGTERM): `intensities` holds the ones finished before
    interrupted: bool = False


#: most intensities one when2fail sweep may have (a finer grid is refused before anything is built)
MAX_INTENSITIES = 1000


def intensity_grid(max_intensity: float, intensity_step: float) -> list[float]:
    """0, step, 2·step, … ≤ max_intensity (rounded to 12 digits); at most `MAX_INTENSITIES` of them."""
    mx = check_float("max_intensity", max_intensity)
    st = check_float("intensity_step", intensity_step, strict=True)
    n = math.floor(mx / st + 1e-9)
    if n + 1 > MAX_INTENSITIES:
        raise InputError(f"intensity_step must give at most MAX_INTENSITIES = {MAX_INTENSITIES} when2fail intensities; "
                         f"max_intensity {mx:g} / intensity_step {st:g} gives {n + 1:.3g} (raise --intensity_step "
                         "or lower --max_intensity)")
    return [round(i * st, 12) for i in range(n + 1)]


def sweep_intensities(experiment: str, max_intensity: float | None = None, intensity_step: float | None = None,
                      **scenario_options: Any) -> list[float]:
    """The when2fail grid of `experiment` (defaults: the scenario's `when2fail_defaults`), cut before the first
    intensity the scenario does not allow (uncertainty: I < 1)."""
    d_max, d_step = when2fail_defaults(experiment)
    grid = intensity_grid(d_max if max_intensity is None else max_intensity,
                          d_step if intensity_step is None else intensity_step)
    try:
        scenario = make_scenario(experiment, **scenario_options)
    except ValueError as e:
        raise InputError(str(e)) from None
    allowed = []
    for x in grid:
        try:
            scenario.check_intensity(x)
        except ValueError:
            break
        allowed.append(x)
    return allowed


#: when2fail stop rules: "below" (success rate < fail_threshold) or "at_or_below" (≤; with 0: at 0 % success)
STOP_RULES = ("below", "at_or_below")


def when2fail(controllers: Mapping[str, ControllerSpec], config: RunConfig | None = None, /, *,
              max_intensity: float | None = None, intensity_step: float | None = None,
              fail_threshold: float | None = None, stop_rule: str | None = None, fresh_draws: bool | None = None,
              progress: bool | Any = False, **fields: Any) -> When2FailResult:
    """Raise the intensity from 0 to `max_intensity` in `intensity_step` (see `sweep_intensities`); a controller
    stops after an intensity whose success rate is below `fail_threshold` (`stop_rule` "below") or at or below
    it ("at_or_below"). `fresh_draws`: draw the scenario afresh at every intensity (another stream of the
    seed per intensity; the trajectories stay) instead of common random numbers along the sweep. Each of these
    None: the record's (`RunConfig.max_intensity`, ..., `when2fail_stop`, `when2fail_fresh_draws`)."""
    t0 = time.perf_counter()
    controllers = check_controllers(controllers)
    cfg = _record(config, "when2fail", fields)
    max_intensity = cfg.max_intensity if max_intensity is None else max_intensity
    intensity_step = cfg.intensity_step if intensity_step is None else intensity_step
    fail_threshold = cfg.fail_threshold if fail_threshold is None else fail_threshold
    stop_rule = cfg.when2fail_stop if stop_rule is None else stop_rule
    fresh_draws = cfg.when2fail_fresh_draws if fresh_draws is None else fresh_draws
    allowed = sweep_intensities(cfg.experiment, max_intensity, intensity_step, **cfg.scenario_options)
    thr = check_float("fail_threshold", fail_threshold)
    if thr > 1:
        raise InputError(f"fail_threshold must be in [0, 1], got {fail_threshold!r}")
    check_choice("when2fail stop rule", stop_rule, STOP_RULES)
    active = dict(controllers)
    curves: dict[str, list[dict[str, Any]]] = {n: [] for n in controllers}
    runs, tested = [], []
    bar = _progress(progress, 0, f"when2fail {cfg.experiment}")
    interrupted = False
    for i, x in enumerate(allowed):
        if not active:
            break
        try:  # an interrupt keeps the intensities finished so far (the one in flight is dropped)
            trials = make_trials(cfg.replace(intensity=x), seed_offset=i + 1 if fresh_draws else 0)
            if bar is not None:
                bar.total = (bar.total or 0) + (1 if cfg.stack else len(active)) * steps_per_flight(cfg.duration, cfg.dt)
                bar.set_description(f"when2fail {cfg.experiment} I={x:g}")
                bar.refresh()
            res = evaluate_trials(active, trials, bar, keep_recordings=False)
        except KeyboardInterrupt:
            interrupted = True
            break
        runs.append(res)
        tested.append(x)
        for n, r in res.controllers.items():
            curves[n].append({"intensity": x, **{k: r.summary[k] for k in metrics.CURVE_KEYS}})
            rate = r.summary["success_rate"]
            if rate < thr or (stop_rule == "at_or_below" and rate <= thr):
                del active[n]
    _close_bar(bar, progress)
    return When2FailResult(experiment=cfg.experiment, trajectory=cfg.trajectory, num_trials=cfg.num_trials,
                           seed=cfg.seed, fail_threshold=thr, intensities=tested, curves=curves, runs=runs,
                           scenario_options=dict(cfg.scenario_options), wall_s=time.perf_counter() - t0,
                           fresh_draws=bool(fresh_draws), stop_rule=stop_rule, interrupted=interrupted)


# ====================================================================== delay margin
def delay_trajectory(name: str, batch: int, nominal: QuadParams, seed: int, duration: float,
                     circle_ramp_s: float | None = None) -> Trajectory:
    """One of `DELAY_TRAJECTORIES`, the same path for all `batch` envs (on `nominal`'s device and dtype);
    `circle_ramp_s` (s) sets the circle's ramp-up (None: the circle's default; 0: from full speed)."""
    check_choice("delay-margin trajectory", name, DELAY_TRAJECTORIES)
    if name in RANDOM_LEVELS:
        s = RANDOM_LEVELS[name]
        one = sample_trajectory("random", 1, nominal, seed, duration,
                                {"max_displacement": 1.5 * s, "max_vel": 2.0 * s, "max_acc": 2.0 * s})
    else:
        opts = {"ramp_time": circle_ramp_s} if name == "circle" and circle_ramp_s is not None else None
        one = sample_trajectory(name, 1, nominal, seed, duration, opts)
    return one[torch.zeros(batch, dtype=torch.long)]


@dataclass(eq=False)
class DelayMarginResult:
    """`margins[name][traj]` (s), `mean`/`min` over trajectories; `max_err[name][traj]` [n_delays] (m, inf
    where the flight diverged); `first_fail[name][traj]` index of the first failing delay or None; recordings
    [T+1, n_delays] per (name, traj) on the CPU when kept; `max_tilt_deg[name][traj]` [n_delays] the largest
    tilt of each flight (deg, inf where diverged; `tilt_at_margin`); `max_tilt` (deg) the tilt criterion the
    margins were read with (None: the paper's test, the position error alone)."""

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
    circle_ramp_s: float | None = None
    motor_noise: float = 0.0
    max_tilt_deg: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    max_tilt: float | None = None

    def tilt_at_margin(self, name: str, traj: str) -> float | None:
        """Largest tilt (deg) of controller `name`'s flight on `traj` at its margin's delay, the longest delay
        before the first failing one (None: the first fails, or no tilt recorded). A flight can keep its
        position error below e_th while it tumbles: this says whether the margin's flight was upright."""
        tilts = self.max_tilt_deg.get(name, {}).get(traj)
        first = self.first_fail[name][traj]
        k = (len(self.delays) if first is None else first) - 1
        return None if tilts is None or k < 0 else tilts[k]


@dataclass(eq=False)
class DelayBatch:
    """The delay-margin test's batch of one run (`delay_batch`): trajectory j's delays at envs j·N … (j+1)·N − 1
    (env k of a block delayed by k control periods). `true_params`, `reference_params`, `trajectory`,
    `latency` (control periods), `init_state` [N·J]; `num_trials` the batch (N·J, as `Trials` names it for
    `diffquad.evaluation.concat`)."""

    config: RunConfig
    e_th: float
    max_delay: float
    hover_offset: float
    circle_ramp_s: float
    delays: list[float]
    trajectories: list[str]
    true_params: QuadParams
    reference_params: QuadParams
    trajectory: object
    latency: Tensor
    init_state: QuadState
    max_tilt: float | None = None

    @property
    def num_trials(self) -> int:
        return len(self.delays) * len(self.trajectories)

    def disturbances(self) -> Disturbances:
        """A fresh `Disturbances` of the batch: the delays and the run's motor noise (0: none)."""
        cfg = self.config
        return Disturbances(latency_steps=self.latency.clone(), motor_noise_std=cfg.motor_noise,
                            motor_noise_clip=cfg.motor_noise_clip)


def delay_batch(cfg: RunConfig, max_delay: float = 0.5, e_th: float | None = None,
                trajectories: Sequence[str] = DELAY_TRAJECTORIES, hover_offset: float | None = None,
                circle_ramp_s: float | None = None, max_tilt: float | None = None) -> DelayBatch:
    """The checked delay-margin batch of run record `cfg` (`delay_margin`'s arguments; None: the record's;
    `max_tilt` None: no tilt criterion)."""
    max_delay = check_float("max_delay", max_delay)
    max_tilt = check_max_tilt(max_tilt)
    e_th = check_float("e_th", cfg.e_th if e_th is None else e_th, strict=True)
    hover_offset = check_float("hover_offset", cfg.hover_offset if hover_offset is None else hover_offset)
    circle_ramp_s = check_float("circle_ramp_s", cfg.circle_ramp_s if circle_ramp_s is None else circle_ramp_s)
    trajectories = list(trajectories)
    if not trajectories:
        raise InputError("need at least one delay-margin trajectory")
    for name in trajectories:
        check_choice("delay-margin trajectory", name, DELAY_TRAJECTORIES)
    n_steps = math.floor(max_delay / cfg.dt + 1e-9)
    delays = [round(k * cfg.dt, 12) for k in range(n_steps + 1)]
    params, reference, traj, latency, init = _delay_flights(cfg, trajectories, len(delays), hover_offset,
                                                            circle_ramp_s)
    return DelayBatch(config=cfg, e_th=e_th, max_delay=max_delay, hover_offset=hover_offset,
                      circle_ramp_s=circle_ramp_s, delays=delays, trajectories=trajectories, true_params=params,
                      reference_params=reference, trajectory=traj, latency=latency, init_state=init,
                      max_tilt=max_tilt)


def delay_margin(controllers: Mapping[str, ControllerSpec], config: RunConfig | None = None, /, *,
                 max_delay: float = 0.5, e_th: float | None = None, trajectories: Sequence[str] = DELAY_TRAJECTORIES,
                 hover_offset: float | None = None, circle_ramp_s: float | None = None,
                 progress: bool | Any = False, keep_recordings: bool = True, max_tilt: float | None = None,
                 **fields: Any) -> DelayMarginResult:
    """Delay margin of every controller on each of `trajectories` (module docstring); the record gives the
    vehicle (and reference vehicle), seed, dt, duration, device, dtype, stacking, the motor noise (0: none),
    the initial rotor speeds and, where the arguments are None, `e_th`, `hover_offset` and `circle_ramp_s`
    (the circle's ramp-up, see `delay_trajectory`). `max_tilt` (deg; None, the paper's test: no such
    criterion): a delay also fails where its flight tilts the vehicle beyond it."""
    t0 = time.perf_counter()
    controllers = check_controllers(controllers)
    cfg = _record(config, "delay_margin", fields)
    batch = delay_batch(cfg, max_delay, e_th, trajectories, hover_offset, circle_ramp_s, max_tilt)
    bar = _progress(progress, (1 if cfg.stack else len(controllers)) * steps_per_flight(cfg.duration, cfg.dt),
                    f"delay margin: {', '.join(controllers)}")
    try:
        recs = fly_controllers(controllers, true_params=batch.true_params, reference_params=batch.reference_params,
                               disturbances=batch.disturbances, trajectory=batch.trajectory, dt=cfg.dt,
                               duration=cfg.duration, seed=cfg.seed, init_state=batch.init_state,
                               stack=cfg.stack, progress=bar, compile=cfg.compile)
    finally:
        _close_bar(bar, progress)
    return read_delay_margin(batch, recs, keep_recordings, t0)


def read_delay_margin(batch: DelayBatch, recs: Mapping[str, Recording], keep_recordings: bool,
                      t0: float) -> DelayMarginResult:
    """The `DelayMarginResult` of every controller's recording [T+1, N·J] of `batch` (`wall_s` since `t0`,
    a `time.perf_counter()`)."""
    margins, errs, firsts, keep, tilts = _read_margins(recs, batch.trajectories, batch.delays, batch.e_th,
                                                       keep_recordings, batch.max_tilt)
    means = {n: round(sum(m.values()) / len(m), 12) for n, m in margins.items()}
    mins = {n: float(min(m.values())) for n, m in margins.items()}
    return DelayMarginResult(e_th=batch.e_th, max_delay=batch.max_delay, delays=batch.delays,
                             trajectories=batch.trajectories, margins=margins, mean=means, min=mins,
                             max_err=errs, first_fail=firsts, recordings=keep, hover_offset=batch.hover_offset,
                             max_tilt_deg=tilts, max_tilt=batch.max_tilt,
                             seed=batch.config.seed, wall_s=time.perf_counter() - t0,
                             circle_ramp_s=batch.circle_ramp_s, motor_noise=batch.config.motor_noise)


def _delay_flights(cfg: RunConfig, trajectories: list[str], N: int, hover_offset: float, circle_ramp_s: float):
    """The delay-margin batch, trajectory j's N delays at envs j·N … (j+1)·N − 1 (env k of a block delayed by
    k control periods): true and reference params, the trajectory, latency [N·J] and the initial state
    (the hover block offset by `hover_offset` m along (1, 1, 1)/√3)."""
    J, device, dtype = len(trajectories), cfg.device, cfg.dtype
    nominal = QuadParams.preset(cfg.vehicle, 1, device=device, dtype=dtype)
    params = nominal.expand(N * J)
    reference = params if cfg.reference_vehicle == cfg.vehicle else \
        QuadParams.preset(cfg.reference_vehicle, 1, device=device, dtype=dtype).expand(N * J)
    traj = ConcatTrajectory([delay_trajectory(n, N, nominal, cfg.seed, cfg.duration, circle_ramp_s)
                             for n in trajectories])
    latency = torch.arange(N, device=device).repeat(J)
    init = initial_state(params, cfg.initial_rotors) or QuadState.hover(params)
    if "hover" in trajectories:
        j = trajectories.index("hover")
        off = torch.full((3,), hover_offset / math.sqrt(3.0), device=device, dtype=dtype)
        pos = init.pos.clone()
        pos[j * N:(j + 1) * N] += off
        init = QuadState(pos=pos, vel=init.vel, quat=init.quat, omega=init.omega, rotor=init.rotor)
    return params, reference, traj, latency, init


def _read_margins(recs: Mapping[str, Recording], trajectories: list[str], delays: list[float], e_th: float,
                  keep_recordings: bool, max_tilt: float | None = None):
    """Per controller and trajectory: the margin (s), the max errors [N] (inf where diverged), the first
    failing delay's index (None: none fails), when kept the recording on the CPU, and the largest tilts [N]
    (deg, inf where diverged). With `max_tilt` (deg) a delay whose flight tilts beyond it fails too."""
    N = len(delays)
    margins, errs, firsts, keep, tilts = {}, {}, {}, {}, {}
    for name, rec in recs.items():
        err = metrics.max_position_error(rec.pos, rec.pos_des)
        err = torch.where(rec.diverged, torch.full_like(err, math.inf), err).detach().to("cpu", torch.float64)
        tilt = metrics.max_tilt_deg(rec.quat)
        tilt = torch.where(rec.diverged, torch.full_like(tilt, math.inf), tilt).detach().to("cpu", torch.float64)
        margins[name], errs[name], firsts[name], tilts[name] = {}, {}, {}, {}
        if keep_recordings:
            keep[name] = {}
        for j, tname in enumerate(trajectories):
            e = err[j * N:(j + 1) * N].tolist()
            errs[name][tname] = e
            tilts[name][tname] = tilt[j * N:(j + 1) * N].tolist()
            if max_tilt is not None:  # a tumbling flight fails as one beyond e_th does
                e = [x if not metrics.delay_failed(x, e_th, a, max_tilt) else math.inf
                     for x, a in zip(e, tilts[name][tname])]
            margins[name][tname] = metrics.delay_margin(e, delays, e_th)
            bad = [k for k, x in enumerate(e) if metrics.delay_failed(x, e_th)]
            firsts[name][tname] = bad[0] if bad else None
            if keep_recordings:
                keep[name][tname] = recording_to_cpu(rec[slice(j * N, (j + 1) * N)])
    return margins, errs, firsts, keep, tilts
