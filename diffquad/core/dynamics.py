"""Right-hand side of the quadrotor dynamics (paper §II-A, eqs. 1–9, plus RotorPy's rotor aerodynamics).

    ẋ = v                                           (1)   position of the body-frame origin, world
    v̇_c = (R F_B + f_ext)/m + g                     (2)   at the COM; F_B = T z_B + f_a in body axes
    Ṙ = R [Ω]×                                      (3)   as q̇ = ½ q ⊗ (0, Ω)
    J Ω̇ = −Ω × JΩ + τ + τ_ext + τ_a                (4)   about the COM, body axes
    [T, τ] = G u,  u_i = k_eff,i k_t ω_i²          (5–6) moment arms from the COM (payload shifts them)
    ω̇ = (ω_des − ω)/τ_m                             (7)   first-order motor lag
    f_a,p = (−k_dx v_ax, −k_dy v_ay, −k_dz v_az + k_h (v_ax² + v_ay²)),  v_a = Rᵀ(v_c − v_wind)   (8)
Rotor aerodynamics after RotorPy (Folk et al. 2023, eqs. 8–9; `Multirotor.compute_body_wrench`), at each hub i
with local airspeed v_i = v_a,origin + Ω × r_i (body axes):
    rotor drag H_i = −ω_i diag(k_d, k_d, k_z) v_i, flapping moment M_i = −k_flap ω_i (v_i × e_z),
    translational lift ΔT_i = k_h,rotor (v_i,x² + v_i,y²), parasitic drag D = −‖v_a‖ diag(c_D) v_a.

A payload shifts the COM by c (body axes). The rigid body is integrated about the COM, where gravity has no
moment; the state keeps the body-frame origin, so v_c = v + R(Ω × c) and
    a_origin = a_c − R(Ω̇ × c + Ω × (Ω × c)).
`Terms` switches groups of terms off where a vehicle has none of them (a static choice made once at set-up,
compile-friendly); with every group on, zero coefficients give exactly zero. No host syncs in the RHS.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from diffquad.core.constants import GRAVITY
from diffquad.core.params import ROTOR_DIRECTIONS, QuadParams
from diffquad.core.rotation import _const, cross, mtv, mv, quat_derivative, quat_to_rotmat


@dataclass(frozen=True)
class Terms:
    """Which groups of terms the right-hand side evaluates (static, hashable).

    com: COM offset kinematics (payload); rotor_aero: rotor drag, flapping and translational lift (per-hub
    airspeed); parasitic: quadratic parasitic drag. `ALL_TERMS` is always correct; `terms_for` picks the
    smallest set that is exact for given parameters.
    """

    com: bool = True
    rotor_aero: bool = True
    parasitic: bool = True


ALL_TERMS = Terms()


def terms_for(p: QuadParams, payload: bool = False) -> Terms:
    """The groups of terms a vehicle needs (reads values: call at set-up, never in a loop)."""
    return Terms(
        com=payload or bool((p.com != 0).any()),
        rotor_aero=bool((p.rotor_drag != 0).any() or (p.k_flap != 0).any() or (p.rotor_lift != 0).any()),
        parasitic=bool((p.drag_quad != 0).any()),
    )


class VehicleModel(NamedTuple):
    """Per-env quantities the right-hand side needs, derived once from `QuadParams` (see `vehicle_model`)."""

    inv_mass: Tensor  # [B,1] 1/kg
    inertia: Tensor  # [B,3,3] kg m² about the COM
    inertia_inv: Tensor  # [B,3,3]
    com: Tensor  # [B,3] m, body axes, from the origin
    hub: Tensor  # [B,4,3] m, hub positions from the origin
    hub_com: Tensor  # [B,4,3] m, hub positions from the COM
    kt_eff: Tensor  # [B,4] k_eff,i k_t
    yaw_coef: Tensor  # [B,4] s_i k_eff,i k_τ (yaw reaction N m per (rad/s)²)
    wrench_matrix: Tensor  # [B,4,4] (T, τ) = G diag(k_eff k_t) ω², moments about the COM
    inv_tau: Tensor  # [B,1] 1/τ_m
    omega_min: Tensor  # [B,1]
    omega_max: Tensor  # [B,1]
    drag: Tensor  # [B,3] planar linear drag k_d
    k_h: Tensor  # [B,1] planar lift term
    rotor_drag: Tensor  # [B,1,3]
    k_flap: Tensor  # [B,1,1]
    drag_quad: Tensor  # [B,3]
    rotor_lift: Tensor  # [B,1]


def vehicle_model(p: QuadParams) -> VehicleModel:
    """Derive the `VehicleModel` of a parameter set (differentiable, no host sync)."""
    s = torch.tensor(ROTOR_DIRECTIONS, dtype=p.dtype, device=p.device)
    hub = p.rotor_positions()
    kt_eff = p.motor_eff * p.k_thrust[:, None]
    return VehicleModel(
        inv_mass=(1.0 / p.mass)[:, None],
        inertia=p.inertia,
        inertia_inv=inv3(p.inertia),
        com=p.com,
        hub=hub,
        hub_com=hub - p.com[:, None, :],
        kt_eff=kt_eff,
        yaw_coef=s * p.motor_eff * p.k_torque[:, None],
        wrench_matrix=p.allocation_matrix() * kt_eff[:, None, :],
        inv_tau=(1.0 / p.tau_motor)[:, None],
        omega_min=p.omega_min[:, None],
        omega_max=p.omega_max[:, None],
        drag=p.drag,
        k_h=p.k_h[:, None],
        rotor_drag=p.rotor_drag[:, None, :],
        k_flap=p.k_flap[:, None, None],
        drag_quad=p.drag_quad,
        rotor_lift=p.rotor_lift[:, None],
    )


def select_model(mask: Tensor, a: VehicleModel, b: VehicleModel) -> VehicleModel:
    """Per env: model a where mask [B] is true, else b (e.g. payload attached / detached)."""
    out = []
    for x, y in zip(a, b):
        m = mask.reshape(mask.shape + (1,) * (x.dim() - 1))
        out.append(torch.where(m, x, y))
    return VehicleModel(*out)


def inv3(M: Tensor) -> Tensor:
    """Inverse of batched 3×3 matrices by the adjugate (elementwise, differentiable, compiles well)."""
    a, b, c = M[..., 0, 0], M[..., 0, 1], M[..., 0, 2]
    d, e, f = M[..., 1, 0], M[..., 1, 1], M[..., 1, 2]
    g, h, i = M[..., 2, 0], M[..., 2, 1], M[..., 2, 2]
    A, B_, C = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * A + b * B_ + c * C
    adj = torch.stack(
        (
            torch.stack((A, -(b * i - c * h), b * f - c * e), -1),
            torch.stack((B_, a * i - c * g, -(a * f - c * d)), -1),
            torch.stack((C, -(a * h - b * g), a * e - b * d), -1),
        ),
        -2,
    )
    return adj / det[..., None, None]


class Wrench(NamedTuple):
    """Body-frame force [B,3] (N, at the COM) and moment [B,3] (N m, about the COM) from rotors and air."""

    force: Tensor
    moment: Tensor


def body_wrench(
    m: VehicleModel, omega: Tensor, rotor: Tensor, air_com_b: Tensor, terms: Terms = ALL_TERMS
) -> Wrench:
    """Rotor thrust, yaw reaction, rotor drag, flapping, translational lift, planar and parasitic drag.

    `air_com_b` [B,3] is the body-frame airspeed of the COM, Rᵀ(v_c − v_wind).
    """
    e_z = _const("e_z", (0.0, 0.0, 1.0), air_com_b)
    lift = m.k_h * (air_com_b[:, :2] * air_com_b[:, :2]).sum(-1, keepdim=True)
    planar = lift * e_z - m.drag * air_com_b  # eq. 8
    if terms.parasitic:
        speed = torch.sqrt((air_com_b * air_com_b).sum(-1, keepdim=True) + 1e-30)  # smooth at 0 for autograd
        planar = planar - speed * m.drag_quad * air_com_b
    if not terms.rotor_aero:
        # thrusts along body z only: (T, τ) = G diag(k_eff k_t) ω² (eqs. 5–6), one small matrix product
        tw = mv(m.wrench_matrix, rotor * rotor)
        return Wrench(planar + tw[:, :1] * e_z, tw[:, 1:])
    air_origin = air_com_b - cross(omega, m.com)
    v_hub = air_origin[:, None, :] + cross(omega[:, None, :], m.hub)  # [B,4,3]
    vx, vy = v_hub[..., 0], v_hub[..., 1]
    w = rotor
    w2 = w * w
    thrust = m.kt_eff * w2 + m.rotor_lift * (vx * vx + vy * vy)  # [B,4]  eqs. 5 + translational lift
    H = -w[..., None] * m.rotor_drag * v_hub  # rotor drag at each hub
    F_rot = H + torch.stack((torch.zeros_like(thrust), torch.zeros_like(thrust), thrust), -1)
    flap = -m.k_flap * w[..., None] * torch.stack((vy, -vx, torch.zeros_like(vx)), -1)
    yaw = (m.yaw_coef * w2).sum(-1)
    moment = (cross(m.hub_com, F_rot) + flap).sum(-2)
    moment = moment + torch.stack((torch.zeros_like(yaw), torch.zeros_like(yaw), yaw), -1)
    return Wrench(F_rot.sum(-2) + planar, moment)


class Derivatives(NamedTuple):
    pos: Tensor
    vel: Tensor
    quat: Tensor
    omega: Tensor
    rotor: Tensor


#: layout of the flat state [B,17]: pos | vel | quat | omega | rotor
SLICES = (slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13), slice(13, 17))


def rhs(
    m: VehicleModel,
    x: Tensor,
    rotor_cmd: Tensor,
    wind: Tensor,
    force: Tensor,
    torque: Tensor,
    terms: Terms = ALL_TERMS,
) -> Tensor:
    """ẋ [B,17] of the flat state x [B,17] (origin pos/vel world | quat | body rates | rotor speeds).

    rotor_cmd [B,4] rad/s (already clipped), wind [B,3] m/s world, force [B,3] N world at the COM,
    torque [B,3] N m body axes.
    """
    vel, quat, omega, rotor = x[:, 3:6], x[:, 6:10], x[:, 10:13], x[:, 13:17]
    R = quat_to_rotmat(quat)
    if terms.com:
        wxc = cross(omega, m.com)
        v_com = vel + mv(R, wxc)
    else:
        v_com = vel
    air_b = mtv(R, v_com - wind)
    F_b, M_b = body_wrench(m, omega, rotor, air_b, terms)
    g = _const("gravity", (0.0, 0.0, -GRAVITY), x)
    acc = (mv(R, F_b) + force) * m.inv_mass + g
    omega_dot = mv(m.inertia_inv, M_b + torque - cross(omega, mv(m.inertia, omega)))
    if terms.com:
        acc = acc - mv(R, cross(omega_dot, m.com) + cross(omega, wxc))
    return torch.cat((vel, acc, quat_derivative(quat, omega), omega_dot, (rotor_cmd - rotor) * m.inv_tau), -1)


def derivatives(
    m: VehicleModel,
    pos: Tensor,
    vel: Tensor,
    quat: Tensor,
    omega: Tensor,
    rotor: Tensor,
    rotor_cmd: Tensor,
    wind: Tensor,
    force: Tensor,
    torque: Tensor,
    terms: Terms = ALL_TERMS,
) -> Derivatives:
    """Time derivative of the state, field by field (see `rhs`)."""
    d = rhs(m, torch.cat((pos, vel, quat, omega, rotor), -1), rotor_cmd, wind, force, torque, terms)
    return Derivatives(*(d[:, sl] for sl in SLICES))
