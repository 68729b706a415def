"""diffquad.optim (gains, tune): parameter transforms, gradients of the rollout loss (one step lowers the
loss, agreement with a central finite difference in float64, finite over the longest default horizon), the
gradient shaping, and every method under the budget. Tiny batches and short horizons."""

from __future__ import annotations

import math

import pytest
import torch

from classical.geo import GeoGains
from diffquad.evaluation.harness import make_trials
from diffquad.optim import (
    GradConfig,
    Log,
    Logit,
    LossConfig,
    Param,
    ParamSpace,
    Problem,
    SearchConfig,
    TrialStream,
    search,
)
from diffquad.optim import gains as tuning


def _problem(batch=3, horizon=1.0, dtype=torch.float32, scale=1.0, grad=None, experiment="no", loss=None,
             trajectory="random"):
    stream = TrialStream(experiment, trajectory, batch, 0, horizon, batch, horizon, {"dtype": dtype})
    base = tuning.scaled("geo", GeoGains(), tuning.tuned_names("geo"), scale) if scale != 1 else GeoGains()
    space = tuning.gain_space("geo")
    prob = Problem(space, tuning.make_builder("geo", base, dtype=dtype), stream, stream.heldout(), loss=loss,
                   grad=grad, dtype=dtype)
    return prob, space.encode(base.as_dict()), stream


# ---------------------------------------------------------------------- parameter spaces
def test_space_round_trip_and_transforms():
    space = ParamSpace([Param("k", (3,), Log(1e-3, 1e5)), Param("c", ()), Param("r", (2,), Logit(0.0, 1.0))])
    vals = {"k": torch.tensor([1.0, 20.0, 300.0]), "c": 2.5, "r": torch.tensor([0.01, 0.9])}
    z = space.encode(vals)
    assert z.shape == (6,) and space.dim == 6
    out = space.decode(z)
    assert torch.allclose(out["k"], vals["k"].double()) and out["c"].shape == ()
    assert torch.allclose(out["r"], vals["r"].double())
    # projection keeps a log gain in its box; the logit transform never leaves its interval
    big = space.project(z + 100.0)
    assert float(space.decode(big)["k"].max()) <= 1e5 * (1 + 1e-9)
    assert float(space.decode(big)["r"].max()) <= 1.0
    with pytest.raises(ValueError, match="must be > 0"):
        space.encode({"k": [1.0, -2.0, 3.0], "c": 1.0, "r": [0.5, 0.5]})
    with pytest.raises(ValueError, match="strictly inside"):
        space.encode({"k": [1.0, 2.0, 3.0], "c": 1.0, "r": [0.5, 1.0]})
    with pytest.raises(ValueError, match="missing"):
        space.encode({"k": [1.0, 2.0, 3.0]})


def test_tuned_gain_lists():
    assert tuning.gain_space("geo").dim == 12
    assert tuning.gain_space("geo-a").dim == 20
    assert tuning.gain_space("l1geo").dim == 18
    assert tuning.gain_space("indi-a").dim == 16
    with pytest.raises(ValueError, match="cannot tune \\['nope'\\]"):
        tuning.tuned_names("geo", ["kx", "nope"])
    with pytest.raises(ValueError, match="allowed: geo"):
        tuning.check_controller("pid")
    assert tuning.tuned_names("indi-a")[-1] == "lms_rate" and isinstance(tuning.transform("indi-a", "lms_rate"),
                                                                            Logit)
    assert tuning.transform("geo", "kx") == tuning.LOG_BOUNDS


# ---------------------------------------------------------------------- gradients
def test_one_gradient_step_lowers_the_loss():
    prob, z0, stream = _problem(scale=0.5)
    trials = stream(1)
    r = prob.loss_grad(z0, trials)
    assert math.isfinite(r.loss) and bool(torch.isfinite(r.grad).all()) and float(r.grad.norm()) > 0
    z1 = z0 - 0.05 * r.grad / r.grad.norm()
    (l0, l1), _ = prob.losses([z0, z1], trials)
    assert l0 == pytest.approx(r.loss, rel=1e-4)
    assert l1 < l0


