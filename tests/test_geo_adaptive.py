"""`geo-a` (Goodarzi, Lee, Lee 2015): hover/step/circle, constant-force rejection (sign of the adaptation law),
projection bounds and per-env reset."""

import pytest
import torch
from flights import DT, GEO_OFFSET, assert_nominal_flights, circle_rmse, scenario_flight, steady

from classical.geo_adaptive import GeoAdaptiveController, GeoAdaptiveGains
from diffquad import Disturbances, QuadParams, QuadSim
from diffquad.control.controller import Observation
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import make_trajectory


@pytest.fixture(scope="module")
def flight():
    ctrl = GeoAdaptiveController()
    return ctrl, scenario_flight(ctrl)


def test_scenarios(flight):
    _, rec = flight
    assert_nominal_flights(rec)


def test_constant_force_is_rejected(flight):
    ctrl, rec = flight
    # ≥ 80 % smaller than geo's offset, vertical and sideways (measured: < 1 mm after 6 s)
    assert abs(steady(rec, 1, 2)) <= 0.2 * GEO_OFFSET
    assert abs(steady(rec, 2, 0)) <= 0.2 * GEO_OFFSET
    # the estimate converges to the true force (sign check of the adaptation law)
    assert torch.allclose(ctrl.delta_x[1], torch.tensor([0.0, 0.0, -1.0]), atol=0.05)
    assert torch.allclose(ctrl.delta_x[2], torch.tensor([1.0, 0.0, 0.0]), atol=0.05)
    assert float(ctrl.delta_x[0].abs().max()) < 1e-3
    # the weak rotor is compensated too
    assert circle_rmse(rec, 5) < 0.05


def test_projection_bounds():
    B = 2
    p = QuadParams.large_quad(batch=B)
    force = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    sim = QuadSim(p, dt=DT, disturbances=Disturbances(force=force))
    gains = GeoAdaptiveGains(bound_x=torch.tensor([[0.5, 0.5, 0.5], [4.0, 4.0, 4.0]]))
    ctrl = GeoAdaptiveController(gains)
    fly(sim, ctrl, make_trajectory("hover", B, duration=4.0), p, 4.0, record=False)
    assert float(ctrl.delta_x[0, 2]) == pytest.approx(-0.5, abs=1e-6)  # clamped at its bound
    assert float(ctrl.delta_x[1, 2]) == pytest.approx(-1.0, abs=0.05)


def test_reset_only_selected_envs():
    B = 3
    p = QuadParams.large_quad(batch=B)
    ctrl = GeoAdaptiveController()
    ctrl.reset(p)
    ref = make_trajectory("hover", B)(torch.zeros(B))
    state = QuadSim(p).state
    state.pos = state.pos + torch.tensor([0.1, -0.2, 0.3])
    obs = Observation(state=state, specific_force=torch.zeros(B, 3), rotor_speeds=state.rotor, t=torch.zeros(B))
    for _ in range(5):
        ctrl(obs, ref)
    before_x, before_R = ctrl.delta_x.clone(), ctrl.delta_R.clone()
    assert float(before_x.abs().min()) > 0
    ctrl.reset(p, env_ids=torch.tensor([1]))
    assert torch.equal(ctrl.delta_x[1], torch.zeros(3)) and torch.equal(ctrl.delta_R[1], torch.zeros(3))
    assert torch.equal(ctrl.delta_x[[0, 2]], before_x[[0, 2]])
    assert torch.equal(ctrl.delta_R[[0, 2]], before_R[[0, 2]])
    ctrl.reset(p, env_ids=torch.tensor([True, False, False]))
    assert torch.equal(ctrl.delta_x[0], torch.zeros(3)) and torch.equal(ctrl.delta_x[2], before_x[2])
