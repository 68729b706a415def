"""The MPC's prediction model: state / input / parameter layout and the CasADi rigid-body model.

State x [NX = 13]: position (m, world), velocity (m/s, world), unit quaternion (w, x, y, z) body → world, body
rates (rad/s, body). Input u [NU = 4]: the four rotor thrusts (N). Parameters θ [N_PARAMS] (layout PARAM_NAMES,
index table PARAM_INDEX: use it instead of literal indices): mass (kg), inertia diagonal Jxx, Jyy, Jzz (kg m²),
arm length (m), arm angle β (rad), k_thrust (N s²), k_torque (N m s²), linear drag kd_x, kd_y, kd_z (kg/s, body
axes) and the rotor thrust bounds u_min, u_max (N).

Dynamics (`quad_ode`), with R = R(q) body → world, l_s = l sin β, l_c = l cos β, c = k_torque / k_thrust:

    ṗ = v
    v̇ = (T R e₃ − R diag(kd) Rᵀ v) / m − g e₃,            T = u₀ + u₁ + u₂ + u₃
    q̇ = ½ q ⊗ (0, Ω)
    Ω̇ = J⁻¹ (τ − Ω × JΩ),   τ = (l_s (u₀ − u₁ − u₂ + u₃), l_c (−u₀ − u₁ + u₂ + u₃), c (u₀ − u₁ + u₂ − u₃))

`rk4_function(steps)`: F(x, u, θ, Δt) = `steps` classical RK4 steps of Δt / steps. `state_error_function`:
e(x, x_ref) [12] = (p − p_ref, v − v_ref, vec(q_ref⁻¹ ⊗ q), Ω − Ω_ref) (‖vec‖² = sin²(θ_err/2)).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from diffquad.core.constants import GRAVITY

__all__ = [
    "NU", "NX", "N_PARAMS", "N_WEIGHTS", "PARAM_INDEX", "PARAM_NAMES", "pack_params", "preset_solver_kwargs",
    "quad_ode", "rk4_function", "state_error_function",
]

NX = 13  # pos[3], vel[3], quat (w,x,y,z)[4], rates[3]
NU = 4  # rotor thrusts [N]
PARAM_NAMES = (
    "mass",
    "Jxx",
    "Jyy",
    "Jzz",
    "arm_length",
    "beta",
    "k_thrust",
    "k_torque",
    "kd_x",
    "kd_y",
    "kd_z",
    "u_min",
    "u_max",
)
N_PARAMS = len(PARAM_NAMES)
PARAM_INDEX: dict[str, int] = {n: i for i, n in enumerate(PARAM_NAMES)}  # θ[PARAM_INDEX[name]]
KD_SLICE = slice(PARAM_INDEX["kd_x"], PARAM_INDEX["kd_z"] + 1)  # θ[KD_SLICE] = (kd_x, kd_y, kd_z)
# Cost-weight vector layout (diagonal entries): stage Q (pos 3, vel 3, att 3, rate 3), R (4), terminal Q_N (12).
N_WEIGHTS = 12 + 4 + 12


def _quat_mul(a, b):
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return ca.vertcat(
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _quat_to_rotmat(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def quad_ode(x, u, p):
    """ẋ of the 13-state rigid-body model (CasADi symbolic; x [13], u [4] rotor thrusts, p [N_PARAMS])."""
    v, q, w = x[3:6], x[6:10], x[10:13]
    m, jx, jy, jz, arm, beta, kt, ktau = (p[PARAM_INDEX[n]] for n in (
        "mass", "Jxx", "Jyy", "Jzz", "arm_length", "beta", "k_thrust", "k_torque"))
    kd = p[KD_SLICE]
    ls, lc, c = arm * ca.sin(beta), arm * ca.cos(beta), ktau / kt
    thrust = u[0] + u[1] + u[2] + u[3]
    tau = ca.vertcat(
        ls * (u[0] - u[1] - u[2] + u[3]),
        lc * (-u[0] - u[1] + u[2] + u[3]),
        c * (u[0] - u[1] + u[2] - u[3]),
    )
    R = _quat_to_rotmat(q)
    drag = ca.mtimes(R, kd * ca.mtimes(R.T, v))
    acc = (thrust * R[:, 2] - drag) / m + ca.DM([0.0, 0.0, -GRAVITY])
    qdot = 0.5 * _quat_mul(q, ca.vertcat(0, w))
    J = ca.vertcat(jx, jy, jz)
    wdot = (tau - ca.cross(w, J * w)) / J
    return ca.vertcat(v, acc, qdot, wdot)


def rk4_function(steps: int = 1) -> ca.Function:
    """CasADi Function F(x, u, p, dt) → x⁺: `steps` classical RK4 steps of size dt/steps (SX)."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    p = ca.SX.sym("p", N_PARAMS)
    dt = ca.SX.sym("dt")
    h = dt / steps
    xk = x
    for _ in range(steps):
        k1 = quad_ode(xk, u, p)
        k2 = quad_ode(xk + 0.5 * h * k1, u, p)
        k3 = quad_ode(xk + 0.5 * h * k2, u, p)
        k4 = quad_ode(xk + h * k3, u, p)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("quad_rk4", [x, u, p, dt], [xk], ["x", "u", "p", "dt"], ["xf"])


