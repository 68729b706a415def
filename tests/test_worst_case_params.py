"""The worst-case search's parametrisations (`diffquad.optim.adversary_params`): bounds, gradients into every
searched variable through the closed loop, the learned xadap on the gradient path, draws reproduced by the
search's starts, and the payload / rotoreff / uncertainty searches end to end (tiny flights)."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch
from cli_scripts import load_script

from diffquad.evaluation.config import generator
from diffquad.evaluation.resolve import RunConfig
from diffquad.evaluation.trials import make_trials
from diffquad.optim.adversary import TIE_RTOL, WorstCaseConfig, fly_stack, tiled, worst_case
from diffquad.optim.adversary_params import BaseKnotProfile, Points, make_adversary
from diffquad.optim.rollout import Flight, LossConfig, env_losses, fly_flight

BUDGET = {"force": 1.0, "wind": 3.0, "payload": 0.5, "rotoreff": 0.4, "uncertainty": 0.3}


def _trials(experiment: str, n: int = 2, duration: float = 0.4, **kw):
    """Undisturbed trials labelled `experiment` (what `worst_case` builds its flights on)."""
    tr = make_trials(RunConfig.build(setting="clean", experiment="no", num_trials=n, duration=duration, **kw))
    return dataclasses.replace(tr, config=tr.config.replace(experiment=experiment))


def _geo():
    pytest.importorskip("classical")
    from diffquad.control.registry import make_controller

    return make_controller("geo")


def test_base_profile_reproduces_its_base_and_stays_in_the_ball():
    base = torch.tensor([[[0.5, 0.0, 0.0], [3.0, 4.0, 0.0]]], dtype=torch.float64)  # the second beyond r = 2
    prof = BaseKnotProfile(base, torch.zeros(1, 2, 3, dtype=torch.float64), 0.5, 0.01, 2.0)
    assert torch.equal(prof(torch.tensor([0.0], dtype=torch.float64)), base[:, 0])
    assert torch.allclose(prof(torch.tensor([0.01], dtype=torch.float64)), torch.tensor([[1.2, 1.6, 0.0]],
                                                                                         dtype=torch.float64))
    knots = torch.full((1, 2, 3), 5.0, dtype=torch.float64, requires_grad=True)
    v = BaseKnotProfile(base, knots, 0.5, 0.01, 2.0)(torch.tensor([0.005], dtype=torch.float64))
    assert float(v.detach().norm()) == pytest.approx(2.0)
    assert prof.repeat(3).batch_size == 3


@pytest.mark.parametrize("experiment", sorted(BUDGET))
def test_gradients_reach_every_searched_variable_through_the_closed_loop(experiment):
    ctrl = _geo()
    tr = _trials(experiment)
    adv = make_adversary(experiment, BUDGET[experiment], tr, 0.1)
    p = adv.canonical(adv.uniform(2, generator(0, "worst_case")))
    values = {k: v.to(tr.dtype).requires_grad_(True) for k, v in p.values.items()}
    env, d = adv.flight_parts(Points(values, p.fixed), tr)
    rec = fly_flight(Flight(ctrl, env, disturbances=d))
    loss = env_losses(rec, env.reference_params, LossConfig(objective="rmse", maximize=True)).sum()
    grads = torch.autograd.grad(loss, list(values.values()))
    for name, g in zip(values, grads):
        assert torch.isfinite(g).all() and float(g.abs().sum()) > 0, name


def test_sampler_draws_are_brought_into_the_searched_set():
    tr = _trials("rotoreff")
    adv = make_adversary("rotoreff", 0.4, tr, 0.1)
    loss = adv.sampler(64, generator(0, "worst_case"), tr).values["loss"]
    assert float(loss.min()) == 0.0 and float(loss.max()) <= 0.4  # factors above 1 set to 1
    unc = make_adversary("uncertainty", 0.3, _trials("uncertainty"), 0.1)
    delta = unc.sampler(8, generator(0, "worst_case"), tr).values["delta"]
    assert delta.shape == (8, 15) and float(delta.abs().max()) <= 0.3 + 1e-12
    pay = make_adversary("payload", 0.5, _trials("payload"), 0.1)
    s = pay.sampler(8, generator(0, "worst_case"), tr)
    assert torch.all(s.values["mass_ratio"] == 0.5) and float(s.values["offset_rel"].abs().max()) <= 0.2


def test_one_disturbance_gives_the_same_metrics_in_any_batch_layout():
    """A draw (one layout), a search start (another) and the re-simulation (a third) fly one disturbance."""
    ctrl = _geo()
    tr = _trials("wind", n=2, duration=0.5, motor_noise=20.0)
    adv = make_adversary("wind", 3.0, tr, 0.25)
    pts = adv.canonical(adv.sampler(2, generator(0, "worst_case"), tr))
    from diffquad.optim.adversary import trial_metrics

    got = [trial_metrics(fly_stack([ctrl], tiled(tr, c), adv, pts.repeat(c), 0.5), 5.0)["pos_rmse"][:2]
           for c in (1, 3, 9)]
    for g in got[1:]:
        assert torch.allclose(g, got[0], rtol=TIE_RTOL, atol=0)


@pytest.mark.parametrize("experiment", ["payload", "rotoreff", "uncertainty"])
def test_static_searches_respect_their_bounds_and_beat_every_draw(experiment):
    ctrl = _geo()
    I = BUDGET[experiment]
    wc = WorstCaseConfig(intensity=I, iterations=1, restarts=2, draws=2)
    res = worst_case({"geo": lambda: ctrl}, setting="clean", experiment=experiment, num_trials=2, duration=0.4,
                     motor_noise=20.0, worst=wc)
    c = res.controllers["geo"]
    assert c.method == "adam" and 0 < c.max_norm <= I
    v = c.found.values
    if experiment == "payload":
        assert float(v["mass_ratio"].min()) >= 0 and float(v["offset_rel"].abs().max()) <= 0.2
    elif experiment == "rotoreff":
        assert float(v["loss"].min()) >= 0 and float(v["loss"].max()) <= I
    else:
        assert float(v["delta"].abs().max()) <= I
    largest = c.draws["pos_rmse"].amax(0)
    assert bool((c.worst["pos_rmse"] >= largest * (1 - TIE_RTOL)).all()), (c.worst["pos_rmse"], largest)


def test_xadap_takes_the_gradient_path():
    pytest.importorskip("policies")
    from diffquad.control.registry import make_controller

    res = worst_case({"xadap": lambda: make_controller("xadap")}, setting="clean", experiment="force", num_trials=2,
                     duration=0.4, worst=WorstCaseConfig(intensity=1.0, iterations=1, restarts=1, draws=2, knot_dt=0.1))
    c = res.controllers["xadap"]
    assert c.method == "adam" and c.backward_factor is not None
    # and the gradient through an xadap flight reaches the knots
    tr = _trials("force")
    adv = make_adversary("force", 1.0, tr, 0.1)
    p = adv.canonical(adv.uniform(2, generator(0, "worst_case")))
    knots = p.values["knots"].to(tr.dtype).requires_grad_(True)
    env, d = adv.flight_parts(Points({"knots": knots}, p.fixed), tr)
    rec = fly_flight(Flight(make_controller("xadap"), env, disturbances=d))
    (g,) = torch.autograd.grad(((rec.pos - rec.pos_des) ** 2).sum(), knots)
    assert torch.isfinite(g).all() and float(g.abs().sum()) > 0


def test_cli_payload_worst_case_writes_its_parameters(tmp_path):
    pytest.importorskip("classical")
    cli = load_script("eval_run_worst_payload", "eval/run.py")
    out = tmp_path / "wc"
    assert cli.main(["--controller", "geo", "--setting", "clean", "--experiment", "payload", "--worst_case",
                     "--intensity", "0.4", "--num_trials", "2", "--duration", "0.5", "--worst_case_iterations",
                     "1", "--out", str(out), "--no_progress"]) == 0
    d = json.loads((out / "worst_case.json").read_text())
    assert d["experiment"] == "payload" and [p["name"] for p in d["parameters"]] == ["mass_ratio", "offset_rel"]
    w = d["controllers"]["geo"]["worst_disturbance"]
    assert 0 <= w["mass_ratio"] <= 0.4 and len(w["offset_rel"]) == 3 and len(w["switch"]) >= 1
    assert d["controllers"]["geo"]["max_norm"] <= 0.4
    assert (out / "worst_case_payload.png").stat().st_size > 0


def test_reach_lets_a_profile_reverse_a_base_at_the_bound():
    """Knots within ‖u‖ ≤ reach · I: reach 2 turns a wind draw at the bound (3 m/s along x) into its reverse,
    reach 1 only cancels it; the applied wind stays within the bound either way, and the uniform draws stay
    uniform in the bounded set ‖u‖ ≤ I whatever the reach."""
    tr = _trials("wind")
    for reach, expect in ((1.0, 0.0), (2.0, -3.0)):
        adv = make_adversary("wind", 3.0, tr, 0.2, reach=reach)
        base = torch.zeros(1, adv.steps, 3, dtype=torch.float64)
        base[..., 0] = 3.0
        knots = torch.zeros(1, adv.G, 3, dtype=torch.float64)
        knots[..., 0] = -10.0
        p = adv.canonical(Points({"knots": knots}, {"base": base}))
        assert float(p.values["knots"][..., 0].min()) == pytest.approx(-3.0 * reach)
        v = adv.applied(p)
        assert float(v[..., 0].max()) == pytest.approx(expect, abs=1e-9)
        assert float(v.norm(dim=-1).max()) <= 3.0 * (1 + 1e-12)
        u = adv.uniform(200, generator(0, "worst_case")).values["knots"]
        assert float(u.norm(dim=-1).max()) <= 3.0 * (1 + 1e-12)
    with pytest.raises(Exception, match="reach"):
        WorstCaseConfig(reach=0.0)



def test_one_sided_projection_lets_a_descent_step_leave_the_bound_inward():
    """At a base on the bound P's own derivative has no radial part; `one_sided` adds the radial part of the
    gradient where a descent step points into the set, not where it points out; the same forward values."""
    base = torch.tensor([[[2.0, 0.0, 0.0]]], dtype=torch.float64)
    t = torch.tensor([0.0], dtype=torch.float64)
    grads = {}
    for one_sided in (False, True):
        for sign in (1.0, -1.0):  # loss = sign · (v_x + v_y): descent moves v_x by −sign
            knots = torch.zeros(1, 2, 3, dtype=torch.float64, requires_grad=True)
            v = BaseKnotProfile(base, knots, 0.5, 0.01, 2.0, one_sided=one_sided)(t)
            assert v.detach().tolist() == [[2.0, 0.0, 0.0]]
            (g,) = torch.autograd.grad(sign * (v[0, 0] + v[0, 1]), knots)
            grads[one_sided, sign] = g[0, 0].tolist()
    assert grads[False, 1.0] == pytest.approx([0.0, 1.0, 0.0])
    assert grads[True, 1.0] == pytest.approx([1.0, 1.0, 0.0])  # descent: v_x down, into the ball
    assert grads[True, -1.0] == pytest.approx([0.0, -1.0, 0.0])  # descent: v_x up, cut by the bound


def test_wind_scan_patterns_lie_on_the_bound_and_the_reference_row_is_one(capsys):
    scan = load_script("worst_case_wind_scan", "bench/worst_case_wind_scan.py")
    res = scan.scan(["geo"], "paper", 3.0, 1, 1375770165, azimuths=2, duration=0.5)
    assert res["constant"]["geo"] == 1.0 and res["constant [m]"]["geo"] > 0
    assert all(math.isfinite(v["geo"]) and v["geo"] > 0 for v in res.values())
    assert {"constant-3d", "square 0.5", "sine 4", "rotating 2", "against horizontal velocity"} <= set(res)
    trials = scan.search_trials(scan.resolve("paper", ["geo"], experiment="wind", num_trials=2, intensity=None,
                                             device="cpu", seed=1375770165, duration=0.5))
    t = torch.arange(21, dtype=torch.float64) * 0.01
    for name, ws in scan.patterns(t, trials, 3.0, 4).items():
        for w in ws:
            n = w.norm(dim=-1)
            assert w.shape == (2, 21, 3), name
            if name.split()[0] in ("constant", "constant-3d", "square", "rotating"):
                assert torch.allclose(n, torch.full_like(n, 3.0)), name
            assert n.max() <= 3.0 + 1e-9, name
    with pytest.raises(SystemExit) as e:
        scan.main(["--intensity", "nan", "--num_trials", "1"])
    assert e.value.code == 2 and "--intensity" in capsys.readouterr().err
