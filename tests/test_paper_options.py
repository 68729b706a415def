"""Controller options of the `paper` setting: Lee's projected heading, Lee's feedback derivatives, and their
validation (the options of l1geo / l1mpc / indi-a / mpc are exercised by the settings runs)."""

import pytest
import torch

from classical.geo import GeoController, projection_heading
from classical.geo_adaptive import GeoAdaptiveController
from classical.indi_adaptive import INDIAdaptiveController
from diffquad import QuadParams, QuadState
from diffquad.control.controller import Observation
from diffquad.trajectories import FlatRef

F64 = torch.float64


def test_projection_heading_is_lee_b1_with_exact_derivatives():
    t = torch.linspace(0, 2, 2001, dtype=F64)
    h = float(t[1] - t[0])
    F = torch.stack((1.5 * torch.sin(1.3 * t) + 0.3, -2 * torch.cos(0.7 * t) + 0.5 * t, 9.81 + torch.sin(2 * t)), -1)
    Fd = torch.stack((1.95 * torch.cos(1.3 * t), 1.4 * torch.sin(0.7 * t) + 0.5, 2 * torch.cos(2 * t)), -1)
    Fdd = torch.stack((-2.535 * torch.sin(1.3 * t), 0.98 * torch.cos(0.7 * t), -4 * torch.sin(2 * t)), -1)
    psi, psid, psidd = 0.4 * torch.sin(t) + 0.2, 0.4 * torch.cos(t), -0.4 * torch.sin(t)
    y, yd, ydd = projection_heading(F, Fd, Fdd, psi, psid, psidd)
    z = F / F.norm(dim=-1, keepdim=True)
    xc = torch.stack((torch.cos(psi), torch.sin(psi), 0 * psi), -1)
    b1 = xc - (xc * z).sum(-1, keepdim=True) * z  # Lee: the heading projected on the plane ⊥ b3
    torch.testing.assert_close(y, torch.atan2(b1[:, 1], b1[:, 0]), atol=1e-12, rtol=0)
    d = lambda x: (x[2:] - x[:-2]) / (2 * h)  # noqa: E731
    torch.testing.assert_close(d(y), yd[1:-1], atol=1e-6, rtol=0)
    torch.testing.assert_close(d(yd), ydd[1:-1], atol=1e-6, rtol=0)


def _obs_ref(p, pos_err=0.0):
    s = QuadState.hover(p)
    s = QuadState(pos=s.pos + pos_err, vel=s.vel, quat=s.quat, omega=s.omega, rotor=s.rotor)
    z3 = torch.zeros(1, 3, dtype=F64)
    # hover with zero jerk (Ω = 0 is then the exact-tracking rate) and a nonzero snap
    ref = FlatRef(z3, z3, z3, z3, torch.tensor([[1.0, 0.5, -0.4]], dtype=F64),
                  torch.zeros(1, dtype=F64), torch.zeros(1, dtype=F64), torch.zeros(1, dtype=F64))
    obs = Observation(state=s, specific_force=torch.tensor([[0.0, 0.0, 9.81]], dtype=F64), rotor_speeds=s.rotor,
                      t=torch.zeros(1, dtype=F64))
    return obs, ref


def test_feedback_derivatives_equal_feedforward_at_zero_error_only():
    p = QuadParams.preset("aqb_quad", dtype=F64)
    ff, fb = GeoController(dtype=F64), GeoController(dtype=F64, feedback_derivatives=True)
    for c in (ff, fb):
        c.reset(p)
    obs, ref = _obs_ref(p)
    a, b = ff.outer_loop(obs, ref), fb.outer_loop(obs, ref)
    torch.testing.assert_close(a.omega_des, b.omega_des)
    torch.testing.assert_close(a.omega_dot_des, b.omega_dot_des)
    obs, ref = _obs_ref(p, pos_err=0.3)
    a, b = ff.outer_loop(obs, ref), fb.outer_loop(obs, ref)
    torch.testing.assert_close(a.thrust, b.thrust)  # the same F_des, other rates
    assert float((a.omega_dot_des - b.omega_dot_des).abs().max()) > 1e-3


def test_bad_options_raise():
    with pytest.raises(ValueError, match="heading must be one of"):
        GeoController(heading="bogus")
    with pytest.raises(ValueError, match="outer_loop must be one of"):
        INDIAdaptiveController(outer_loop="bogus")
    with pytest.raises(ValueError, match="filtered must be one of"):
        INDIAdaptiveController(filtered="bogus")
    c = GeoAdaptiveController(force_along_thrust=True, heading="projection", feedback_derivatives=True)
    assert c.force_along_thrust and c.heading == "projection" and c.feedback_derivatives
