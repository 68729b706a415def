"""`l1geo` (L1 augmentation of geo, after Wu et al. 2025) and the reusable `L1Augmentation`."""

import pytest
import torch
from flights import DT, GEO_OFFSET, assert_nominal_flights, circle_rmse, scenario_flight, steady

from classical.geo import GeoController
from classical.l1geo import L1Augmentation, L1Config, L1GeoController
from diffquad import Disturbances, QuadParams, QuadSim
from diffquad.control.controller import Observation
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import make_trajectory


@pytest.fixture(scope="module")
def flight():
    ctrl = L1GeoController()
    return ctrl, scenario_flight(ctrl)


def test_scenarios(flight):
    _, rec = flight
    assert_nominal_flights(rec)


def test_matched_force_cancelled_unmatched_not(flight):
    ctrl, rec = flight
    # vertical force: along body z, matched → ≥ 80 % reduction (measured ≈ 97.5 %: the piecewise-constant law
    # settles at T_s Φ⁻¹ e^{A_s T_s} σ ≈ 0.975 σ)
    assert abs(steady(rec, 1, 2)) <= 0.2 * GEO_OFFSET
    assert float(ctrl.l1.sigma_f[1]) == pytest.approx(-0.975, abs=0.02)
    # sideways force on a (nearly) level vehicle: unmatched → left to geo's position loop, same offset as geo
    # within 5 % (only the sin(tilt) ≈ 14 % component along body z is cancelled)
    assert steady(rec, 2, 0) == pytest.approx(GEO_OFFSET, rel=0.05)
    assert float(ctrl.l1.sigma_um[2].norm()) == pytest.approx(0.975, abs=0.05)


def test_weak_rotor_beats_geo(flight):
    _, rec = flight
    B = 1
    p = QuadParams.large_quad(batch=B)
    sim = QuadSim(p.replace(motor_eff=torch.tensor([[0.7, 1.0, 1.0, 1.0]])), dt=DT)
    geo = fly(sim, GeoController(), make_trajectory("circle", B, duration=5.0), p, 5.0)
    geo_rmse = circle_rmse(geo, 0)
    l1_rmse = circle_rmse(rec, 5)
    assert l1_rmse < 0.5 * geo_rmse  # measured ≈ 0.005 m vs 0.076 m
    assert l1_rmse < 0.02


def test_augmentation_reuse_and_reset():
    """The component on its own: estimates a constant matched uncertainty from a baseline that ignores it, and
    resets only the selected envs."""
    B = 3
    p = QuadParams.large_quad(batch=B)
    force = torch.tensor([[0.0, 0.0, -1.5], [0.0, 0.0, 0.0], [0.0, 0.0, 0.8]])
    torque = torch.tensor([[0.0, 0.0, 0.0], [0.02, -0.01, 0.005], [0.0, 0.0, 0.0]])
    sim = QuadSim(p, dt=DT, disturbances=Disturbances(force=force, torque=torque))
    geo = GeoController()
    geo.reset(p)
    aug = L1Augmentation(L1Config(), dt=DT)
    aug.reset(p)
    from diffquad.control.allocation import Allocator

    alloc = Allocator(p)
    ref_traj = make_trajectory("hover", B)
    for _ in range(300):
        obs = Observation(state=sim.state, specific_force=sim.specific_force(), rotor_speeds=sim.state.rotor,
                          t=sim.t)
        base = geo(obs, ref_traj(sim.t))
        df, dM = aug.update(obs, base.thrust, base.moments)
        assert df.shape == (B,) and dM.shape == (B, 3)
        sim.step(alloc(base.thrust + df, base.moments + dM))
    assert torch.allclose(aug.sigma_f, force[:, 2], atol=0.05)
    assert torch.allclose(aug.sigma_M, torque, atol=2e-3)
    assert torch.allclose(-aug.thrust_correction, force[:, 2], atol=0.05)
    before = aug.sigma_f.clone()
    aug.reset(p, env_ids=torch.tensor([0]))
    assert float(aug.sigma_f[0]) == 0.0 and float(aug.thrust_correction[0]) == 0.0
    assert torch.equal(aug.sigma_f[1:], before[1:])
    assert bool(aug.fresh[0]) and not bool(aug.fresh[1:].any())


def test_float64_and_controller_reset_envs():
    B = 2
    p = QuadParams.large_quad(batch=B, dtype=torch.float64)
    sim = QuadSim(p, dt=DT, disturbances=Disturbances(force=torch.tensor([[0.0, 0.0, -1.0]] * 2,
                                                                          dtype=torch.float64)))
    ctrl = L1GeoController(dtype=torch.float64)
    fly(sim, ctrl, make_trajectory("hover", B, dtype=torch.float64), p, 1.0, record=False)
    assert ctrl.l1.sigma_f.dtype == torch.float64
    assert float(ctrl.l1.sigma_f[1]) < -0.9
    ctrl.reset(p, env_ids=[1])
    assert float(ctrl.l1.sigma_f[1]) == 0.0 and float(ctrl.l1.sigma_f[0]) < -0.9


def test_measured_rotor_wrench_keeps_l1_stable_with_slow_motors():
    """Crazyflie (τ_m = 72 ms): the predictor driven by the commanded wrench mistakes the motor lag for an
    uncertainty and loses the circle; driven by the measured rotor speeds' wrench it tracks it."""
    from diffquad import QuadParams, QuadSim
    from diffquad.evaluation.closed_loop import fly
    from diffquad.trajectories import make_trajectory

    p = QuadParams.crazyflie(batch=2)
    circle = make_trajectory("circle", 2, duration=5.0)
    rmse = {}
    for measured in (True, False):
        rec = fly(QuadSim(p), L1GeoController(measured_input=measured), circle, p, 5.0)
        rmse[measured] = float(circle_rmse(rec, 0)) if not rec.diverged[0] else float("inf")
    assert rmse[True] < 0.06
    assert rmse[False] > 3 * rmse[True]
