"""indi-a (INDI + adaptive control effectiveness): hover, circle, force rejection, weak motor, resets, grads.

Measured on `large_quad` at 100 Hz, float32 (see the asserts' comments): hover drift < 1e-6 m; circle
(r 2 m, 0.2 Hz) RMSE ≈ 0.2 mm (geo 0.3 mm); 1 N down at hover: steady altitude error ≈ 0 vs geo's −83 mm;
1 N sideways at hover: steady horizontal error ≈ 0 (peak 15 mm while it first tilts) vs geo's 83 mm
(INDI's specific-force feedback cancels any force the accelerometer sees); rotor 1 at 70 % effectiveness: circle RMSE ≈ 0.3 mm vs geo's ≈ 80 mm, and
the estimated effectiveness of rotor 1 falls to ≈ 0.75 within one lap (7 s).
"""

import json
import math

import pytest
import torch

from classical.geo import GeoController
from classical.indi_adaptive import INDIAdaptiveController, INDIAdaptiveGains, nominal_effectiveness
from diffquad.control.controller import ROTOR_SPEEDS, Observation
from diffquad.control.sensors import observe
from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.core.sim import QuadSim
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import make_trajectory

CIRCLE_T = 7.0  # 1.5 s smooth start + one 5 s lap


def rmse(rec):
    return (rec.pos - rec.pos_des).norm(dim=-1).pow(2).mean(0).sqrt()


@pytest.fixture(scope="module")
def hover_flights():
    """Hover 5 s: env 0 undisturbed, env 1 with 1 N down, env 2 with 1 N along +x."""
    B = 3
    ref = QuadParams.large_quad(batch=B)
    force = torch.zeros(B, 3)
    force[1, 2] = -1.0
    force[2, 0] = 1.0
    out = {}
    for name, ctrl in (("geo", GeoController()), ("indi", INDIAdaptiveController())):
        sim = QuadSim(ref, dt=0.01, disturbances=Disturbances(force=force))
        out[name] = fly(sim, ctrl, make_trajectory("hover", B, duration=5.0), ref, 5.0)
    return out


@pytest.fixture(scope="module")
def circle_flights():
    """Circle r = 2 m at 0.2 Hz: env 0 exact model, env 1 with rotor 1 at 70 % effectiveness (true vehicle only)."""
    B = 2
    ref = QuadParams.large_quad(batch=B)
    eff = torch.ones(B, 4)
    eff[1, 0] = 0.7
    true = ref.replace(motor_eff=eff)
    out = {}
    for name, ctrl in (("geo", GeoController()), ("indi", INDIAdaptiveController())):
        sim = QuadSim(true, dt=0.01)
        out[name] = (fly(sim, ctrl, make_trajectory("circle", B, duration=CIRCLE_T), ref, CIRCLE_T), ctrl)
    return out


def test_hover_stays_within_1mm(hover_flights):
    rec = hover_flights["indi"]
    assert rec.command.shape == (500, 3, 4)
    assert rec.pos[:, 0].abs().max().item() < 1e-3
    assert not rec.diverged.any()


def test_downward_force_altitude_error_reduced(hover_flights):
    ss = {k: r.pos[-100:, 1, 2].mean().item() for k, r in hover_flights.items()}
    assert ss["geo"] == pytest.approx(-1.0 / (0.75 * 16.0), rel=0.05)  # geo: F / (m k_x) = 83 mm sag
    assert abs(ss["indi"]) <= 0.2 * abs(ss["geo"])  # ≥ 80 % reduction (measured: ~100 %)
    assert abs(ss["indi"]) < 1e-3


def test_sideways_force_rejected(hover_flights):
    """INDI's accelerometer feedback sees a lateral force as well: the vehicle tilts into it."""
    ss = {k: r.pos[-100:, 2, 0].mean().item() for k, r in hover_flights.items()}
    assert ss["geo"] == pytest.approx(1.0 / (0.75 * 16.0), rel=0.05)
    assert abs(ss["indi"]) < 1e-3 and abs(ss["indi"]) < 0.05 * abs(ss["geo"])
    peak = hover_flights["indi"].pos[:, 2].norm(dim=-1).max().item()
    assert peak < 0.03  # only the transient while the vehicle first tilts (measured ≈ 15 mm)


def test_circle_tracking(circle_flights):
    rec, ctrl = circle_flights["indi"]
    r = rmse(rec)
    assert r[0].item() < 0.1  # requirement; measured ≈ 2e-4 m
    assert r[0].item() < 0.005
    # exact model: the estimate stays at the nominal effectiveness
    assert torch.allclose(ctrl.effectiveness()[0], torch.ones(4), atol=0.02)


def test_weak_motor_beats_geo_and_is_detected(circle_flights):
    rec_i, ctrl = circle_flights["indi"]
    rec_g, _ = circle_flights["geo"]
    r_i, r_g = rmse(rec_i)[1].item(), rmse(rec_g)[1].item()
    assert r_i < r_g and r_i < 0.01 and r_g > 0.03  # measured ≈ 0.3 mm vs ≈ 80 mm
    eff = ctrl.effectiveness()[1]
    assert eff[0].item() < 0.9  # estimate of the weak rotor fell from 1 towards 0.7 (measured ≈ 0.75)
    assert eff[0].item() > 0.6
    assert eff[0].item() < eff[1:].min().item() - 0.05  # and it is singled out