def test_gradient_matches_central_difference_float64():
    prob, z0, stream = _problem(batch=2, horizon=0.6, dtype=torch.float64)
    trials = stream(3)
    g = prob.loss_grad(z0, trials).grad
    h = 1e-5
    for i in (0, 4, 8, 11):  # kx_x, kv_y, kR_z, kw_z
        e = torch.zeros_like(z0)
        e[i] = h
        (lp,), _ = prob.losses([z0 + e], trials)
        (lm,), _ = prob.losses([z0 - e], trials)
        fd = (lp - lm) / (2 * h)
        assert g[i].item() == pytest.approx(fd, rel=2e-4, abs=1e-12), i


@pytest.mark.slow
def test_gradients_finite_over_the_longest_default_horizon():
    from diffquad.optim.tune import TuneOptions, build_problem, initial_gains

    opts = TuneOptions(batch=2, heldout_trials=1)  # the default setting, horizon 5 s, wind-free
    base, _ = initial_gains(opts)
    prob, stream = build_problem(opts, base)
    z0 = prob.space.encode({n: getattr(base, n) for n in tuning.tuned_names("geo")})
    trials = stream(1)
    assert trials.duration == opts.horizon == 5.0
    r = prob.loss_grad(z0, trials)
    assert math.isfinite(r.loss) and bool(torch.isfinite(r.grad).all()) and float(r.grad.abs().max()) > 0


def test_gradient_decay_and_window_shape_the_gradient():
    full, z0, stream = _problem(batch=2, horizon=0.8)
    trials = stream(2)
    g_full = full.loss_grad(z0, trials).grad
    dec, _, _ = _problem(batch=2, horizon=0.8, grad=GradConfig(decay=0.5))
    win, _, _ = _problem(batch=2, horizon=0.8, grad=GradConfig(window=0.1))
    g_dec, g_win = dec.loss_grad(z0, trials).grad, win.loss_grad(z0, trials).grad
    for g in (g_dec, g_win):
        assert bool(torch.isfinite(g).all()) and not torch.allclose(g, g_full)
    assert float(g_dec.norm()) < float(g_full.norm())
    with pytest.raises(ValueError, match="decay"):
        GradConfig(decay=1.5)


def test_loss_weights_add_heading_and_effort_terms():
    base, z0, stream = _problem(batch=2, horizon=0.5)
    weighted, _, _ = _problem(batch=2, horizon=0.5, loss=LossConfig(heading_weight=10.0, effort_weight=10.0))
    trials = stream(1)
    (l0,), _ = base.losses([z0], trials)
    (l1,), _ = weighted.losses([z0], trials)
    assert l1 > l0
    with pytest.raises(ValueError, match="heading_weight"):
        LossConfig(heading_weight=-1.0)


# ---------------------------------------------------------------------- methods and budget
@pytest.mark.parametrize("method", ["adam", "cmaes", "random"])
def test_methods_charge_the_budget_and_keep_the_best_heldout(method):
    prob, z0, _ = _problem(batch=2, horizon=0.3, scale=0.5, trajectory="circle")
    cfg = SearchConfig(method=method, iterations=2, eval_every=1, popsize=3, seed=1)
    res = search(prob, z0, cfg)
    rows = res.history
    assert [r["iteration"] for r in rows] == [0, 1, 2]
    per_iter = rows[1]["env_seconds"]
    if method == "adam":
        assert per_iter > 2 * 0.3  # forward plus the measured backward cost
    else:
        assert per_iter == pytest.approx((3 if method == "cmaes" else 4) * 2 * 0.3)
    assert res.best.loss == min(r["heldout_loss"] for r in rows)
    assert res.best.loss <= res.start.loss


def test_budget_stops_the_search():
    prob, z0, _ = _problem(batch=2, horizon=0.3, trajectory="circle")
    res = search(prob, z0, SearchConfig(method="random", iterations=50, budget=1.0, popsize=2, eval_every=10))
    assert res.stopped == "budget" and len(res.history) == 2 and "heldout_loss" in res.history[-1]
    with pytest.raises(ValueError, match="unknown method"):
        SearchConfig(method="sgd")


def test_trial_streams_are_disjoint_and_reproducible():
    s = TrialStream("no", "random", 2, 0, 1.0, 2, 1.0)
    a, b = s(1), s(2)
    assert a.seed != b.seed != s.heldout().seed
    again = TrialStream("no", "random", 2, 0, 1.0, 2, 1.0)(1)
    assert torch.equal(again.trajectory(torch.tensor(0.3)).pos, a.trajectory(torch.tensor(0.3)).pos)
    assert isinstance(make_trials(experiment="no", num_trials=1, seed=a.seed, duration=1.0).seed, int)
