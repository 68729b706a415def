"""xadap's outer loop: tilt-prioritised position control with integral action and drag compensation.

World z up, gravity (0, 0, −g), quaternions (w, x, y, z) body → world. From the reference flat outputs and
the state, every control period:

    d = LP(R f_xy) − k_i∘∫(x_d − x) dt                             disturbance estimate (m/s², world)
    Ω_z,cmd += k_ψ ∫ wrap(ψ_d − ψ) dt                                heading integral (rad/s; off when k_ψ = 0)
    a = ẍ_d + k_p∘(x_d − x) + k_d∘(v_d − v) + g e3 − d             proper acceleration command (m/s², world)
    a_z ≥ min_vertical (0.5 g),  ‖a‖ ≤ max_acc (20 m/s²: the horizontal part is scaled down first)
    thrust_cmd = ‖a‖                                                 mass-normalised collective thrust (m/s²)
    R_des = [x_d, y_d, z_d],  z_d = a/‖a‖,  y_d ∥ z_d × (cos ψ_d, sin ψ_d, 0),  x_d = y_d × z_d
    q_e = q⁻¹ ⊗ q_des (body frame, w ≥ 0) = q_tilt ⊗ q_yaw           tilt first, then yaw about body z
    Ω_cmd,xy = (2/τ_rp) (w x − y z, w y + x z) / √(w² + z²),   Ω_cmd,z = (2/τ_yaw) z / √(w² + z²)

(the reduced-attitude split of Brescianini & D'Andrea, "Tilt-prioritized quadrocopter attitude control",
IEEE TCST 2020). f_xy is the accelerometer's in-plane specific force (body x, y; z zeroed), rotated to world
axes and low-passed at `drag_filter_hz` (first order): the drag and external force the loop has no model of
(`drag_compensation`). The integral ∫(x_d − x) dt is clipped per axis so that k_i ∫ stays within
± `max_integral_acc` (anti-windup); it removes the steady offset a constant force or a misjudged vehicle leaves
behind a PD loop (Routh–Hurwitz with k_p, k_d: k_i < k_p k_d per axis). The heading integral (`yaw_integral_gain` k_ψ, clipped
so that k_ψ ∫ stays within ± `max_yaw_integral_rate`) does the same for the heading: a learned rate loop that
needs a steady yaw torque (rotor-drag imbalance, an out-of-family vehicle) otherwise holds a steady heading
error, with the proportional rate command 2/τ_yaw · ψ_e/2 standing against its rate-tracking offset. With `rate_feedforward` the body rates
of the reference's own motion are added, the differential-flatness feed-forward of Mellinger & Kumar (ICRA
2011): h = (j_d − (z_d·j_d) z_d)/‖a‖, Ω_ff = Rᵀ R_des (−h·y_d, h·x_d, ψ̇_d z_d·e3), with j_d the reference
jerk. Gains k_p (8, 8, 30) 1/s² (the original: 5 in x, y; chosen on the validation flights of
`policies.xadap.validate`, docs/xadap.md), k_d (4, 4, 9) 1/s and τ_rp 0.05 s as the original xadap; τ_yaw 0.3 s
(the original: 1 s); no heading integral by default (`python train/xadap.py --heading_integral K` trains and
deploys one). Everything is per unit mass, so the same loop serves every vehicle.

`TiltPrioritizedLoop` is the loop's settings and its stateless law; `OuterLoop` holds the filter and the
integral of a batch and is what both the training task (`policies.xadap.step.TaskObserver`) and the deployed
`XAdapController` run, so the commands a policy is trained on are those it flies with. No host syncs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from diffquad.control.filters import FirstOrderLowPass
from diffquad.core.constants import GRAVITY
from diffquad.core.rotation import (quat_conj, quat_mul, quat_rotate, quat_rotate_inverse, rotmat_to_quat, wrap_angle,
                                    yaw_from_quat)
from diffquad.core.state import QuadState
from policies.xadap.checks import require_number, require_numbers


@dataclass(frozen=True)
class TiltPrioritizedLoop:
    """Callable (state [B], ref FlatRef [B]) → (thrust_cmd [B] m/s², rate_cmd [B,3] rad/s body)."""

    kp: tuple[float, float, float] = (8.0, 8.0, 30.0)
    kd: tuple[float, float, float] = (4.0, 4.0, 9.0)
    tau_rp: float = 0.05
    tau_yaw: float = 0.3
    max_acc: float = 20.0
    min_vertical: float = 0.5 * GRAVITY
    rate_feedforward: bool = True
    integral_gain: tuple[float, float, float] = (4.0, 4.0, 20.0)
    max_integral_acc: float = 3.0
    drag_compensation: bool = True
    drag_filter_hz: float = 5.0
    yaw_integral_gain: float = 0.0
    max_yaw_integral_rate: float = 1.5

    def __post_init__(self) -> None:
        for name in ("tau_rp", "tau_yaw", "max_acc", "min_vertical", "max_integral_acc", "drag_filter_hz",
                     "max_yaw_integral_rate"):
            require_number(f"TiltPrioritizedLoop.{name}", getattr(self, name), positive=True)
        require_number("TiltPrioritizedLoop.yaw_integral_gain", self.yaw_integral_gain, unit="1/s²")
        if self.min_vertical >= self.max_acc:
            raise ValueError("TiltPrioritizedLoop.min_vertical must be below max_acc")
        for name in ("kp", "kd", "integral_gain"):
            require_numbers(f"TiltPrioritizedLoop.{name}", getattr(self, name), 3)

    def __call__(self, state: QuadState, ref, disturbance: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The PD law with the disturbance estimate d [B,3] (m/s², world) to cancel (None: 0); `OuterLoop`
        computes d from the filtered specific force and the integral."""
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
        k_rp = 2.0 / self.tau_rp
        rates = torch.stack((k_rp * (w * x - y * z) / c, k_rp * (w * y + x * z) / c, 2.0 / self.tau_yaw * z / c), -1)
        if self.rate_feedforward:
            h = ref.jerk - (ref.jerk * z_d).sum(-1, keepdim=True) * z_d
            h = h / thrust[:, None]
            w_ff = (-(h * y_d).sum(-1, keepdim=True) * x_d + (h * x_d).sum(-1, keepdim=True) * y_d
                    + (ref.yaw_rate * z_d[:, 2])[:, None] * z_d)  # world axes
            rates = rates + quat_rotate_inverse(state.quat, w_ff)
        return thrust, rates


