"""Fixed-step RK4 integration of the dynamics, the functional `step` and `rollout`.

The rotor speeds are part of the RK4 state. The rotor command is clipped to [ω_min, ω_max] and held over the
control period; the motor state itself is not clipped (as RotorPy does). The quaternion is renormalised
after every RK4 substep. Everything is differentiable and free of host syncs and in-place writes.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from diffquad.core.dynamics import ALL_TERMS, Terms, VehicleModel, rhs, vehicle_model
from diffquad.core.params import QuadParams
from diffquad.core.state import QuadState


def default_substeps(params: QuadParams, dt: float) -> int:
    """Smallest number of RK4 substeps with substep h ≤ min τ_m / 2 (the stiffest mode is the motor lag).

    With h = τ_m, RK4 gets e^{−1} of a motor transient 2 % wrong, and saturating commands (large steps)
    then move closed-loop RMSE by > 1 %; h = τ_m/2 stays within 0.2 % of a 4× finer step
    (tests/test_substeps.py). For the paper's vehicle at 100 Hz this is 2 (h = 5 ms).
    Reads a value: call at set-up only.
    """
    tau = float(params.tau_motor.min())
    return max(1, math.ceil(2 * dt / tau * (1 - 1e-6)))  # tolerance: τ = 0.01 is 0.0099999998 in float32


def clip_command(m: VehicleModel, command: Tensor) -> Tensor:
    """Rotor speed command clipped to the vehicle's [ω_min, ω_max] (rad/s)."""
    return torch.minimum(torch.maximum(command, m.omega_min), m.omega_max)


def rk4_substep(
    m: VehicleModel,
    x: Tensor,
    cmd: Tensor,
    h: float,
    wind: Tensor,
    force: Tensor,
    torque: Tensor,
    terms: Terms = ALL_TERMS,
) -> Tensor:
    """One classical RK4 step of length h (s) of the flat state [B,17], then quaternion renormalisation."""
    k1 = rhs(m, x, cmd, wind, force, torque, terms)
    k2 = rhs(m, x + (0.5 * h) * k1, cmd, wind, force, torque, terms)
    k3 = rhs(m, x + (0.5 * h) * k2, cmd, wind, force, torque, terms)
    k4 = rhs(m, x + h * k3, cmd, wind, force, torque, terms)
    x = x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
    q = x[:, 6:10]
    return torch.cat((x[:, :6], q / torch.linalg.vector_norm(q, dim=-1, keepdim=True), x[:, 10:]), -1)


def advance(
    m: VehicleModel,
    x: Tensor,
    command: Tensor,
    dt: float,
    substeps: int,
    wind: Tensor,
    force: Tensor,
    torque: Tensor,
    terms: Terms = ALL_TERMS,
) -> Tensor:
    """Advance a flat state [B,17] by one control period dt with `substeps` RK4 substeps (the hot path)."""
    cmd = clip_command(m, command)
    h = dt / substeps
    for _ in range(substeps):
        x = rk4_substep(m, x, cmd, h, wind, force, torque, terms)
    return x


def _zeros3(state: QuadState, v: Tensor | None) -> Tensor:
    if v is None:
        return torch.zeros_like(state.pos)
    return v.to(dtype=state.dtype, device=state.device).expand_as(state.pos)


def step(
    params: QuadParams,
    state: QuadState,
    command: Tensor,
    dt: float,
    substeps: int | None = None,
    wind: Tensor | None = None,
    force: Tensor | None = None,
    torque: Tensor | None = None,
    terms: Terms = ALL_TERMS,
) -> QuadState:
    """Advance every env by one control period.

    params: the true vehicle; state: `QuadState` [B]; command [B,4] rotor speeds (rad/s, clipped and held);
    dt (s): control period; substeps: RK4 substeps per period (None: `default_substeps`, which reads
    τ_m from the device once per call — pass it explicitly in a loop); wind [B,3] m/s world, force [B,3] N world
    (at the COM), torque [B,3] N m body — each held over the period, zero when None. `terms` may drop
    groups of terms the vehicle does not have (`diffquad.core.dynamics.terms_for`); the default evaluates all.
    """
    m = vehicle_model(params)
    substeps = default_substeps(params, dt) if substeps is None else substeps
    x = advance(m, state.flat(), command, dt, substeps, _zeros3(state, wind), _zeros3(state, force),
                _zeros3(state, torque), terms)
    return QuadState.from_flat(x)


def rollout(
    params: QuadParams,
    state0: QuadState,
    commands: Tensor,
    dt: float,
    substeps: int | None = None,
    wind: Tensor | None = None,
    force: Tensor | None = None,
    torque: Tensor | None = None,
    terms: Terms = ALL_TERMS,
) -> QuadState:
    """Open-loop rollout of commands [T,B,4] from state0; returns a `QuadState` with leading dim T+1
    (state0 first). wind/force/torque may be [B,3] (constant) or [T,B,3] (per period). substeps None:
    `default_substeps` (one read of τ_m per rollout)."""
    if commands.dim() != 3 or commands.shape[-1] != 4 or commands.shape[1] != state0.batch_size:
        raise ValueError(
            f"commands must have shape (T, {state0.batch_size}, 4), got {tuple(commands.shape)}"
        )
    m = vehicle_model(params)
    substeps = default_substeps(params, dt) if substeps is None else substeps
    T = commands.shape[0]

    def at(v: Tensor | None, k: int) -> Tensor:
        if v is not None and v.dim() == 3:
            return _zeros3(state0, v[k])
        return _zeros3(state0, v)

    x = state0.flat()
    traj = [x]
    for k in range(T):
        x = advance(m, x, commands[k], dt, substeps, at(wind, k), at(force, k), at(torque, k), terms)
        traj.append(x)
    return QuadState.from_flat(torch.stack(traj, 0))
