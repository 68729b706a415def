"""Tilt-prioritised position controller: the outer loop of `xadap` (facts of the deployed original, issue 10).

World z up, gravity (0, 0, −g), quaternions (w, x, y, z) body → world. From the reference flat outputs and
the state, at the outer-loop rate (50 Hz in the original):

    a = ẍ_d + k_p∘(x_d − x) + k_d∘(v_d − v) + g e3                  proper acceleration command (m/s², world)
    a_z ≥ min_vertical (0.5 g),  ‖a‖ ≤ max_acc (20 m/s²: the horizontal part is scaled down first)
    thrust_cmd = ‖a‖                                                 mass-normalised collective thrust (m/s²)
    R_des = [x_d, y_d, z_d],  z_d = a/‖a‖,  y_d ∥ z_d × (cos ψ_d, sin ψ_d, 0),  x_d = y_d × z_d
    q_e = q⁻¹ ⊗ q_des (body frame, w ≥ 0) = q_tilt ⊗ q_yaw           tilt first, then yaw about body z
    Ω_cmd,xy = (2/τ_rp) (w x − y z, w y + x z) / √(w² + z²),   Ω_cmd,z = (2/τ_yaw) z / √(w² + z²)

(the reduced-attitude split of Brescianini & D'Andrea, "Tilt-prioritized quadrocopter attitude control",
IEEE TCST 2020). With `rate_feedforward` (our addition; the original's loop is feedback only) the body rates
of the reference's own motion are added, the differential-flatness feed-forward of Mellinger & Kumar (ICRA
2011): h = (j_d − (z_d·j_d) z_d)/‖a‖, Ω_ff = Rᵀ R_des (−h·y_d, h·x_d, ψ̇_d z_d·e3), with j_d the reference
jerk. Without it the commanded tilt lags the reference by the attitude time constant plus the inner loop's, which
on a circle of radius r and angular rate w leaves an acceleration error ≈ τ r w³ (≈ 0.1 m of position error
for a Crazyflie with τ_m 0.07 s on the 2 m, 0.2 Hz circle). Gains k_d (4, 4, 9) 1/s and τ_rp 0.05 s as the
original; τ_yaw 0.3 s instead of its 1 s (with 1 s our policy's small yaw-rate bias left ≈ 26° of heading
error). k_p (5, 5, 30) 1/s² as the original: the training's commands use it. The trained policy flies with
`DEPLOYED_KP` (8, 8, 30) instead (train/xadap.py writes it into the checkpoint): the learned inner loop leaves
a small acceleration error δa (on the clean Crazyflie circle its thrust ran 5.6 % over the command), and on a
circle of angular rate w the PD loop turns it into a position error |δa| / |k_p − w² + i k_d w|, so 5 → 8
shrinks that error 1.3×; measured on four trained policies it cut the RMSE by 20–25 % (docs/xadap.md). k_d stays,
since the velocity feedback carries the motor noise (k_d 5 raised the heavy quad's noisy circle error); the
commands stay at 5 in training, since the one run trained with 8 missed the heading bar (2.8°). It needs no
vehicle parameters (everything is per unit mass), so the same loop serves every vehicle. No host syncs.

Rate-jitter schedule (our addition, on the loop of L, the file shipped before the current one, whose weights the
shipped file keeps; the shipped file replaces it by the rate damping of `policies.xadap.network.damp_rate_command`;
`tau_rp_jittery` None turns it off, as in training's commands, in the loop train/xadap.py writes and in the
shipped file): the loop softens τ_rp from 0.05 s towards
`DEPLOYED_TAU_RP_JITTERY` (0.08 s) as the measured rate jitter (`policies.xadap.controller.RateJitter`,
rad/s) rises through `jitter_band`. Under the `paper` motor noise the Crazyflie's 72-ms motors let the
rotor-speed noise build up, its tilt spikes past 60° and the stiff attitude loop loses it (L's weights undamped
with a fixed τ_rp: circle 99 % success, 0.30 m; K, the file before it: 96 %); a fixed softer τ_rp saves those
flights but its attitude lag costs every clean flight (K, τ_rp 0.07 s: `clean` no disturbance 0.037 → 0.052 m).
The jitter tells the two apart (with L's weights undamped, after the first second, 5th–95th percentile: 0.003–0.05
rad/s on `clean` random flights, 0.16–0.21 on the paper's vehicle and 0.19–0.24 on the heavy quad under the
noise, 0.29–0.38 on the Crazyflie under it), so the band leaves those clean and calm noisy flights at 0.05 s.
The band is read off the policy's own calm flights (`policies.xadap.jitter_band`, train/jitter_band.py): the
default (0.21, 0.29) rad/s is L's. The jitter includes the policy's own dither: L's on the Hummingbird (0.26–0.36 rad/s under the noise, 0.22–0.29 without) and on the clean Crazyflie
circle (0.12–0.23) enters the band, where it costs the Hummingbird 0.041 → 0.046 m; the default command's
policy (run I), which tracks the Hummingbird less well, loses more there (docs/xadap.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from diffquad.core.constants import GRAVITY
from diffquad.core.rotation import quat_conj, quat_mul, quat_rotate_inverse, rotmat_to_quat
from diffquad.core.state import QuadState


@dataclass(frozen=True)
class TiltPrioritizedLoop:
    """Callable (state [B], ref FlatRef [B]) → (thrust_cmd [B] m/s², rate_cmd [B,3] rad/s body)."""

    kp: tuple[float, float, float] = (5.0, 5.0, 30.0)
    kd: tuple[float, float, float] = (4.0, 4.0, 9.0)
    tau_rp: float = 0.05
    tau_yaw: float = 0.3
    max_acc: float = 20.0
    min_vertical: float = 0.5 * GRAVITY
    rate_feedforward: bool = True
    tau_rp_jittery: float | None = None
    jitter_band: tuple[float, float] = (0.21, 0.29)
    jitter_time_constant: float = 0.3

    def __post_init__(self) -> None:
        for name in ("tau_rp", "tau_yaw", "max_acc", "min_vertical", "jitter_time_constant"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0):
                raise ValueError(f"TiltPrioritizedLoop.{name} must be a positive number, got {v!r}")
        if self.min_vertical >= self.max_acc:
            raise ValueError("TiltPrioritizedLoop.min_vertical must be below max_acc")
        v = self.tau_rp_jittery
        if v is not None and not (isinstance(v, (int, float)) and v > 0):
            raise ValueError(f"TiltPrioritizedLoop.tau_rp_jittery must be None or a positive number, got {v!r}")
        lo, hi = self.jitter_band
        if not (0 <= lo < hi < float("inf")):
            raise ValueError(f"TiltPrioritizedLoop.jitter_band must be (low, high) with 0 ≤ low < high, "
                             f"got {self.jitter_band!r}")

    def scheduled_tau_rp(self, jitter: Tensor) -> Tensor | None:
        """Roll/pitch time constant [B] (s) at the measured rate jitter [B] (rad/s, `RateJitter`): tau_rp at or
        below jitter_band's low end, tau_rp_jittery at or above its high end, linear between. None when the
        loop has no schedule (tau_rp_jittery None)."""
        if self.tau_rp_jittery is None:
            return None
        lo, hi = self.jitter_band
        f = ((jitter - lo) / (hi - lo)).clamp(0.0, 1.0)
        return self.tau_rp + (self.tau_rp_jittery - self.tau_rp) * f

    def __call__(self, state: QuadState, ref, disturbance: Tensor | None = None,
                 tau_rp: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """disturbance [B,3] (m/s², world): an estimate of the non-thrust specific force to cancel (None: 0);
        tau_rp [B] (s): a per-env roll/pitch time constant (e.g. `scheduled_tau_rp`; None: the field's)."""
        dev, dt = state.pos.device, state.pos.dtype
        kp = torch.tensor(self.kp, device=dev, dtype=dt)
        kd = torch.tensor(self.kd, device=dev, dtype=dt)
        a = ref.acc + kp * (ref.pos - state.pos) + kd * (ref.vel - state.vel)
        if disturbance is not None:
            a = a - disturbance
        az = (a[:, 2] + GRAVITY).clamp(self.min_vertical, self.max_acc)
        h = a[:, :2]
        h_max = torch.sqrt((self.max_acc**2 - az**2).clamp_min(0.0))
        h_norm = h.norm(dim=-1)
        h = h * (h_max / h_norm.clamp_min(1e-9)).clamp(max=1.0)[:, None]
        a = torch.cat((h, az[:, None]), -1)
        thrust = a.norm(dim=-1)
        z_d = a / thrust[:, None]
        yaw = ref.yaw
        x_c = torch.stack((torch.cos(yaw), torch.sin(yaw), torch.zeros_like(yaw)), -1)
        y_d = torch.linalg.cross(z_d, x_c, dim=-1)
        y_d = y_d / y_d.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        x_d = torch.linalg.cross(y_d, z_d, dim=-1)
        q_des = rotmat_to_quat(torch.stack((x_d, y_d, z_d), -1))
        q_e = quat_mul(quat_conj(state.quat), q_des)
        q_e = q_e * torch.where(q_e[:, :1] < 0, -1.0, 1.0).to(dt)
        w, x, y, z = q_e.unbind(-1)
        c = torch.sqrt(w * w + z * z).clamp_min(1e-9)
        k_rp = 2.0 / (self.tau_rp if tau_rp is None else tau_rp)
        rates = torch.stack((k_rp * (w * x - y * z) / c, k_rp * (w * y + x * z) / c, 2.0 / self.tau_yaw * z / c), -1)
        if self.rate_feedforward:
            h = ref.jerk - (ref.jerk * z_d).sum(-1, keepdim=True) * z_d
            h = h / thrust[:, None]
            w_ff = (-(h * y_d).sum(-1, keepdim=True) * x_d + (h * x_d).sum(-1, keepdim=True) * y_d
                    + (ref.yaw_rate * z_d[:, 2])[:, None] * z_d)  # world axes
            rates = rates + quat_rotate_inverse(state.quat, w_ff)
        return thrust, rates


#: the x, y, z position gains (1/s²) a trained policy flies with (see the module docstring)
DEPLOYED_KP = (8.0, 8.0, 30.0)
#: the roll/pitch time constant (s) of L's loop under strong rate jitter (module docstring)
DEPLOYED_TAU_RP_JITTERY = 0.08


def deployed_loop(jitter_schedule: bool = False) -> TiltPrioritizedLoop:
    """The outer loop a trained policy flies with: the training's loop with `DEPLOYED_KP`; with
    `jitter_schedule` also the rate-jitter schedule of τ_rp up to `DEPLOYED_TAU_RP_JITTERY` over the default
    `jitter_band` (measured for L, whose weights the shipped file keeps; train/xadap.py writes the loop without it)."""
    return TiltPrioritizedLoop(kp=DEPLOYED_KP, tau_rp_jittery=DEPLOYED_TAU_RP_JITTERY if jitter_schedule else None)


__all__ = ["DEPLOYED_KP", "DEPLOYED_TAU_RP_JITTERY", "TiltPrioritizedLoop", "deployed_loop"]
