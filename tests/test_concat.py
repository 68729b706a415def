"""Several runs' trials in one flight (`diffquad.evaluation.concat`) and the disturbance concatenation under it
(`diffquad.core.disturbance.concat_disturbances`): every experiment's summary equals its own flight's."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from diffquad.control import registry
from diffquad.core.disturbance import (
    ConcatProfile,
    ConcatWind,
    Disturbances,
    KnotProfile,
    ProfileWind,
    TiledWind,
    concat_disturbances,
)
from diffquad.evaluation.concat import concat_trials, evaluate_runs, fly_concat
from diffquad.evaluation.config import InputError
from diffquad.evaluation.experiments import evaluate
from diffquad.evaluation.resolve import resolve
from diffquad.evaluation.trials import make_trials
from diffquad.scenarios import SCENARIOS
from diffquad.scenarios.wind import DrydenWind

#: switches early enough that the force, torque and payload act within the short trials
SWITCH = {"window": (0.1, 0.5), "count": (1, 2), "min_gap": 0.1}
#: a flight smooth enough that float32 rounding stays rounding (a primitive chain squeezed into 0.6 s from zero
#: rotor speed is flown ≈ 1 m off its path, and there the two batch layouts' rounding grows to ≈ 1e-3 m)
B, DURATION, TRAJ = 4, 0.6, "circle"


def _configs(setting="paper", **kw):
    """One record per experiment (the `paper` setting: motor noise, its wind, octant force and torque)."""
    early = {"scenario_options": {"switch": SWITCH}}
    return [resolve(setting, ["geo"], experiment=e, trajectory=TRAJ, seed=3, num_trials=B, duration=DURATION,
                    **(early if e in ("force", "torque", "payload") else {}), **kw) for e in SCENARIOS]


def _controllers(cfg):
    """Two gain sets of geo (its setting's and one with a stiffer position loop), as `compare_gains` builds
    them."""
    opts = dict(cfg.controller_options["geo"])
    stiff = {k: [(1.5 if k in ("kx", "kv") else 1.0) * x for x in v] for k, v in cfg.gains["geo"].items()}
    return {label: (lambda g=g: registry.make_controller("geo", gains=g, dt=cfg.dt, **opts))
            for label, g in (("base", dict(cfg.gains["geo"])), ("stiff", stiff))}


def _assert_same(a, b):
    for name in a.controllers:
        ra, rb = a.controllers[name], b.controllers[name]
        for field in ("pos_rmse", "heading_err_deg", "max_err"):
            torch.testing.assert_close(getattr(rb, field), getattr(ra, field), rtol=1e-5, atol=1e-7)
        assert torch.equal(ra.failed, rb.failed)
        for k, v in ra.summary.items():
            assert rb.summary[k] == pytest.approx(v, rel=1e-5, abs=1e-7), (a.experiment, name, k)


def test_one_flight_of_every_experiment_equals_each_experiments_own_flight():
    cfgs = _configs()
    ctrls = _controllers(cfgs[0])
    trials = [make_trials(c) for c in cfgs]
    # the disturbances do act in these short trials (else the comparison would not see a leak)
    for e in ("force", "torque", "payload"):
        d = trials[SCENARIOS.index(e)].disturbances()
        sw = d.force_switch if e == "force" else d.torque_switch if e == "torque" else d.payload_switch
        assert bool((sw[:, 0] < DURATION).any()), e
    joint = evaluate_runs(ctrls, cfgs)
    own = [evaluate(ctrls, c, keep_recordings=False) for c in cfgs]
    assert [r.experiment for r in joint] == list(SCENARIOS)
    for a, b in zip(own, joint):
        _assert_same(a, b)
    # the same comparison sees a leak: the wind of the wind experiment blowing on every experiment's envs
    jt = concat_trials(trials)
    wind = SCENARIOS.index("wind")
    leaky = dataclasses.replace(jt)
    leaky.disturbances = lambda: dataclasses.replace(
        jt.disturbances(), wind=TiledWind(trials[wind].disturbances().wind, len(trials), B))
    leaked = fly_concat(ctrls, leaky)
    no = SCENARIOS.index("no")
    with pytest.raises(AssertionError):
        _assert_same(own[no], leaked[no])
    _assert_same(own[wind], leaked[wind])


def test_runs_flown_together_must_share_the_batch_wide_settings():
    cfgs = _configs()
    short = cfgs[1].replace(duration=0.5)
    with pytest.raises(InputError, match="must share duration: 0.6"):
        concat_trials([make_trials(cfgs[0]), make_trials(short)])
    with pytest.raises(InputError, match="at least one"):
        concat_trials([])
    # the seeds and sizes may differ: each run keeps its own draws and its own motor-noise block (runs of the
    # same seed and size side by side share one draw, tiled)
    joint = concat_trials([make_trials(c) for c in (cfgs[0], cfgs[1], cfgs[2].replace(seed=4, num_trials=3),
                                                   cfgs[3])])
    assert joint.noise_runs == [(B, 2, 3), (3, 1, 4), (B, 1, 3)] and joint.true_params.batch_size == 3 * B + 3
    assert [s.stop - s.start for s in joint.slices] == [B, B, 3, B]
    # and fly as their own flights, motor noise included
    pair = [cfgs[0], cfgs[1].replace(seed=4, num_trials=3)]
    ctrls = _controllers(cfgs[0])
    for a, b in zip([evaluate(ctrls, c, keep_recordings=False) for c in pair], evaluate_runs(ctrls, pair)):
        _assert_same(a, b)


def test_concat_disturbances_is_neutral_where_a_batch_lacks_a_part():
    a = Disturbances(force=torch.ones(2, 3), force_switch=torch.tensor([[0.5, 1.0], [0.2, math.inf]]),
                     latency_steps=torch.tensor([1, 2]))
    b = Disturbances()
    c = Disturbances(payload_mass=torch.tensor([0.1, 0.2, 0.3]), payload_offset=torch.zeros(3, 3),
                     torque=torch.full((3, 3), 0.01))
    d = concat_disturbances([a, b, c], [2, 1, 3])
    assert torch.equal(d.force, torch.cat((torch.ones(2, 3), torch.zeros(4, 3))))
    assert d.force_switch.shape == (6, 2) and torch.equal(d.force_switch[:2], a.force_switch)
    assert bool(torch.isinf(d.force_switch[2:]).all())  # never on where there is no force
    assert torch.equal(d.torque, torch.cat((torch.zeros(3, 3), c.torque))) and d.torque_switch is None
    assert d.payload_mass.tolist() == pytest.approx([0, 0, 0, 0.1, 0.2, 0.3])
    # c's payload is attached from the start (a switch at 0 s), the others never
    assert d.payload_switch[:, 0].tolist() == [math.inf] * 3 + [0.0] * 3
    assert d.latency_steps.tolist() == [1, 2, 0, 0, 0, 0]
    assert d.wind is None and d.force_profile is None
    with pytest.raises(ValueError, match="motor noise is batch-wide"):
        concat_disturbances([a, Disturbances(motor_noise_std=1.0)], [2, 1])
    with pytest.raises(ValueError, match="one size per part"):
        concat_disturbances([a, b], [2])
    with pytest.raises(ValueError, match="force must be a tensor of shape"):
        concat_disturbances([a, b], [3, 1])


def test_concat_wind_and_profile_step_each_part_as_alone():
    def dryden(seed):
        speed, azimuth, gust = torch.tensor([1.0, 2.0]), torch.tensor([0.0, 1.0]), torch.tensor([0.3, 0.4])
        return DrydenWind(speed, azimuth, gust, seed=seed)

    prof = KnotProfile(torch.arange(12.0).reshape(2, 2, 3), 0.05)
    w = ConcatWind([dryden(5), None, ProfileWind(prof)], [2, 3, 2])
    alone, alone_p = dryden(5), ProfileWind(prof)
    for _ in range(3):
        got = w.step(0.01)
        assert got.shape == (7, 3) and torch.equal(got[2:5], torch.zeros(3, 3))
        assert torch.equal(got[:2], alone.step(0.01)) and torch.equal(got[5:], alone_p.step(0.01))
    # a reset of the last part's envs leaves the first part's gusts alone
    before = w.parts[0].gust().clone()
    w.reset(torch.tensor([6]))
    assert torch.equal(w.parts[0].gust(), before) and w.parts[2]._k.tolist() == [3, 0]
    p = ConcatProfile([None, prof], [1, 2])
    t = torch.tensor([0.3, 0.02, 0.07])
    assert torch.equal(p(t), torch.cat((torch.zeros(1, 3), prof(t[1:]))))
    assert torch.equal(p.repeat(2)(t.repeat(2)), p(t).repeat(2, 1))
    with pytest.raises(ValueError, match="part 0 has batch 2, expected 3"):
        ConcatWind([dryden(1)], [3])