def test_interface_and_registry():
    from diffquad.control.registry import make_controller

    c = make_controller("indi-a")
    assert isinstance(c, INDIAdaptiveController) and c.name == "indi-a" and c.output_level == ROTOR_SPEEDS
    ref = QuadParams.large_quad(batch=2)
    sim = QuadSim(ref, dt=0.01)
    c.reset(ref)
    cmd = c(observe(sim), make_trajectory("hover", 2)(sim.t))
    assert cmd.rotor_speeds.shape == (2, 4) and cmd.thrust is None
    assert torch.allclose(cmd.rotor_speeds, ref.hover_rotor_speeds(), rtol=1e-5)
    G0, _ = nominal_effectiveness(ref)
    assert torch.allclose((G0 * 1).sum(-1)[:, 0], torch.full((2,), 9.81), rtol=1e-5)  # 4 rotors at hover = g
    with pytest.raises(RuntimeError):
        INDIAdaptiveController()(observe(sim), make_trajectory("hover", 2)(sim.t))


def test_saturates_at_reference_limits():
    ref = QuadParams.large_quad(batch=1)
    sim = QuadSim(ref, dt=0.01)
    c = INDIAdaptiveController()
    c.reset(ref)
    traj = make_trajectory("hover", 1)
    far = traj(sim.t)
    far.pos = torch.tensor([[0.0, 0.0, 50.0]])  # far above: thrust saturates
    w = c(observe(sim), far).rotor_speeds
    assert w.max().item() <= 1000.0 + 1e-3 and w.min().item() >= 0.0


def test_reset_subset_only():
    B = 3
    ref = QuadParams.large_quad(batch=B)
    eff = torch.ones(B, 4)
    eff[:, 2] = 0.7
    sim = QuadSim(ref.replace(motor_eff=eff), dt=0.01)
    traj = make_trajectory("circle", B)
    a, b = INDIAdaptiveController(), INDIAdaptiveController()
    a.reset(ref)
    b.reset(ref)
    for _ in range(150):
        obs, r = observe(sim), traj(sim.t)
        wa = a(obs, r).rotor_speeds
        b(obs, r)
        sim.step(wa)
    assert not torch.allclose(a.G, a.G0)
    a.reset(ref, torch.tensor([1]))
    assert torch.equal(a.G[1], a.G0[1]) and torch.equal(a.G[0], b.G[0]) and torch.equal(a.G[2], b.G[2])
    fresh = INDIAdaptiveController()
    fresh.reset(ref)
    obs, r = observe(sim), traj(sim.t)
    wa, wb, wf = a(obs, r).rotor_speeds, b(obs, r).rotor_speeds, fresh(obs, r).rotor_speeds
    assert torch.equal(wa[[0, 2]], wb[[0, 2]])  # untouched envs: unchanged filters / estimates
    assert torch.allclose(wa[1], wf[1], rtol=1e-5, atol=1e-3)  # env 1 behaves like a fresh controller
    assert not torch.allclose(wa[1], wb[1], rtol=1e-4)


def test_float64_and_gradients():
    B = 2
    ref = QuadParams.large_quad(batch=B, dtype=torch.float64)
    gains = INDIAdaptiveGains(kx=torch.tensor([25.0, 25.0, 25.0], dtype=torch.float64)).requires_grad_()
    c = INDIAdaptiveController(gains, dtype=torch.float64)
    sim = QuadSim(ref, dt=0.01)
    traj = make_trajectory("circle", B, dtype=torch.float64)
    rec = fly(sim, c, traj, ref, 2.0)
    assert rec.pos.dtype == torch.float64 and c.G.dtype == torch.float64
    loss = (rec.pos - rec.pos_des).pow(2).sum()
    loss.backward()
    for name in ("kx", "kv", "kR", "kw"):
        g = getattr(gains, name).grad
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0, name


def test_gains_json_round_trip_and_validation(tmp_path):
    g = INDIAdaptiveGains(filter_cutoff=15.0, lms_rate=[0.1, 0.1, 0.1, 0.0])
    path = tmp_path / "indi.json"
    g.to_json(path)
    h = INDIAdaptiveGains.from_json(path)
    for k, v in g.items():
        assert torch.equal(v, getattr(h, k)), k
    assert json.loads(path.read_text())["type"] == "INDIAdaptiveGains"
    c = INDIAdaptiveController(str(path))
    assert c.filter.cutoff_hz == 15.0 and c.filter.dt == 0.01
    for bad in ({"eff_min": 0.5}, {"eff_max": 1.6}, {"lms_rate": 2.0}, {"filter_cutoff": 0.0},
                {"filter_cutoff": [10.0, 20.0]}, {"kx": -1.0}):
        with pytest.raises(ValueError):
            INDIAdaptiveGains(**bad)
    with pytest.raises(ValueError):
        INDIAdaptiveController(INDIAdaptiveGains(filter_cutoff=60.0))  # above Nyquist at 100 Hz
    assert math.isclose(float(INDIAdaptiveGains().filter_cutoff), 20.0)


def test_observation_from_fly_matches_sensors():
    """`fly` builds the same observation as `diffquad.control.sensors.observe` without noise."""
    ref = QuadParams.large_quad(batch=1)
    sim = QuadSim(ref, dt=0.01)
    sim.step(sim.state.rotor * 1.01)
    o = observe(sim)
    manual = Observation(sim.state, sim.specific_force(), sim.state.rotor, sim.t)
    assert torch.equal(o.specific_force, manual.specific_force) and torch.equal(o.rotor_speeds, manual.rotor_speeds)