class OuterLoop:
    """The stateful outer loop of a batch of B envs (module docstring): `loop` (a `TiltPrioritizedLoop`), the
    control period dt (s). `__call__(state, ref, specific_force [B,3] (m/s², body), fresh [B] bool)` advances
    the drag filter and the integral of every env by one period (an env with `fresh` set starts afresh: empty
    integral, filter at steady state) and returns the loop's (thrust_cmd [B], rate_cmd [B,3], the heading
    integral's rate added to Ω_z,cmd); `rows` (an
    index tensor) evaluates the loop on those envs only (the filter and integral still advance for all), and
    the commands returned are then of those rows. Differentiable; no host syncs."""

    def __init__(self, loop: TiltPrioritizedLoop, batch: int, dt: float, device=None, dtype=torch.float32) -> None:
        if not isinstance(loop, TiltPrioritizedLoop):
            raise ValueError(f"loop must be a TiltPrioritizedLoop, got {type(loop).__name__}")
        kw = {"device": device, "dtype": dtype}
        self.loop, self.dt = loop, float(dt)
        self.ki = torch.tensor(loop.integral_gain, **kw)
        self.use_integral = any(v > 0 for v in loop.integral_gain)
        self.limit = loop.max_integral_acc / self.ki.clamp_min(1e-9)  # anti-windup bound on ∫e (m s)
        self.integral = torch.zeros(batch, 3, **kw)  # ∫(x_d − x) dt (m s)
        self.filter = FirstOrderLowPass(loop.drag_filter_hz, dt, device, dtype)
        self.use_yaw_integral = loop.yaw_integral_gain > 0
        self.yaw_limit = loop.max_yaw_integral_rate / max(loop.yaw_integral_gain, 1e-9)  # bound on ∫ψ_e (rad s)
        self.yaw_integral = torch.zeros(batch, **kw)  # ∫wrap(ψ_d − ψ) dt (rad s)

    def disturbance(self, state: QuadState, ref, specific_force: Tensor, fresh: Tensor) -> Tensor | None:
        """Advance the filter and the integral one period; the disturbance estimate d [B,3] (None: neither)."""
        d = None
        if self.loop.drag_compensation:
            f = specific_force
            f_xy = torch.cat((f[:, :2], torch.zeros_like(f[:, 2:])), -1)
            self.filter.reset(fresh)
            d = self.filter(quat_rotate(state.quat, f_xy))
        if self.use_integral:
            e = ref.pos - state.pos
            acc = torch.where(fresh[:, None], torch.zeros_like(self.integral), self.integral) + self.dt * e
            self.integral = torch.minimum(torch.maximum(acc, -self.limit), self.limit)
            i_acc = self.ki * self.integral
            d = -i_acc if d is None else d - i_acc
        return d

    def yaw_rate_bias(self, state: QuadState, ref, fresh: Tensor) -> Tensor:
        """Advance the heading integral one period; its rate k_ψ ∫ψ_e [B] (rad/s) to add to Ω_z,cmd."""
        e = wrap_angle(ref.yaw - yaw_from_quat(state.quat))
        acc = torch.where(fresh, torch.zeros_like(self.yaw_integral), self.yaw_integral) + self.dt * e
        self.yaw_integral = acc.clamp(-self.yaw_limit, self.yaw_limit)
        return self.loop.yaw_integral_gain * self.yaw_integral

    def __call__(self, state: QuadState, ref, specific_force: Tensor, fresh: Tensor,
                 rows: Tensor | None = None) -> tuple[Tensor, Tensor]:
        d = self.disturbance(state, ref, specific_force, fresh)
        bias = self.yaw_rate_bias(state, ref, fresh) if self.use_yaw_integral else None
        if rows is None:
            thrust, rates = self.loop(state, ref, d)
        else:
            sub = QuadState.unchecked(*(t[rows] for t in state.as_tuple()))
            thrust, rates = self.loop(sub, ref[rows], None if d is None else d[rows])
            bias = None if bias is None else bias[rows]
        if bias is not None:
            rates = torch.cat((rates[:, :2], rates[:, 2:] + bias[:, None]), -1)
        return thrust, rates

    def state(self) -> tuple:
        """The per-env state (to restore rows with `restore`)."""
        return self.integral, self.yaw_integral, self.filter.state, self.filter._fresh

    def restore(self, saved: tuple, keep: Tensor) -> None:
        """Put back the `saved` state of the envs where the bool mask `keep` [B] is set."""
        self.integral = torch.where(keep[:, None], saved[0], self.integral)
        self.yaw_integral = torch.where(keep, saved[1], self.yaw_integral)
        self.filter.state, self.filter._fresh = restore_filter(saved[2:], (self.filter.state, self.filter._fresh), keep)

    def detach_(self) -> None:
        """Cut the autograd history of the integrals and the filter (a new back-propagation window)."""
        self.integral = self.integral.detach()
        self.yaw_integral = self.yaw_integral.detach()
        self.filter.detach_()


def restore_filter(saved: tuple, now: tuple, keep: Tensor) -> tuple:
    """A filter's (state, fresh) with the rows of `keep` [B] bool taken from `saved` (a filter not yet started
    before: `now` unchanged)."""
    if saved[0] is None or now[0] is None:
        return now
    mb = keep.reshape(-1, *([1] * (now[0].dim() - 1)))
    return torch.where(mb, saved[0], now[0]), torch.where(keep, saved[1], now[1])


__all__ = ["OuterLoop", "TiltPrioritizedLoop", "restore_filter"]
