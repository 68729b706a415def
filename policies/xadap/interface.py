"""xadap's observation and action conventions: sizes, the observation layout, the action mix, the privileged
vector. Pure functions of tensors (no state); `policies.xadap.step` builds the stateful step on them.

Observation "policy" (15): body rates Ω (3, rad/s, body), specific force along body z through a 2nd-order
Butterworth at `ACCEL_CUTOFF_HZ` (1, m/s²), commanded body rates (3, rad/s), commanded mass-normalised thrust
(1, m/s²), previous per-rotor action (4), the body rates' change over the last period ΔΩ = Ω_k − Ω_k−1 (3,
rad/s; 0 on an env's first period): what lets the learned rate loop damp the attitude on slow motors. Action: the head's u = (collective, roll, pitch, yaw), mixed by a
fixed X-layout sign pattern into per-rotor actions a ∈ [−1, 1] (`mix_actions`), which the task and the
controller turn into rotor speeds ω = ω_max sqrt((a + 1)/2) (`diffquad.envs.task.action_to_rotor_speeds`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from diffquad.core.constants import GRAVITY
from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams, attach_point_mass

OBS_DIM = 15
PRIV_DIM = 29
NUM_ACTIONS = 4
#: the outer loop's command is held for this many control periods (50 Hz at dt = 0.01 s, as the original)
COMMAND_EVERY = 2
#: cut-off of the specific-force low-pass of the observation (Hz)
ACCEL_CUTOFF_HZ = 30.0
#: where `policy_observation` puts the body rates Ω (3 columns from here)
OBS_RATES_AT = 0

#: policy output u (collective, roll, pitch, yaw) → per-rotor action a = MIX u (X layout: rotor 1 front-left,
#: 2 front-right, 3 back-right, 4 back-left; yaw reaction signs +, −, +, −); differential parts at half scale
MIX = ((1.0, 0.5, -0.5, 0.5), (1.0, -0.5, -0.5, -0.5), (1.0, -0.5, 0.5, 0.5), (1.0, 0.5, 0.5, -0.5))


def mix_actions(u: Tensor) -> Tensor:
    """Per-rotor actions a [B,4] in [−1, 1] from the policy output u [B,4] = (collective, roll, pitch, yaw):
    a fixed sign pattern of the X layout (no vehicle parameter), so exploration noise on one axis does not
    disturb the others."""
    return apply_mix(u, torch.tensor(MIX, dtype=u.dtype, device=u.device))


def apply_mix(u: Tensor, mix: Tensor) -> Tensor:
    """`mix_actions` with the matrix `mix` [4,4] given (a module buffer in TorchScript)."""
    return (u @ mix.T).clamp(-1.0, 1.0)


def policy_observation(omega: Tensor, accel_z: Tensor, rate_cmd: Tensor, thrust_cmd: Tensor,
                       prev_action: Tensor, rate_change: Tensor) -> Tensor:
    """The 15 policy inputs [B,15]: Ω (3), filtered specific force z (1), Ω_cmd (3), thrust_cmd (1), a_prev (4),
    ΔΩ (3)."""
    return torch.cat((omega, accel_z[:, None], rate_cmd, thrust_cmd[:, None], prev_action, rate_change), -1)


def privileged_vector(true: QuadParams, d: Disturbances, wind: Tensor | None = None) -> Tensor:
    """[B,29] what the vehicle really is (payload attached): log mass, log arm, log inertia diagonal (3), COM /
    arm (3), log κ = k_τ/k_t, log k_t, log ω_max, log τ_m, motor effectiveness (4), log thrust-to-weight,
    latency (periods), external force / weight (3, world), external torque / (weight · arm) (3, body),
    linear drag / mass (1, x axis, 1/s), rotor drag rate 4 k_d ω_hover / m (1, 1/s), steady wind velocity
    `wind` [B,3] (m/s, world; None: no wind)."""
    p = attach_point_mass(true, d.payload_mass, d.payload_offset) if d.payload_mass is not None else true
    weight = p.mass * GRAVITY
    zeros3 = torch.zeros_like(p.com)
    force = d.force if d.force is not None else zeros3
    torque = d.torque if d.torque is not None else zeros3
    lat = d.latency_steps.to(p.dtype) if d.latency_steps is not None else torch.zeros_like(p.mass)
    w_hover = torch.sqrt(weight / (4 * true.k_thrust))
    cols = [
        p.mass.log()[:, None], p.arm_length.log()[:, None], p.inertia.diagonal(dim1=-2, dim2=-1).log(),
        p.com / p.arm_length[:, None], (p.k_torque / p.k_thrust).log()[:, None], p.k_thrust.log()[:, None],
        p.omega_max.log()[:, None], p.tau_motor.log()[:, None], p.motor_eff, (p.max_thrust() / weight).log()[:, None],
        lat[:, None], force / weight[:, None], torque / (weight * p.arm_length)[:, None],
        (p.drag[:, 0] / p.mass)[:, None], (4 * p.rotor_drag[:, 0] * w_hover / p.mass)[:, None],
        wind if wind is not None else zeros3,
    ]
    return torch.cat(cols, -1)


__all__ = ["ACCEL_CUTOFF_HZ", "COMMAND_EVERY", "MIX", "NUM_ACTIONS", "OBS_DIM", "OBS_RATES_AT",
           "PRIV_DIM", "apply_mix", "mix_actions", "policy_observation", "privileged_vector"]
