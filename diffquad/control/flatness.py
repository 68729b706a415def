"""Differential flatness of the quadrotor: flat outputs → attitude, collective thrust, body rates and their rates.

Given a desired *thrust vector* t (world, z up; the force the rotors must produce, in N, or per unit mass in
m/s²) and its first two time derivatives ṫ, ẗ, plus the heading ψ, ψ̇, ψ̈, the attitude is

    z_b = t / ‖t‖,    y_c = (−sin ψ, cos ψ, 0),    x_b = (y_c × z_b) / ‖y_c × z_b‖,    y_b = z_b × x_b,

(Faessler, Franchi, Scaramuzza, RA-L 2018, "Differential flatness of quadrotor dynamics subject to rotor drag
...": x_b is orthogonal to y_c, so its horizontal projection is along x_c = (cos ψ, sin ψ, 0) and the ZYX
Euler yaw of R = [x_b y_b z_b] — what `diffquad.core.rotation.yaw_from_quat` returns — is exactly ψ).

Body rates Ω (body axes, Rᵀ Ṙ = [Ω]×) follow from ż_b = R (Ω × e3) = Ω_y x_b − Ω_x y_b and the constraint
x_b · y_c = 0 (Mellinger & Kumar, ICRA 2011, with the Faessler heading constraint):

    ż_b = (ṫ − ṅ z_b) / n,   n = ‖t‖,  ṅ = z_b · ṫ
    Ω_x = −ż_b · y_b,   Ω_y = ż_b · x_b,   Ω_z = (ψ̇ x_b · x_c + Ω_y z_b · y_c) / (y_b · y_c)

and differentiating once more (z̈_b = (ẗ − n̈ z_b − 2 ṅ ż_b)/n, n̈ = ż_b · ṫ + z_b · ẗ):

    Ω̇_x = −z̈_b · y_b + Ω_y Ω_z,   Ω̇_y = z̈_b · x_b − Ω_x Ω_z,
    Ω̇_z (y_b · y_c) = ψ̈ x_b·x_c + ψ̇ (Ω_z y_b − Ω_y z_b)·x_c + Ω̇_y z_b·y_c
                      − Ω_y (Ω_x y_b·y_c + ψ̇ z_b·x_c) − Ω_z (Ω_x z_b·y_c − ψ̇ y_b·x_c).

For the rigid-body model with thrust along body z, t = m (a + g e3) − f_ext, so ṫ = m j, ẗ = m s for a
constant external force (`flat_outputs`). Everything is batched over leading dims, differentiable and free of
host syncs. Singular at free fall (‖t‖ → 0, guarded by `eps`) and when z_b ∥ y_c (90° roll w.r.t. heading).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from diffquad.core.constants import GRAVITY
from diffquad.core.rotation import cross


class FlatAttitude(NamedTuple):
    """Attitude-level quantities of a thrust vector and heading (shapes for a batch [B]).

    R [B,3,3] body → world (columns x_b, y_b, z_b); z_b [B,3] thrust direction; thrust [B] = ‖t‖ (units of t);
    thrust_dot, thrust_ddot [B] its first two time derivatives; omega [B,3] body rates (rad/s, body axes);
    omega_dot [B,3] body angular accelerations (rad/s², body axes).
    """

    R: Tensor
    z_b: Tensor
    thrust: Tensor
    thrust_dot: Tensor
    thrust_ddot: Tensor
    omega: Tensor
    omega_dot: Tensor


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(-1)


def thrust_vector_attitude(
    t: Tensor,
    t_dot: Tensor,
    t_ddot: Tensor,
    yaw: Tensor,
    yaw_rate: Tensor,
    yaw_acc: Tensor,
    eps: float = 1e-6,
) -> FlatAttitude:
    """Attitude, thrust magnitude, body rates and angular accelerations of a thrust vector t [...,3] with
    derivatives t_dot, t_ddot [...,3] and heading yaw, yaw_rate, yaw_acc [...] (see the module docstring)."""
    n = torch.linalg.vector_norm(t, dim=-1).clamp_min(eps)
    z = t / n.unsqueeze(-1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero = torch.zeros_like(yaw)
    x_c = torch.stack((c, s, zero), -1)
    y_c = torch.stack((-s, c, zero), -1)
    xb_raw = cross(y_c, z)
    x = xb_raw / torch.linalg.vector_norm(xb_raw, dim=-1, keepdim=True).clamp_min(eps)
    y = cross(z, x)
    R = torch.stack((x, y, z), -1)

    n_dot = _dot(z, t_dot)
    z_dot = (t_dot - n_dot.unsqueeze(-1) * z) / n.unsqueeze(-1)
    n_ddot = _dot(z_dot, t_dot) + _dot(z, t_ddot)
    z_ddot = (t_ddot - n_ddot.unsqueeze(-1) * z - 2.0 * n_dot.unsqueeze(-1) * z_dot) / n.unsqueeze(-1)

    xb_xc, zb_yc, yb_yc = _dot(x, x_c), _dot(z, y_c), _dot(y, y_c)
    yb_xc, zb_xc = _dot(y, x_c), _dot(z, x_c)
    yb_yc = torch.where(yb_yc.abs() < eps, torch.full_like(yb_yc, eps), yb_yc)
    wx = -_dot(z_dot, y)
    wy = _dot(z_dot, x)
    wz = (yaw_rate * xb_xc + wy * zb_yc) / yb_yc

    dwx = -_dot(z_ddot, y) + wy * wz
    dwy = _dot(z_ddot, x) - wx * wz
    d_xb_xc = wz * yb_xc - wy * zb_xc
    d_yb_yc = wx * zb_yc - yaw_rate * yb_xc
    d_zb_yc = -wx * yb_yc - yaw_rate * zb_xc
    dwz = (yaw_acc * xb_xc + yaw_rate * d_xb_xc + dwy * zb_yc + wy * d_zb_yc - wz * d_yb_yc) / yb_yc

    omega = torch.stack((wx, wy, wz), -1)
    omega_dot = torch.stack((dwx, dwy, dwz), -1)
    return FlatAttitude(R, z, n, n_dot, n_ddot, omega, omega_dot)


def flat_outputs(
    acc: Tensor,
    jerk: Tensor,
    snap: Tensor,
    yaw: Tensor,
    yaw_rate: Tensor,
    yaw_acc: Tensor,
    mass: Tensor | None = None,
    extra_force: Tensor | None = None,
    eps: float = 1e-6,
) -> FlatAttitude:
    """Flatness map of reference acceleration, jerk, snap [...,3] (world, m/s^k) and heading [...].

    The thrust vector is t = acc + g e3 (+ extra_force / mass): `extra_force` [...,3] (world, N, held constant,
    e.g. the opposite of an estimated external force) is the additional force the rotors must produce.
    With `mass` [...] (kg) `thrust` is in N, otherwise per unit mass (m/s²); without `mass` an `extra_force`
    is taken per unit mass too. Hover (acc = jerk = snap = 0, yaw = 0) gives R = I, Ω = Ω̇ = 0.
    """
    g = torch.tensor((0.0, 0.0, GRAVITY), dtype=acc.dtype, device=acc.device)
    t, t_dot, t_ddot = acc + g, jerk, snap
    if mass is not None:
        m = mass.unsqueeze(-1)
        t, t_dot, t_ddot = m * t, m * t_dot, m * t_ddot
    if extra_force is not None:
        t = t + extra_force
    return thrust_vector_attitude(t, t_dot, t_ddot, yaw, yaw_rate, yaw_acc, eps)


def flat_ref(ref, mass: Tensor | None = None, extra_force: Tensor | None = None) -> FlatAttitude:
    """`flat_outputs` of a reference object with fields acc, jerk, snap [B,3], yaw, yaw_rate, yaw_acc [B]
    (e.g. `diffquad.trajectories.FlatRef`)."""
    return flat_outputs(ref.acc, ref.jerk, ref.snap, ref.yaw, ref.yaw_rate, ref.yaw_acc, mass, extra_force)


__all__ = ["FlatAttitude", "flat_outputs", "flat_ref", "thrust_vector_attitude"]
