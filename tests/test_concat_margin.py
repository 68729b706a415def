"""The delay-margin test in the experiments' flight (`diffquad.evaluation.concat.evaluate_with_margin`) and the
per-block motor noise under it (`QuadSim(noise_blocks=...)`): each block's noise is its own flight's draw, bit
for bit, and the joined flight's margins and summaries are the separate flights'."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from diffquad import Disturbances, QuadParams, QuadSim
from diffquad.control import registry
from diffquad.evaluation.concat import concat_trials, evaluate_runs, evaluate_with_margin, fly_concat
from diffquad.evaluation.experiments import delay_batch, delay_margin
from diffquad.evaluation.resolve import resolve
from diffquad.evaluation.trials import make_trials
from diffquad.optim.compare import compare_gains

B, DURATION, SEED, MAX_DELAY = 3, 1.0, 5, 0.1


def _noise_of(sim: QuadSim, periods: int) -> list[torch.Tensor]:
    """The motor noise [B,4] the simulator adds in each of `periods` steps (its period function's argument)."""
    seen, period = [], sim._period

    def spy(*args):
        seen.append(args[9].clone())
        return period(*args)

    sim._period = spy
    hover = sim.params.hover_rotor_speeds()
    for _ in range(periods):
        sim.step(hover)
    return seen


def _sim(n: int, **kw) -> QuadSim:
    return QuadSim(QuadParams.large_quad(batch=n), disturbances=Disturbances(motor_noise_std=5.0), **kw)


def test_each_noise_block_draws_its_own_flight_s_noise_bit_for_bit():
    gen = lambda s: torch.Generator().manual_seed(s)
    # two stacked copies (noise_tiles) of [block a: 2 tiles of 3 envs | block b: 5 envs]
    joint = _noise_of(_sim(22, noise_tiles=2, noise_blocks=[(3, 2, gen(1)), (5, 1, gen(2))]), 4)
    own_a = _noise_of(_sim(3, generator=gen(1)), 4)
    own_b = _noise_of(_sim(5, generator=gen(2)), 4)
    for j, a, b in zip(joint, own_a, own_b):
        one = torch.cat([a, a, b], 0)
        assert torch.equal(j, torch.cat([one, one], 0))
    assert not torch.equal(own_a[0], own_b[0][:3])  # the blocks' generators differ: a mix-up would show
    # one block is `noise_tiles` as before
    assert all(torch.equal(x, y) for x, y in zip(_noise_of(_sim(6, noise_tiles=2, generator=gen(1)), 3),
                                                 _noise_of(_sim(6, noise_tiles=2, noise_blocks=[(3, 1, gen(1))]), 3)))
    with pytest.raises(ValueError, match="cover"):
        _sim(8, noise_blocks=[(3, 2, gen(1))])
    with pytest.raises(ValueError, match="generator=None"):
        _sim(3, generator=gen(1), noise_blocks=[(3, 1, gen(1))])
    with pytest.raises(ValueError, match="rows"):
        _sim(3, noise_blocks=[(0, 1, gen(1))])


def test_the_exported_period_replays_every_block_s_draw():
    """`fly(compile="aoti"/"graph")`'s period graph finds each block's generator in the simulator and draws
    from it outside the graph, in the eager order: the graph's rotor speeds (noise added there) are the eager
    flight's to round-off, far below the 5 rad/s noise a wrong draw would add."""
    from flights import traced_period_flight

    from diffquad.trajectories import make_trajectory

    def setup():
        p = QuadParams.large_quad(batch=7)
        blocks = [(2, 2, torch.Generator().manual_seed(1)), (3, 1, torch.Generator().manual_seed(2))]
        sim = QuadSim(p, disturbances=Disturbances(motor_noise_std=5.0), noise_blocks=blocks)
        return sim, registry.make_controller("geo"), make_trajectory("circle", 7), p

    ref, rotor, specs, _ = traced_period_flight(setup, "rotor")
    gens = [s[1] for s in specs]
    assert len(specs) == 2 and gens[0] != gens[1] and all("noise_blocks" in str(g) for g in gens)
    err = (rotor - ref.rotor).abs().max()
    assert 0 <= err < 0.05


def _runs(experiments=("no", "latency")):
    """Paper-setting records (motor noise 50 rad/s, also in the delay-margin mode) and two gain sets of geo."""
    runs = [resolve("paper", ["geo"], experiment=e, seed=SEED, num_trials=B, duration=DURATION) for e in experiments]
    dm = resolve("paper", ["geo"], run_mode="delay_margin", seed=SEED, num_trials=B, duration=DURATION)
    assert dm.motor_noise > 0 and runs[0].motor_noise == dm.motor_noise
    opts = dict(dm.controller_options["geo"])
    soft = {k: [(0.6 if k in ("kx", "kv") else 1.0) * x for x in v] for k, v in dm.gains["geo"].items()}
    ctrls = {label: (lambda g=g: registry.make_controller("geo", gains=g, dt=dm.dt, **opts))
             for label, g in (("base", dict(dm.gains["geo"])), ("soft", soft))}
    return runs, dm, ctrls


def test_one_flight_of_the_experiments_and_the_delay_margin_equals_their_own_flights():
    runs, dm_cfg, ctrls = _runs()
    joint_runs, joint_dm = evaluate_with_margin(ctrls, runs, dm_cfg, max_delay=MAX_DELAY)
    own_runs = evaluate_runs(ctrls, runs)
    own_dm = delay_margin(ctrls, dm_cfg, max_delay=MAX_DELAY, keep_recordings=False)
    assert joint_dm.margins == own_dm.margins and joint_dm.first_fail == own_dm.first_fail
    assert joint_dm.min == own_dm.min and joint_dm.delays == own_dm.delays
    # a test at all: the delays fail somewhere, not everywhere
    firsts = [f for per in own_dm.first_fail.values() for f in per.values()]
    assert any(f is not None for f in firsts) and any(f != 0 for f in firsts)
    for n in ctrls:
        for t in own_dm.trajectories:
            assert joint_dm.max_err[n][t] == pytest.approx(own_dm.max_err[n][t], rel=1e-5, abs=1e-6)
    for a, b in zip(own_runs, joint_runs):
        for n in ctrls:
            for k, v in a.controllers[n].summary.items():
                assert b.controllers[n].summary[k] == pytest.approx(v, rel=1e-5, abs=1e-7), (a.experiment, n, k)
    # the delay block's own noise is what makes it equal: the same flight with one draw for the whole batch
    # (the delay block then sees another part of the sequence) moves its errors well beyond rounding
    joint = concat_trials([*(make_trials(c) for c in runs), delay_batch(dm_cfg, MAX_DELAY)])
    lat = joint.disturbances().latency_steps[joint.slices[-1]]
    assert torch.equal(lat, joint.parts[-1].latency) and int(lat.max()) == len(own_dm.delays) - 1
    mixed = fly_concat(ctrls, dataclasses.replace(joint, noise_runs=[(joint.true_params.batch_size, 1, SEED)]))[-1]
    diff = max(abs(x - y) for t in own_dm.trajectories for x, y in zip(mixed.max_err["base"][t],
                                                                       own_dm.max_err["base"][t]))
    assert diff > 1e-3


def test_compare_gains_flies_once_and_falls_back_to_two_flights_where_the_noise_differs(monkeypatch):
    from diffquad.evaluation import concat, experiments

    flights = []
    for mod in (concat, experiments):
        monkeypatch.setattr(mod, "fly_controllers", lambda *a, _real=mod.fly_controllers, _m=mod.__name__, **k:
                            flights.append(_m) or _real(*a, **k))
    runs, dm_cfg, ctrls = _runs(("no",))
    g = dict(dm_cfg.gains["geo"])
    rep = compare_gains("geo", {"a": g, "b": g}, setting="paper", num_trials=B, seed=SEED, duration=DURATION,
                        max_delay=MAX_DELAY, experiments=("no",))
    assert flights == [concat.__name__]
    assert rep["delay_margin"]["margins"]["a"] == rep["delay_margin"]["margins"]["b"]
    assert set(rep["experiments"]["no"]) == {"a", "b"}
    # a delay-margin record without the motor noise (a setting with delay_margin_motor_noise off) cannot share
    # the flight (the noise is batch-wide): two flights
    flights.clear()
    _, dm = evaluate_with_margin(ctrls, runs, dm_cfg.replace(motor_noise=0.0), max_delay=0.03)
    assert flights == [experiments.__name__] * 2 and dm.motor_noise == 0.0 and len(dm.delays) == 4
