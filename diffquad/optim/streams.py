"""Seed streams of training and held-out trials for rollout optimisation.

Training batch i and the held-out batch are sampled with `diffquad.evaluation.harness.make_trials` from
seeds derived from the run seed with `numpy.random.SeedSequence` under different stream names ("train" with
the iteration index, "heldout"), so the held-out trials are never trained on and a run seed gives the same
batches on every machine. An `eval/run.py --seed S` evaluation draws from S directly; pick an S the tuner did
not use (any S: the derived seeds are 31-bit hashes, a collision is a 1-in-2³¹ event).
"""

from __future__ import annotations

import zlib

import numpy as np

from diffquad.evaluation.harness import RunConfig, Trials, make_trials


def stream_seed(seed: int, stream: str, index: int = 0) -> int:
    """A 31-bit seed for (`seed`, `stream`, `index`)."""
    ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(stream.encode()), int(index)])
    return int(ss.generate_state(1, np.uint32)[0] >> np.uint32(1))


class TrialStream:
    """`stream(i)`: the training trials of iteration i (`batch` envs, `horizon` s); `heldout()`: the held-out
    trials, sampled once and cached. Both are the trials of the run record `base` (experiment, trajectory,
    vehicles, motor noise, scenario options, dt, device, dtype; `diffquad.evaluation.resolve`) at seeds derived
    from `base.seed`; the held-out ones have `base.num_trials` envs of `base.duration` s."""

    def __init__(self, base: RunConfig, batch: int, horizon: float) -> None:
        self.base, self.batch, self.horizon = base, batch, horizon
        self._heldout: Trials | None = None

    seed = property(lambda self: self.base.seed)
    experiment = property(lambda self: self.base.experiment)
    trajectory = property(lambda self: self.base.trajectory)
    heldout_trials = property(lambda self: self.base.num_trials)
    heldout_duration = property(lambda self: self.base.duration)

    def __call__(self, i: int) -> Trials:
        return make_trials(self.base.replace(num_trials=self.batch, seed=stream_seed(self.seed, "train", i),
                                             duration=self.horizon))

    def heldout(self) -> Trials:
        if self._heldout is None:
            self._heldout = make_trials(self.base.replace(seed=stream_seed(self.seed, "heldout")))
        return self._heldout


__all__ = ["TrialStream", "stream_seed"]
