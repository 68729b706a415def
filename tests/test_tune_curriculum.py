"""The robust objective's latency curriculum (docs/tuning.md, "What is optimised"):

* a level n maps each trial's full-range draw k to ⌊k (n + 1) / (N + 1)⌋ periods, the top level is the draw
  itself, every other draw (vehicles, reference models, rotors) is the same at every level, and the
  latency ring (the flights' buffer length) does not depend on the level;
* the search starts at the widest level the start flies, widens while the held-out trials are flown, stays
  at a widened level not yet flown while its share of trials flown rises from checkpoint to checkpoint, falls
  back for good to the last level flown when it does not, and keeps the best point that flies the highest
  level.
"""

from __future__ import annotations

import math

import pytest
import torch

from diffquad.evaluation.resolve import resolve
from diffquad.optim.methods import _Levels
from diffquad.optim.robust import LatencyCurriculum, RobustConfig, RobustStream, perturb
from diffquad.optim.rollout import Flight, Score, flight_sim, max_errors


@pytest.mark.parametrize("experiment", ["no", "latency"])
def test_levels_scale_the_same_draw(experiment):
    N = 5
    cfg = RobustConfig(max_latency_steps=N)
    run = resolve("clean", experiment=experiment, trajectory="circle", seed=3, num_trials=48, duration=0.5)
    stream = RobustStream(run, 48, 0.5, robust=cfg)
    top = stream(2)
    k = top.sample.extra_latency
    assert len(set(k.tolist())) == N + 1
    base = stream.heldout().sample.base.disturbances(top.nominal, top.dt).latency_steps
    ring = N + (0 if base is None else int(base.max()))
    for n in range(N + 1):
        stream.latency_level = n
        t = stream(2)
        assert torch.equal(t.sample.extra_latency, k * (n + 1) // (N + 1))
        assert int(t.sample.extra_latency.max()) == n  # the level is the largest latency drawn
        assert torch.equal(t.true_params.motor_eff, top.true_params.motor_eff)
        assert torch.equal(t.reference_params.mass, top.reference_params.mass)
        assert t.sample.latency_ring == ring
        sim = flight_sim(Flight(None, t))
        assert sim.rows.buf_len == ring + 1
    with pytest.raises(ValueError, match="latency level"):
        perturb(stream.heldout(), cfg, 0, N + 1)


class _FakeProblem:
    """A problem whose held-out score depends on the curriculum level and on z: the point flies level n when
    n ≤ z[0]; its loss is z[1] (a stand-in for flying, so the selection rule can be seen)."""

    def __init__(self):
        self.level = 5
        self.heldout = None

    def score(self, z):
        flown = self.level <= float(z[0])
        lost = int(z[2]) if len(z) > 2 else 2  # trials lost where not flown (default 2 of 20: 90 % flown)
        errs = [0.5] * 20 if flown else [0.5] * (20 - lost) + [1.5] * (lost - 1) + [math.inf]
        return Score(loss=float(z[1]) + self.level, rmse=None, success_rate=1.0, env_seconds=1.0, max_err=errs)


class _FakeCurriculum(LatencyCurriculum):
    def __init__(self, problem):
        self.problem, self.success, self.top, self.e_th = problem, 0.95, 5, 1.0

    @property
    def level(self):
        return self.problem.level

    def set(self, level):
        self.problem.level = level


def test_search_levels_descend_widen_fall_back_and_select():
    p = _FakeProblem()
    lv = _Levels(p, _FakeCurriculum(p))
    s = lv.start(torch.tensor([1.0, 3.0]))  # flies levels 0 and 1 only
    assert lv.level == 1 and lv.start_level == 1 and lv.cur.flown(s) and lv.held_s == 5.0
    # flown at its level with a lower loss: the new best; the level widens to 2, where it is not flown: the
    # search trains there, the best stays the point that flies its level
    lv.checkpoint(torch.tensor([1.0, 0.5]))
    assert lv.level == 2 and lv.best_level == 1 and math.isclose(lv.best.loss, 1.5)
    lv.checkpoint(torch.tensor([3.0, 9.0]))  # flies 2 and 3: widens to 4 (not flown); the highest level flown wins
    assert lv.level == 4 and lv.best_level == 3 and math.isclose(lv.best.loss, 12.0)
    # 4 still not flown at the next checkpoint: back to 3 for good (scored there: not flown, not kept)
    lv.checkpoint(torch.tensor([2.0, 0.0]))
    assert lv.level == 3 and lv.frozen and lv.best_level == 3 and float(lv.best_z[0]) == 3.0
    assert torch.equal(lv.restart, lv.best_z)  # the search goes on from the best point of level 3
    lv.restart = None
    lv.checkpoint(torch.tensor([5.0, 1.0]))  # flies everything: the best at 3, no more widening
    assert lv.level == 3 and math.isclose(lv.best.loss, 4.0) and lv.restart is None
    assert lv.describe() == {"top": 5, "start": 1, "final": 3, "best": 3, "fell_back": True}
    # without a curriculum: one score per call, best by loss
    q = _FakeProblem()
    plain = _Levels(q, None)
    plain.start(torch.tensor([0.0, 2.0]))
    plain.checkpoint(torch.tensor([0.0, 3.0]))
    assert plain.best_level == 0 and math.isclose(plain.best.loss, 7.0) and plain.describe() is None


def test_widened_level_stays_while_its_share_flown_rises():
    p = _FakeProblem()
    lv = _Levels(p, _FakeCurriculum(p))
    lv.start(torch.tensor([1.0, 3.0, 8.0]))  # flies levels 0 and 1
    lv.checkpoint(torch.tensor([1.0, 2.0, 8.0]))  # widened to 2: 12 of 20 flown there
    assert lv.level == 2 and not lv.frozen and math.isclose(lv.cur.share(lv.problem.score(torch.tensor(
        [1.0, 2.0, 8.0]))), 0.6)
    lv.checkpoint(torch.tensor([1.0, 2.0, 4.0]))  # 16 of 20: rising, so level 2 trains on
    assert lv.level == 2 and not lv.frozen and lv.restart is None
    lv.checkpoint(torch.tensor([1.0, 2.0, 3.0]))  # 17 of 20: still rising
    assert lv.level == 2 and not lv.frozen
    lv.checkpoint(torch.tensor([1.0, 2.0, 3.0]))  # 17 again: no longer rising, back to level 1 for good
    assert lv.level == 1 and lv.frozen and torch.equal(lv.restart, lv.best_z) and lv.best_level == 1
    q = _FakeProblem()
    lw = _Levels(q, _FakeCurriculum(q))
    lw.start(torch.tensor([1.0, 3.0, 8.0]))
    lw.checkpoint(torch.tensor([1.0, 2.0, 8.0]))
    lw.checkpoint(torch.tensor([1.0, 2.0, 4.0]))  # rising at level 2 ...
    lw.checkpoint(torch.tensor([2.0, 1.0, 4.0]))  # ... then flown: widens to 3, the best flies level 2
    assert lw.level == 3 and lw.best_level == 2 and not lw.frozen


def test_max_errors_marks_diverged_trials():
    from diffquad.evaluation.closed_loop import Recording

    pos = torch.zeros(3, 2, 3)
    pos[1, 0, 0], pos[2, 1, 2] = 2.0, 0.5
    rec = Recording(**{**{k: None for k in Recording.__dataclass_fields__}, "pos": pos,
                       "pos_des": torch.zeros(3, 2, 3), "diverged": torch.tensor([False, True])})
    assert max_errors(rec).tolist() == [2.0, math.inf]
