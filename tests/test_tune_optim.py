"""diffquad.optim (gains, tune): parameter transforms, gradients of the rollout loss (one step lowers the
loss, agreement with a central finite difference in float64, finite over the longest default horizon), the
gradient shaping, and every method under the budget. Tiny batches and short horizons."""

from __future__ import annotations

import math

import pytest
import torch

from classical.geo import GeoGains
from diffquad.evaluation.harness import make_trials, resolve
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
    base_run = resolve("clean", experiment=experiment, trajectory=trajectory, seed=0, num_trials=batch,
                       duration=horizon, dtype=dtype)
    stream = TrialStream(base_run, batch, horizon)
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
    assert tuning.gain_space("l1geo").dim == 25  # geo's 12, as_v, as_w and the bandwidths (1 + 3 + 3)
    bw = tuning.transform("l1geo", "w_moment1")
    assert isinstance(bw, Log) and (bw.lo, bw.hi) == (1.0, (50.0, 50.0, 500.0))  # roll, pitch; yaw
    assert (tuning.transform("l1geo", "w_thrust").lo, tuning.transform("l1geo", "w_thrust").hi) == (1.0, 50.0)
    # the paper set's 500 rad/s lies outside the roll/pitch box: the search starts from its edge (yaw: 500)
    space = tuning.gain_space("l1geo")
    paper = tuning.parse_gains("l1geo", tuning.check_controller("l1geo").gain_set("paper"))
    z0 = space.encode({n: getattr(paper, n) for n in space.names})
    assert space.to_lists(z0)["w_moment2"] == pytest.approx([50.0, 50.0, 500.0])
    assert space.to_lists(z0)["w_thrust"] == pytest.approx(50.0)
    low = space.to_lists(space.project(z0 - 100.0))
    assert low["w_moment1"] == pytest.approx([1.0] * 3)
    assert [r["hi"] for r in space.describe() if r["name"] == "w_moment1"] == [[50.0, 50.0, 500.0]]
    with pytest.raises(ValueError, match="0 ≤ lo < hi"):
        Log(1.0, (50.0, 0.5))
    with pytest.raises(ValueError, match="3 upper bounds got 2"):
        Log(1.0, (5.0, 5.0, 5.0)).project(torch.zeros(2))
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

    opts = TuneOptions.create("geo", batch=2, heldout_trials=1, compile=False)  # default setting, 5 s, wind-free
    base, _ = initial_gains(opts)
    prob, stream = build_problem(opts, base)
    z0 = prob.space.encode({n: getattr(base, n) for n in tuning.tuned_names("geo")})
    trials = stream(1)
    assert trials.duration == opts.horizon == 5.0
    r = prob.loss_grad(z0, trials)
    assert math.isfinite(r.loss) and bool(torch.isfinite(r.grad).all()) and float(r.grad.abs().max()) > 0


def test_gradient_decay_and_window_shape_the_gradient():
    """Decay γ multiplies a loss term's sensitivity by γ per simulator step its path crosses, and every
    gain-dependent term crosses at least one: over n periods g(γ) = Σ_{j=1..n} c_j γ^j, a polynomial with no
    constant term, so g at n values of γ predicts g at another (n = 2, 3). A window as long as the flight is
    the full gradient; a window of one period detaches every recorded sample (each starts a window): zero."""
    def grad(periods, **shaping):
        prob, z0, stream = _problem(batch=2, horizon=0.01 * periods, dtype=torch.float64, grad=GradConfig(**shaping))
        return prob.loss_grad(z0, stream(2)).grad

    for n in (2, 3):
        gams = [2.0 ** -j for j in range(n + 1)]  # 1, ½, (¼), and the one predicted
        g = {gam: grad(n, decay=gam) for gam in gams}
        V = torch.tensor([[gam ** (j + 1) for j in range(n)] for gam in gams[:n]], dtype=torch.float64)
        c = torch.linalg.solve(V, torch.stack([g[gam] for gam in gams[:n]]))
        predicted = sum(c[j] * gams[n] ** (j + 1) for j in range(n))
        scale = float(g[1.0].abs().max())
        assert scale > 1e-6
        torch.testing.assert_close(g[gams[n]], predicted, rtol=1e-6, atol=1e-8 * scale)
    assert float((g[0.5] - 0.5 * g[1.0]).abs().max()) > 0.1 * scale  # over 3 periods γ², γ³ weigh in
    full = grad(3)
    assert torch.equal(grad(3, window=1.0), full)
    assert torch.equal(grad(3, window=0.01), torch.zeros_like(full))
    with pytest.raises(ValueError, match="decay"):
        GradConfig(decay=1.5)


