"""Several runs' trials in one flight: the trials of each run sampled exactly as `make_trials` samples them
(its own config, scenario and seed), side by side in one batch (env order: the first run's trials, then the
next …), flown once, and each run scored on its own envs exactly as `evaluate` scores it. A run's
delay-margin batch (`diffquad.evaluation.experiments.delay_batch`) can be one of the parts, read as
`delay_margin` reads it (`evaluate_with_margin`).

The closed loop's cost on a CPU is mostly per control period (kernel launches), not per env, so one flight
of E runs of B trials costs little more than one run's flight. Each run's envs fly exactly as in its own
flight: its vehicles, reference models, trajectories and initial states, and its disturbances with neutral
values where it lacks one that another run has (`diffquad.core.disturbance.concat_disturbances`: zero force,
torque and payload, switched off; latency 0; zero wind; the latency ring as long as the largest latency of
any run). With motor noise every run's block sees the noise sequence of its own flight: its own generator on
its seed's "sim" stream, drawing its own number of envs per period (`QuadSim(noise_blocks=...)`; consecutive
runs of the same seed and size share one draw, tiled). The motor-noise level itself is batch-wide, so runs
with different levels cannot share a flight.

`evaluate_runs(controllers, configs)` gives the `EvalResult` of each config, the same summaries as
`evaluate(controllers, config)` to float32 rounding (tests/test_concat.py); `evaluate_with_margin` adds the
`DelayMarginResult` of a delay-margin record, the same margins as `delay_margin` (tests/test_concat_margin.py).
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch

from diffquad.core.disturbance import Disturbances, concat_disturbances
from diffquad.core.params import QuadParams
from diffquad.core.state import QuadState
from diffquad.evaluation.config import InputError
from diffquad.evaluation.experiments import (
    DelayBatch,
    DelayMarginResult,
    EvalResult,
    delay_batch,
    delay_margin,
    evaluate,
    read_delay_margin,
    score,
)
from diffquad.evaluation.resolve import RunConfig
from diffquad.evaluation.stacking import (
    ConcatTrajectory,
    ControllerSpec,
    NoiseRun,
    check_controllers,
    fly_controllers,
)
from diffquad.evaluation.trials import Trials, make_trials

#: what every run of one joint flight must share (the simulator's and the loop's batch-wide settings)
SHARED_FIELDS = ("dt", "duration", "device", "dtype", "stack", "compile", "motor_noise", "motor_noise_clip")


#: a part of a joint flight: one run's trials, or one run's delay-margin batch
Part = Trials | DelayBatch


@dataclass(eq=False)
class ConcatTrials:
    """The trials (and delay-margin batches) of several runs in one batch: `parts[j]` drives envs `slices[j]`;
    `true_params`, `reference_params` [ΣB_j], `trajectory` [ΣB_j], `init_state` [ΣB_j] or None (every run
    from hover); `noise_runs`: the motor-noise blocks (`fly_controllers`' `noise_runs`: consecutive runs of
    the same seed and size share one draw, tiled)."""

    parts: list[Part]
    slices: list[slice]
    true_params: QuadParams
    reference_params: QuadParams
    trajectory: object
    init_state: QuadState | None
    noise_runs: list[NoiseRun]

    @property
    def config(self) -> RunConfig:
        """The first run's record (its batch-wide settings are every run's: `SHARED_FIELDS`)."""
        return self.parts[0].config

    def disturbances(self) -> Disturbances:
        """A fresh `Disturbances` of every run side by side (new wind models, same gusts)."""
        return concat_disturbances([p.disturbances() for p in self.parts], [p.num_trials for p in self.parts])


def shared_mismatch(a: RunConfig, b: RunConfig) -> str | None:
    """The first of `SHARED_FIELDS` in which two runs differ (None: they can share a flight)."""
    return next((name for name in SHARED_FIELDS if getattr(a, name) != getattr(b, name)), None)


def concat_trials(trials: Sequence[Part]) -> ConcatTrials:
    """The runs' trials (or delay-margin batches) side by side (module docstring). `InputError` where they
    cannot share one flight: a different `SHARED_FIELDS` value."""
    parts = list(trials)
    if not parts:
        raise InputError("concat_trials needs at least one run's trials")
    first = parts[0].config
    for p in parts[1:]:
        name = shared_mismatch(first, p.config)
        if name is not None:
            raise InputError(f"runs flown together must share {name}: {getattr(first, name)!r} "
                             f"({first.experiment}) vs {getattr(p.config, name)!r} ({p.config.experiment})")
    sizes = [p.num_trials for p in parts]
    edges = [sum(sizes[:j]) for j in range(len(sizes) + 1)]
    return ConcatTrials(
        parts=parts, slices=[slice(a, b) for a, b in itertools.pairwise(edges)],
        true_params=QuadParams.cat([p.true_params for p in parts]),
        reference_params=QuadParams.cat([p.reference_params for p in parts]),
        trajectory=_trajectory(parts), init_state=_init_state(parts), noise_runs=_noise_runs(parts))


def _noise_runs(parts: list[Part]) -> list[NoiseRun]:
    """One motor-noise block per part, (envs, 1, seed), consecutive equal blocks merged into one tiled draw
    (each part the noise of its own flight: a part's flight draws [envs, 4] per period from its seed)."""
    out: list[list[int]] = []
    for p in parts:
        if out and (out[-1][0], out[-1][2]) == (p.num_trials, p.config.seed):
            out[-1][1] += 1
        else:
            out.append([p.num_trials, 1, p.config.seed])
    return [(rows, tiles, seed) for rows, tiles, seed in out]


def _trajectory_key(p: Part) -> str | None:
    """What `make_trials`' trajectory draw depends on: equal keys, equal draws (None: not a run's trials)."""
    if not isinstance(p, Trials):
        return None
    cfg = p.config
    return json.dumps([cfg.trajectory, cfg.num_trials, cfg.vehicle, cfg.seed, cfg.duration, str(cfg.device),
                       str(cfg.dtype), cfg.trajectory_options], sort_keys=True, default=str)


def _trajectory(parts: list[Part]):
    """The parts' trajectories side by side: consecutive runs that drew the same ones (same key) as the first
    of them, indexed once per run (one evaluation per period instead of one per run); the groups, where
    several, as one flat `ConcatTrajectory`."""
    groups: list[tuple[str | None, list[Part]]] = []
    for p in parts:
        key = _trajectory_key(p)
        if groups and key is not None and groups[-1][0] == key:
            groups[-1][1].append(p)
        else:
            groups.append((key, [p]))
    trajs = []
    for _, ps in groups:
        one = ps[0].trajectory
        t = one if len(ps) == 1 else one[torch.arange(ps[0].num_trials).repeat(len(ps))]
        trajs += t.parts if isinstance(t, ConcatTrajectory) else [t]
    return trajs[0] if len(trajs) == 1 else ConcatTrajectory(trajs)


def _init_state(parts: list[Trials]) -> QuadState | None:
    """The runs' initial states side by side (None: every run starts from the simulator's hover)."""
    if all(p.init_state is None for p in parts):
        return None
    states = [QuadState.hover(p.true_params) if p.init_state is None else p.init_state for p in parts]
    return QuadState.unchecked(*(torch.cat(x, 0) for x in zip(*(s.as_tuple() for s in states))))


def fly_concat(controllers: Mapping[str, ControllerSpec], joint: ConcatTrials, *,
               keep_recordings: bool = False) -> list[EvalResult | DelayMarginResult]:
    """Fly `controllers` once on the joint trials and score each run on its own envs (`score`, with its run's
    `e_max`; a delay-margin batch through `read_delay_margin`): one result per part, in order; their
    "flight" phase (a delay margin's `wall_s`) is the joint flight's wall time."""
    cfg = joint.config
    t0 = time.perf_counter()
    recs = fly_controllers(
        check_controllers(controllers), true_params=joint.true_params, reference_params=joint.reference_params,
        disturbances=joint.disturbances, trajectory=joint.trajectory, dt=cfg.dt, duration=cfg.duration,
        seed=cfg.seed, init_state=joint.init_state, stack=cfg.stack, compile=cfg.compile,
        noise_runs=joint.noise_runs)
    t1 = time.perf_counter()
    out = []
    for part, sl in zip(joint.parts, joint.slices):
        s0 = time.perf_counter()
        if isinstance(part, DelayBatch):
            out.append(read_delay_margin(part, {n: r[sl] for n, r in recs.items()}, keep_recordings, t0))
            continue
        results = {n: score(n, r[sl], part.config.e_max, keep_recordings) for n, r in recs.items()}
        out.append(EvalResult(trials=part, controllers=results,
                              phases={"flight": t1 - t0, "scoring": time.perf_counter() - s0}))
    return out


def evaluate_runs(controllers: Mapping[str, ControllerSpec], configs: Sequence[RunConfig], *,
                  keep_recordings: bool = False) -> list[EvalResult]:
    """`evaluate(controllers, config)` of every config (normal mode or a fixed intensity), all flown as one
    batch (module docstring): one `EvalResult` per config, in order. `InputError` for bad or incompatible
    configs (`concat_trials`). One config is `evaluate` itself."""
    if len(configs) == 1:
        return [evaluate(controllers, configs[0], keep_recordings=keep_recordings)]
    t0 = time.perf_counter()
    controllers = check_controllers(controllers)
    joint = concat_trials([make_trials(c) for c in configs])
    t1 = time.perf_counter()
    res = fly_concat(controllers, joint, keep_recordings=keep_recordings)
    wall = time.perf_counter() - t0
    for r in res:
        r.wall_s, r.phases = wall, {"trials": t1 - t0, **r.phases}
    return res


def evaluate_with_margin(controllers: Mapping[str, ControllerSpec], configs: Sequence[RunConfig],
                         delay_config: RunConfig, *, max_delay: float = 0.5,
                         keep_recordings: bool = False) -> tuple[list[EvalResult], DelayMarginResult]:
    """`evaluate_runs(controllers, configs)` and `delay_margin(controllers, delay_config, max_delay=...)`
    (`delay_config` in the delay-margin run mode) in one flight where every run shares `SHARED_FIELDS`, else
    the delay margin as a second flight: (an `EvalResult` per config, the `DelayMarginResult`). The same
    numbers either way (the margins exactly, the summaries to float32 rounding: tests/test_concat_margin.py);
    the delay margin's `wall_s` is the joint flight's when joined."""
    if not configs or any(shared_mismatch(configs[0], c) for c in [*configs[1:], delay_config]):
        runs = evaluate_runs(controllers, configs, keep_recordings=keep_recordings) if configs else []
        return runs, delay_margin(controllers, delay_config, max_delay=max_delay, keep_recordings=keep_recordings)
    t0 = time.perf_counter()
    controllers = check_controllers(controllers)
    joint = concat_trials([*(make_trials(c) for c in configs), delay_batch(delay_config, max_delay)])
    t1 = time.perf_counter()
    *res, dm = fly_concat(controllers, joint, keep_recordings=keep_recordings)
    wall = time.perf_counter() - t0
    for r in res:
        r.wall_s, r.phases = wall, {"trials": t1 - t0, **r.phases}
    return res, dm


__all__ = ["SHARED_FIELDS", "ConcatTrials", "concat_trials", "evaluate_runs", "evaluate_with_margin", "fly_concat",
           "shared_mismatch"]
