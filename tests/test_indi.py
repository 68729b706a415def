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
from diffquad.control.controller import ROTOR_SPEEDS
from diffquad.control.sensors import SensorNoise, observe
from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.core.rotation import quat_rotate_inverse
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
    """A goal 50 m above drives every rotor to 0.999 of the reference's top thrust (the thrust priority's cap);
    a commanded fall at 9 m/s² (0.8 m/s² of specific thrust, below the floor) gives the thrust floor,
    `min_thrust_ratio` (0.05) of the top thrust: ω = ω_max √0.999 and ω_max √0.05 for large_quad's
    ω_max = 1000 rad/s, ω_min = 0 (hand values from the limits, not the code). A goal 50 m below asks for a flip:
    the roll/pitch pattern is scaled into the box, rotors at both ends of [10⁻³ ω_max, ω_max]."""
    ref = QuadParams.large_quad(batch=3)
    assert ref.omega_max.tolist() == [1000.0] * 3 and ref.omega_min.tolist() == [0.0] * 3
    sim = QuadSim(ref, dt=0.01)
    c = INDIAdaptiveController()
    c.reset(ref)
    goal = make_trajectory("hover", 3)(sim.t)
    goal.pos = torch.tensor([[0.0, 0.0, 50.0], [0.0, 0.0, 0.0], [0.0, 0.0, -50.0]])
    goal.acc = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, -9.0], [0.0, 0.0, 0.0]])
    w = c(observe(sim), goal).rotor_speeds
    assert torch.allclose(w[0], torch.full((4,), 1000.0 * math.sqrt(0.999)), rtol=1e-5)
    assert torch.allclose(w[1], torch.full((4,), 1000.0 * math.sqrt(0.05)), rtol=1e-5)
    assert w[2].max().item() == pytest.approx(1000.0, rel=1e-5) and w[2].min().item() == pytest.approx(1.0, rel=1e-3)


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
    """d loss / d gains of a 1 s float64 circle flight (rotor 1 at 80 %, so the adaptation is active) against
    central finite differences along one direction per gain vector."""
    B = 2
    ref = QuadParams.large_quad(batch=B, dtype=torch.float64)
    eff = torch.ones(B, 4, dtype=torch.float64)
    eff[1, 0] = 0.8
    traj = make_trajectory("circle", B, dtype=torch.float64)

    def loss_of(gains):
        c = INDIAdaptiveController(gains, dtype=torch.float64)
        rec = fly(QuadSim(ref.replace(motor_eff=eff), dt=0.01), c, traj, ref, 1.0)
        assert rec.pos.dtype == torch.float64 and c.G.dtype == torch.float64
        return (rec.pos - rec.pos_des).pow(2).sum()

    base = {"kx": [25.0, 25.0, 25.0], "kv": [9.0, 9.0, 9.0], "kR": [300.0, 300.0, 100.0], "kw": [30.0, 30.0, 18.0]}
    gains = INDIAdaptiveGains(**{k: torch.tensor(v, dtype=torch.float64) for k, v in base.items()}).requires_grad_()
    loss_of(gains).backward()
    dirs = {"kx": [1.0, -0.5, 2.0], "kv": [0.3, 1.0, -1.0], "kR": [10.0, -5.0, 3.0], "kw": [1.0, 2.0, -1.0]}
    for name, d in dirs.items():
        d = torch.tensor(d, dtype=torch.float64)
        analytic = (getattr(gains, name).grad * d).sum().item()
        h = 1e-4
        lp, lm = (loss_of(INDIAdaptiveGains(**{**{k: torch.tensor(v, dtype=torch.float64) for k, v in base.items()},
                                               name: torch.tensor(base[name], dtype=torch.float64) + sgn * h * d}))
                  for sgn in (1.0, -1.0))
        fd = (lp - lm).item() / (2 * h)
        assert analytic == pytest.approx(fd, rel=1e-4, abs=1e-10), name
        assert abs(fd) > 1e-8, name  # the direction moves the loss at all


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


class _Spy:
    """Geo that keeps every observation `fly` hands it."""

    output_level = GeoController.output_level

    def __init__(self):
        self.geo, self.seen = GeoController(), []

    def reset(self, reference, env_ids=None):
        self.geo.reset(reference, env_ids)

    def __call__(self, obs, ref):
        self.seen.append(obs)
        return self.geo(obs, ref)


def test_observation_from_fly_matches_sensors():
    """What `fly` shows the controller at instant k: the recorded true state, the env time k·dt, the rotor
    speeds, and an accelerometer reading equal to Rᵀ(a − g) with a the central difference of the recorded
    velocity (independent of `specific_force`: second-order accurate, ≈ 1e-3 m/s² here); with sensor noise the
    readings scatter around the truth with the requested standard deviations."""
    ref = QuadParams.large_quad(batch=2)
    spy = _Spy()
    rec = fly(QuadSim(ref, dt=0.01), spy, make_trajectory("circle", 2, duration=1.0), ref, 1.0)
    assert len(spy.seen) == 100
    for k in (0, 37, 99):
        o = spy.seen[k]
        assert torch.equal(o.state.pos, rec.pos[k]) and torch.equal(o.state.quat, rec.quat[k])
        assert torch.equal(o.rotor_speeds, rec.rotor[k]) and torch.equal(o.state.omega, rec.omega[k])
        assert torch.allclose(o.t, torch.full((2,), 0.01 * k), atol=1e-6)
    g = torch.tensor([0.0, 0.0, -9.81])
    for k in range(1, 99):
        acc = (rec.vel[k + 1] - rec.vel[k - 1]) / 0.02
        f = quat_rotate_inverse(rec.quat[k], acc - g)
        assert torch.allclose(spy.seen[k].specific_force, f, atol=0.02), k
    noise = SensorNoise(accel=0.5, gyro=0.1, rotor=20.0)
    noisy = _Spy()
    rec = fly(QuadSim(ref, dt=0.01), noisy, make_trajectory("hover", 2), ref, 1.0, sensor_noise=noise,
              sensor_generator=torch.Generator().manual_seed(3))
    ks = range(1, 99)
    acc = [(rec.vel[k + 1] - rec.vel[k - 1]) / 0.02 for k in ks]
    errors = {
        "accel": torch.stack([noisy.seen[k].specific_force - quat_rotate_inverse(rec.quat[k], a - g)
                              for k, a in zip(ks, acc)]),
        "gyro": torch.stack([noisy.seen[k].state.omega - rec.omega[k] for k in ks]),
        "rotor": torch.stack([noisy.seen[k].rotor_speeds - rec.rotor[k] for k in ks]),
    }
    for name, e in errors.items():
        std = getattr(noise, name)
        assert abs(e.std().item() - std) < 0.1 * std and abs(e.mean().item()) < 0.1 * std, name
    assert torch.equal(noisy.seen[5].state.pos, rec.pos[5])  # position is not a sensor: always the truth
