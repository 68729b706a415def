"""Differential flatness helper: hover, finite-difference consistency on a circle with yaw motion, gradients."""

import math

import pytest
import torch

from diffquad.control.flatness import flat_outputs, flat_ref, thrust_vector_attitude
from diffquad.core.constants import GRAVITY
from diffquad.core.rotation import rotmat_to_quat, vee, yaw_from_quat

F64 = torch.float64


class _Ref:
    """Circle of radius 2 m at 0.2 Hz (plus a vertical wiggle) with a sinusoidal heading, exact derivatives."""

    def __init__(self, t):
        r, w = 2.0, 2 * math.pi * 0.2
        c, s = torch.cos(w * t), torch.sin(w * t)
        cz, sz = torch.cos(2 * w * t), torch.sin(2 * w * t)
        z = torch.zeros_like(t)
        a = 0.3  # vertical amplitude, frequency 2w
        self.pos = torch.stack((r * c, r * s, a * sz), -1)
        self.vel = torch.stack((-r * w * s, r * w * c, 2 * w * a * cz), -1)
        self.acc = torch.stack((-r * w**2 * c, -r * w**2 * s, -(2 * w) ** 2 * a * sz), -1)
        self.jerk = torch.stack((r * w**3 * s, -r * w**3 * c, -(2 * w) ** 3 * a * cz), -1)
        self.snap = torch.stack((r * w**4 * c, r * w**4 * s, (2 * w) ** 4 * a * sz), -1)
        wy = 1.3
        self.yaw = 0.8 * torch.sin(wy * t) + 0.3 + z
        self.yaw_rate = 0.8 * wy * torch.cos(wy * t)
        self.yaw_acc = -0.8 * wy**2 * torch.sin(wy * t)


def test_hover_is_identity():
    z3 = torch.zeros(4, 3)
    z1 = torch.zeros(4)
    out = flat_outputs(z3, z3, z3, z1, z1, z1)
    assert torch.allclose(out.R, torch.eye(3).expand(4, 3, 3), atol=1e-7)
    assert torch.allclose(out.omega, z3, atol=1e-7)
    assert torch.allclose(out.omega_dot, z3, atol=1e-7)
    assert torch.allclose(out.thrust, torch.full((4,), GRAVITY))
    m = torch.full((4,), 0.75)
    assert torch.allclose(flat_outputs(z3, z3, z3, z1, z1, z1, mass=m).thrust, m * GRAVITY)
    # a heading only rotates about z; a yaw rate appears as Ω_z
    yaw = torch.full((4,), 0.7)
    out = flat_outputs(z3, z3, z3, yaw, torch.full((4,), 0.5), z1)
    assert torch.allclose(out.R[:, 2], torch.tensor([0.0, 0.0, 1.0]).expand(4, 3), atol=1e-7)
    assert torch.allclose(out.omega, torch.tensor([0.0, 0.0, 0.5]).expand(4, 3), atol=1e-6)


def test_frame_properties():
    t = torch.linspace(0.0, 5.0, 11, dtype=F64)
    ref = _Ref(t)
    out = flat_ref(ref)
    eye = torch.eye(3, dtype=F64)
    assert torch.allclose(out.R.transpose(-1, -2) @ out.R, eye.expand_as(out.R), atol=1e-12)
    assert torch.allclose(torch.linalg.det(out.R), torch.ones_like(t), atol=1e-12)
    t_vec = ref.acc + torch.tensor([0.0, 0.0, GRAVITY], dtype=F64)
    assert torch.allclose(out.R[..., :, 2], t_vec / t_vec.norm(dim=-1, keepdim=True), atol=1e-12)
    assert torch.allclose(out.thrust, t_vec.norm(dim=-1), atol=1e-12)
    # ZYX yaw of R_des is exactly the reference heading
    yaw = yaw_from_quat(rotmat_to_quat(out.R))
    assert torch.allclose(torch.remainder(yaw - ref.yaw + math.pi, 2 * math.pi) - math.pi, torch.zeros_like(t),
                          atol=1e-9)


@pytest.mark.parametrize("t0", [0.3, 1.1, 2.6, 4.2])
def test_rates_match_finite_differences(t0):
    h = 1e-5
    t = torch.full((3,), t0, dtype=F64) + torch.tensor([0.0, 0.37, 0.81], dtype=F64)
    a, ap, am = flat_ref(_Ref(t)), flat_ref(_Ref(t + h)), flat_ref(_Ref(t - h))
    R_dot = (ap.R - am.R) / (2 * h)
    omega_fd = vee(a.R.transpose(-1, -2) @ R_dot)
    omega_dot_fd = (ap.omega - am.omega) / (2 * h)
    assert a.omega.abs().max() > 0.2 and a.omega_dot.abs().max() > 0.2  # a non-trivial test point
    assert torch.allclose(a.omega, omega_fd, atol=1e-8)
    assert torch.allclose(a.omega_dot, omega_dot_fd, atol=1e-7)
    assert torch.allclose(a.thrust_dot, (ap.thrust - am.thrust) / (2 * h), atol=1e-7)
    assert torch.allclose(a.thrust_ddot, (ap.thrust_dot - am.thrust_dot) / (2 * h), atol=1e-6)


def test_extra_force_and_mass():
    ref = _Ref(torch.tensor([1.0, 2.0], dtype=F64))
    m = torch.tensor([0.75, 1.5], dtype=F64)
    f = torch.tensor([[0.5, -0.2, 1.0], [0.0, 0.3, -0.4]], dtype=F64)
    out = flat_ref(ref, mass=m, extra_force=f)
    t_vec = m[:, None] * (ref.acc + torch.tensor([0.0, 0.0, GRAVITY], dtype=F64)) + f
    assert torch.allclose(out.thrust, t_vec.norm(dim=-1))
    assert torch.allclose(out.R[..., :, 2], t_vec / t_vec.norm(dim=-1, keepdim=True))


def test_differentiable():
    g = torch.Generator().manual_seed(0)
    t = torch.randn(2, 3, generator=g, dtype=F64) + torch.tensor([0.0, 0.0, 9.0], dtype=F64)
    td, tdd = torch.randn(2, 3, generator=g, dtype=F64), torch.randn(2, 3, generator=g, dtype=F64)
    y, yd, ydd = (torch.randn(2, generator=g, dtype=F64) for _ in range(3))
    inputs = tuple(x.requires_grad_() for x in (t, td, tdd, y, yd, ydd))

    def f(*xs):
        out = thrust_vector_attitude(*xs)
        return out.R, out.omega, out.omega_dot, out.thrust

    assert torch.autograd.gradcheck(f, inputs)
