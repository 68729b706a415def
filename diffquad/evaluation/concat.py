"""Several runs' trials in one flight: the trials of each run sampled exactly as `make_trials` samples them
(its own config, scenario and seed), side by side in one batch (env order: the first run's trials, then the
next …), flown once, and each run scored on its own envs exactly as `evaluate` scores it.

The closed loop's cost on a CPU is mostly per control period (kernel launches), not per env, so one flight
of E runs of B trials costs little more than one run's flight. Each run's envs fly exactly as in its own
flight: its vehicles, reference models, trajectories and initial states, and its disturbances with neutral
values where it lacks one that another run has (`diffquad.core.disturbance.concat_disturbances`: zero force,
torque and payload, switched off; latency 0; zero wind). With motor noise every run's block sees the noise
sequence of its own flight, which needs the same seed and number of trials in every run.

`evaluate_runs(controllers, configs)` gives the `EvalResult` of each config, the same summaries as
`evaluate(controllers, config)` to float32 rounding (tests/test_concat.py).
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
from diffquad.evaluation.experiments import EvalResult, evaluate, score
from diffquad.evaluation.resolve import RunConfig
from diffquad.evaluation.stacking import ConcatTrajectory, ControllerSpec, check_controllers, fly_controllers
from diffquad.evaluation.trials import Trials, make_trials

#: what every run of one joint flight must share (the simulator's and the loop's batch-wide settings)
SHARED_FIELDS = ("dt", "duration", "device", "dtype", "stack", "compile", "motor_noise", "motor_noise_clip")


@dataclass(eq=False)
class ConcatTrials:
    """The trials of several runs in one batch: `parts[j]` drives envs `slices[j]`; `true_params`,
    `reference_params` [ΣB_j], `trajectory` [ΣB_j], `init_state` [ΣB_j] or None (every run from hover);
    `noise_tiles`: how many equal blocks see the same motor-noise sequence (len(parts) when every run has
    the same number of trials, else 1)."""

    parts: list[Trials]
    slices: list[slice]
    true_params: QuadParams
    reference_params: QuadParams
    trajectory: object
    init_state: QuadState | None
    noise_tiles: int

    @property
    def config(self) -> RunConfig:
        """The first run's record (its batch-wide settings are every run's: `SHARED_FIELDS`)."""
        return self.parts[0].config

    def disturbances(self) -> Disturbances:
        """A fresh `Disturbances` of every run side by side (new wind models, same gusts)."""
        return concat_disturbances([p.disturbances() for p in self.parts], [p.num_trials for p in self.parts])


def concat_trials(trials: Sequence[Trials]) -> ConcatTrials:
    """The runs' trials side by side (module docstring). `InputError` where they cannot share one flight:
    a different `SHARED_FIELDS` value, or, with motor noise, a different seed or number of trials."""
    parts = list(trials)
    if not parts:
        raise InputError("concat_trials needs at least one run's trials")
    first = parts[0].config
    for p in parts[1:]:
        for name in SHARED_FIELDS:
            if getattr(p.config, name) != getattr(first, name):
                raise InputError(f"runs flown together must share {name}: {getattr(first, name)!r} "
                                 f"({first.experiment}) vs {getattr(p.config, name)!r} ({p.config.experiment})")
        if first.motor_noise and (p.config.seed, p.num_trials) != (first.seed, parts[0].num_trials):
            raise InputError("with motor noise, runs flown together must share the seed and number of "
                             f"trials (each block sees its own flight's noise): seed {first.seed}, "
                             f"{parts[0].num_trials} trials vs seed {p.config.seed}, {p.num_trials} trials")
    sizes = [p.num_trials for p in parts]
    edges = [sum(sizes[:j]) for j in range(len(sizes) + 1)]
    return ConcatTrials(
        parts=parts, slices=[slice(a, b) for a, b in itertools.pairwise(edges)],
        true_params=QuadParams.cat([p.true_params for p in parts]),
        reference_params=QuadParams.cat([p.reference_params for p in parts]),
        trajectory=_trajectory(parts), init_state=_init_state(parts),
        noise_tiles=len(parts) if len(set(sizes)) == 1 else 1)


def _trajectory_key(cfg: RunConfig) -> str:
    """What `make_trials`' trajectory draw depends on: equal keys, equal draws."""
    return json.dumps([cfg.trajectory, cfg.num_trials, cfg.vehicle, cfg.seed, cfg.duration, str(cfg.device),
                       str(cfg.dtype), cfg.trajectory_options], sort_keys=True, default=str)


def _trajectory(parts: list[Trials]):
    """The runs' trajectories side by side: where every run drew the same ones (same key) the first run's,
    indexed once per run (one evaluation per period instead of one per run); else a `ConcatTrajectory`."""
    if len({_trajectory_key(p.config) for p in parts}) == 1:
        B = parts[0].num_trials
        return parts[0].trajectory[torch.arange(B).repeat(len(parts))]
    return ConcatTrajectory([p.trajectory for p in parts])


def _init_state(parts: list[Trials]) -> QuadState | None:
    """The runs' initial states side by side (None: every run starts from the simulator's hover)."""
    if all(p.init_state is None for p in parts):
        return None
    states = [QuadState.hover(p.true_params) if p.init_state is None else p.init_state for p in parts]
    return QuadState.unchecked(*(torch.cat(x, 0) for x in zip(*(s.as_tuple() for s in states))))


def fly_concat(controllers: Mapping[str, ControllerSpec], joint: ConcatTrials, *,
               keep_recordings: bool = False) -> list[EvalResult]:
    """Fly `controllers` once on the joint trials and score each run on its own envs (`score`, with its run's
    `e_max`): one `EvalResult` per run, in order; their "flight" phase is the joint flight's wall time."""
    cfg = joint.config
    t0 = time.perf_counter()
    recs = fly_controllers(
        check_controllers(controllers), true_params=joint.true_params, reference_params=joint.reference_params,
        disturbances=joint.disturbances, trajectory=joint.trajectory, dt=cfg.dt, duration=cfg.duration,
        seed=cfg.seed, init_state=joint.init_state, stack=cfg.stack, compile=cfg.compile,
        noise_tiles=joint.noise_tiles)
    t1 = time.perf_counter()
    out = []
    for part, sl in zip(joint.parts, joint.slices):
        s0 = time.perf_counter()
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


__all__ = ["SHARED_FIELDS", "ConcatTrials", "concat_trials", "evaluate_runs", "fly_concat"]