def state_error_function() -> ca.Function:
    """e(x, x_ref) [12]: state error (position, velocity, vec(q_ref⁻¹ ⊗ q), rates); linear in x."""
    x = ca.SX.sym("x", NX)
    xr = ca.SX.sym("xr", NX)
    qr = xr[6:10]
    q_err = _quat_mul(ca.vertcat(qr[0], -qr[1], -qr[2], -qr[3]), x[6:10])
    e = ca.vertcat(x[0:6] - xr[0:6], q_err[1:4], x[10:13] - xr[10:13])
    return ca.Function("state_error", [x, xr], [e])


def pack_params(mass, inertia_diag, arm_length, beta, k_thrust, k_torque, drag, u_min, u_max) -> np.ndarray:
    """Reference-model parameter vector θ [N_PARAMS] (layout: PARAM_NAMES; SI units as in the module doc).
    inertia_diag and drag: one value or three (body axes); beta in radians."""
    inertia = np.broadcast_to(np.asarray(inertia_diag, float), (3,))
    kd = np.broadcast_to(np.asarray(drag, float), (3,))
    vals = {
        "mass": mass, "Jxx": inertia[0], "Jyy": inertia[1], "Jzz": inertia[2], "arm_length": arm_length,
        "beta": beta, "k_thrust": k_thrust, "k_torque": k_torque, "kd_x": kd[0], "kd_y": kd[1], "kd_z": kd[2],
        "u_min": u_min, "u_max": u_max,
    }
    return np.array([float(vals[n]) for n in PARAM_NAMES])


def preset_solver_kwargs(name: str = "large_quad") -> dict:
    """`pack_params` keyword arguments of a vehicle preset (`diffquad.core.vehicles.PRESETS`, diagonal inertia),
    with the rotor thrust bounds k_t·ω_min² … k_t·ω_max²: for benchmarks and tests of the bare solver."""
    from diffquad.core.vehicles import PRESETS

    p = PRESETS[name]
    J = p["inertia"]
    diag = tuple(J[i][i] for i in range(3)) if isinstance(J[0], (list, tuple)) else tuple(J)
    drag = p.get("drag", 0.0)
    return {
        "mass": p["mass"], "inertia_diag": diag, "arm_length": p["arm_length"], "beta": p["beta"],
        "k_thrust": p["k_thrust"], "k_torque": p["k_torque"],
        "drag": tuple(drag) if isinstance(drag, (list, tuple)) else (drag,) * 3,
        "u_min": p["k_thrust"] * p.get("omega_min", 0.0) ** 2, "u_max": p["k_thrust"] * p["omega_max"] ** 2,
    }
