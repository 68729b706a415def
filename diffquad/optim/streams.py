"""Seed streams of training and held-out trials for rollout optimisation.

Training batch i and the held-out batch are sampled with `diffquad.evaluation.harness.make_trials` from
seeds derived from the run seed with `numpy.random.SeedSequence` under different stream names ("train" with
the iteration index, "heldout"), so the held-out trials are never trained on and a run seed gives the same
batches on every machine. An `eval/run.py --seed S` evaluation draws from S directly; pick an S the tuner did
not use (any S: the derived seeds are 31-bit hashes, a collision is a 1-in-2³¹ event).
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping
from typing import Any

import numpy as np

from diffquad.evaluation.harness import Trials, make_trials


def stream_seed(seed: int, stream: str, index: int = 0) -> int:
    """A 31-bit seed for (`seed`, `stream`, `index`)."""
    ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(stream.encode()), int(index)])
    return int(ss.generate_state(1, np.uint32)[0] >> np.uint32(1))


class TrialStream:
    """`stream(i)`: the training trials of iteration i (`batch` envs, `horizon` s); `heldout()`: the held-out
    trials (`heldout_trials` envs, `heldout_duration` s), sampled once and cached. `make_kw` go to
    `make_trials` (vehicle, dt, device, dtype, intensity, scenario options such as motor_noise)."""

    def __init__(self, experiment: str, trajectory: str, batch: int, seed: int, horizon: float,
                 heldout_trials: int, heldout_duration: float, make_kw: Mapping[str, Any] | None = None) -> None:
        self.experiment, self.trajectory = experiment, trajectory
        self.batch, self.seed, self.horizon = batch, seed, horizon
        self.heldout_trials, self.heldout_duration = heldout_trials, heldout_duration
        self.make_kw = dict(make_kw or {})
        self._heldout: Trials | None = None

    def __call__(self, i: int) -> Trials:
        return make_trials(experiment=self.experiment, trajectory=self.trajectory, num_trials=self.batch,
                           seed=stream_seed(self.seed, "train", i), duration=self.horizon, **self.make_kw)

    def heldout(self) -> Trials:
        if self._heldout is None:
            self._heldout = make_trials(experiment=self.experiment, trajectory=self.trajectory,
                                        num_trials=self.heldout_trials, seed=stream_seed(self.seed, "heldout"),
                                        duration=self.heldout_duration, **self.make_kw)
        return self._heldout


__all__ = ["TrialStream", "stream_seed"]