def test_loss_weights_add_heading_and_effort_terms():
    """The weighted loss against the module docstring's formula typed in with numpy on the flight's own
    recording: mean_k min(‖e‖², 25) + w_h mean_k wrap(ψ − ψ_d)² + w_u mean_k mean_i ((u − ω_hover)/ω_max)²,
    with large_quad's ω_hover = √(m g / 4 k_t) = 490.7 rad/s and ω_max = 1000 rad/s."""
    import numpy as np

    from diffquad.optim.rollout import fly_flight as rollout

    base, z0, stream = _problem(batch=2, horizon=0.5)
    weighted, _, _ = _problem(batch=2, horizon=0.5,
                              loss=LossConfig(heading_weight=10.0, effort_weight=10.0))
    trials = stream(1)
    (l0,), _ = base.losses([z0], trials)
    (l1,), _ = weighted.losses([z0], trials)
    with torch.no_grad():
        rec = rollout(base.build(base.values(z0), trials))
    e2 = ((rec.pos - rec.pos_des) ** 2).sum(-1).double().numpy()
    d = (rec.yaw - rec.yaw_des).double().numpy()
    u = rec.command.double().numpy()
    w_hover = math.sqrt(0.75 * 9.81 / (4 * 7.64e-6))
    pos = np.minimum(e2, 25.0).mean(0)
    heading = (np.arctan2(np.sin(d), np.cos(d)) ** 2).mean(0)
    effort = (((u - w_hover) / 1000.0) ** 2).mean(-1).mean(0)
    assert float(heading.max()) > 1e-6 and float(effort.max()) > 1e-6
    assert l0 == pytest.approx(float(pos.mean()), rel=1e-5)
    assert l1 == pytest.approx(float((pos + 10.0 * heading + 10.0 * effort).mean()), rel=1e-5)
    with pytest.raises(ValueError, match="heading_weight"):
        LossConfig(heading_weight=-1.0)


# ---------------------------------------------------------------------- methods and budget
def _heldout_loss_by_hand(prob, z) -> float:
    """Held-out loss of z from a fresh rollout, the loss formula typed in (e_max 5 m, no extra terms)."""
    from diffquad.optim.rollout import fly_flight as rollout

    with torch.no_grad():
        rec = rollout(prob.build(prob.values(z), prob.heldout))
    e2 = ((rec.pos - rec.pos_des) ** 2).sum(-1).double()
    return float(e2.clamp(max=25.0).mean(0).mean())


@pytest.mark.parametrize("method", ["adam", "cmaes", "random"])
def test_methods_charge_the_budget_and_keep_the_best_heldout(method):
    """Charged env-seconds per iteration by the docs' rule (candidates × B × H; Adam B·H·(1 + backward
    factor)), the start and the kept best scored again by hand on a fresh rollout of the held-out trials, and
    from gains at half the tuned values (a held-out loss well above the tuned gains') every method improves."""
    prob, z0, _ = _problem(batch=2, horizon=0.3, scale=0.5, trajectory="circle")
    cfg = SearchConfig(method=method, iterations=2, eval_every=1, popsize=3, seed=1)
    res = search(prob, z0, cfg)
    rows = res.history
    assert [r["iteration"] for r in rows] == [0, 1, 2]
    per_iter = rows[1]["env_seconds"]
    if method == "adam":
        assert per_iter == pytest.approx(2 * 0.3 * (1 + rows[1]["backward_factor"]), rel=1e-9)
        assert rows[1]["backward_factor"] > 0.2
    else:
        assert per_iter == pytest.approx((3 if method == "cmaes" else 4) * 2 * 0.3)
    second = 2 * 0.3 * (1 + rows[2]["backward_factor"]) if method == "adam" else per_iter
    assert res.env_seconds == pytest.approx(per_iter + second, rel=1e-9)  # cumulative
    assert res.start.loss == pytest.approx(_heldout_loss_by_hand(prob, z0), rel=1e-5)
    assert res.best.loss == pytest.approx(_heldout_loss_by_hand(prob, res.best_z), rel=1e-5)
    assert res.best.loss < 0.95 * res.start.loss, (res.best.loss, res.start.loss)


def test_budget_stops_the_search():
    prob, z0, _ = _problem(batch=2, horizon=0.3, trajectory="circle")
    res = search(prob, z0, SearchConfig(method="random", iterations=50, budget=1.0, popsize=2, eval_every=10))
    assert res.stopped == "budget" and len(res.history) == 2 and "heldout_loss" in res.history[-1]
    with pytest.raises(ValueError, match="unknown method"):
        SearchConfig(method="sgd")


def test_trial_streams_are_disjoint_and_reproducible():
    s = TrialStream(resolve("clean", seed=0, num_trials=2, duration=1.0), 2, 1.0)
    a, b = s(1), s(2)
    assert a.seed != b.seed != s.heldout().seed
    again = TrialStream(resolve("clean", seed=0, num_trials=2, duration=1.0), 2, 1.0)(1)
    assert torch.equal(again.trajectory(torch.tensor(0.3)).pos, a.trajectory(torch.tensor(0.3)).pos)
    assert isinstance(make_trials(setting="clean", experiment="no", num_trials=1, seed=a.seed, duration=1.0).seed, int)
