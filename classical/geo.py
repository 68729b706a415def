"""`geo`: geometric tracking control on SE(3) (Lee, Leok, McClamroch, CDC 2010), batched and differentiable.

Conventions: world z up, gravity (0, 0, −g), body z along the thrust, R body → world, body rates Ω. The paper's
z-down equations become, with e_x = x − x_d, e_v = v − v_d (world):

    F_des = m (ẍ_d + g e3 − k_x∘e_x − k_v∘e_v) + D(v_d) + f_extra          desired rotor force (world, N)
    f     = F_des · R e3                                                     collective thrust (N)
    b3c   = F_des / ‖F_des‖,  R_c = [b1c b2c b3c] with heading ψ_d           (diffquad.control.flatness construction)
    e_R   = ½ (R_cᵀ R − Rᵀ R_c)^∨,   e_Ω = Ω − Rᵀ R_c Ω_c
    M     = −J (k_R∘e_R + k_Ω∘e_Ω) + Ω × JΩ − J ([Ω]× Rᵀ R_c Ω_c − Rᵀ R_c Ω̇_c) + M_extra

Gains are *normalised* by the reference model so the same numbers suit vehicles of any size: k_x (1/s²) and
k_v (1/s) are multiplied by the reference mass, k_R (1/s²) and k_Ω (1/s) by the reference inertia J (so for a
diagonal J the moment gains of Lee's paper are J_ii k_R,i and J_ii k_Ω,i).

Ω_c, Ω̇_c are analytic (no numerical differentiation): `diffquad.control.flatness.thrust_vector_attitude` of F_des with
the feed-forward derivatives Ḟ ≈ m x⃛_d + D(ẍ_d) and F̈ ≈ m x⁗_d + D(x⃛_d) (the derivatives of the feedback
terms and of f_extra are neglected, as is usual; at zero tracking error they are exact).

Linear-drag feed-forward: the reference model's planar drag is f_a = −diag(k_d) v_body, i.e. the world force
−R diag(k_d) Rᵀ v. The controller adds D(v_d) = R diag(k_d) Rᵀ v_d (with the current attitude R; for an
isotropic k_d this is exactly k_d v_d), so on the reference trajectory the modelled drag is compensated and
the tracking error dynamics is m ë = −m k_x e − (m k_v + D) ė: drag adds damping on the error only.

Output limiting (`ThrustMomentLimiter`, on by default, `saturation=False` to disable): before the command goes
to the harness's per-rotor clipping, the thrust is clamped to what the reference rotors can give (with a small
floor), raised or lowered if that makes room for the roll/pitch moment ("air mode"), and the roll/pitch and then
the yaw moment are scaled down until every rotor is inside its bounds. Feasible commands pass unchanged. On
aggressive random primitive chains this cut geo's mean RMSE from 1.1 m (frequent loss of control) to 0.10 m.

Heading construction (`heading`): "zyx" (default) builds R_c with exactly the commanded ZYX-Euler yaw ψ_d
(body x in the vertical plane of the heading, `thrust_vector_attitude`); "projection" is Lee's construction
as the paper's code writes it, b1c = the projection of (cos ψ_d, sin ψ_d, 0) onto the plane ⊥ b3c, whose
ZYX yaw differs from ψ_d by δ = atan2(−a b, 1 − a²), (a, b) = b3c in the heading frame (a second-order
effect of the tilt). It is built here as the "zyx" attitude for the heading ψ_d + δ, with δ̇, δ̈ from the
derivatives of b3c (so Ω_c, Ω̇_c stay analytic); the heading error it causes is what the paper's heading
errors of geo, geo-a, l1geo (and indi-a's SE3 outer loop) mostly measure.

All operations are batched torch ops without host syncs or in-place writes on tensors that may need grad;
`GeoController` works on any device and in float32/float64 (it follows the reference model's).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import torch
from torch import Tensor

from classical.gain_sets import PAPER
from diffquad.control.controller import THRUST_MOMENTS, Command, Observation
from diffquad.control.flatness import thrust_vector_attitude
from diffquad.control.gains import Gains, as_gains, gain
from diffquad.core.batch import env_mask, merge_envs
from diffquad.core.checks import check_dt
from diffquad.core.constants import GRAVITY
from diffquad.core.params import QuadParams
from diffquad.core.rotation import mtv, mv, quat_to_rotmat, vee


@dataclass(eq=False)
class GeoGains(Gains):
    """Gains of `GeoController`, per axis (position: world axes; attitude: body axes).

    kx (1/s²) and kv (1/s): position and velocity gains per unit reference mass; kR (1/s²) and kw (1/s):
    attitude and rate gains per unit reference inertia. Defaults tuned for `QuadParams.large_quad` at 100 Hz
    on circles, steps and 100 random motion-primitive chains: position ω_n = 4 rad/s, ζ ≈ 0.98 with the 0.83
    1/s of linear drag (no step overshoot); roll/pitch ω_n ≈ 14 rad/s, ζ ≈ 0.71; yaw ω_n ≈ 8.9 rad/s, ζ ≈ 0.67.

    The attitude loop trades tracking for delay robustness. Measured (`harness.delay_margin`, setting clean, e_th 0.5 m;
    RMSE on 50 random primitives, no disturbance):
        kR (roll/pitch, yaw), kw        circle delay margin   random RMSE
        (500, 150), (30, 18)            0.02 s                0.005 m
        (200, 80),  (20, 12)  default   0.04 s                0.009 m
        (80, 40),   (12, 8)             0.06 s                0.028 m
    The last row reproduces the paper's delay margin of geo on the circle (0.06 s) but lets geo-a overshoot a
    1 m step by 17 % with these position gains; the default is the middle ground (pass the last row with
    `--gains` to compare with the paper's latency figure).
    """

    kx: Tensor = gain(16.0, 16.0, 16.0)
    kv: Tensor = gain(7.0, 7.0, 7.0)
    kR: Tensor = gain(200.0, 200.0, 80.0)
    kw: Tensor = gain(20.0, 20.0, 12.0)

    SHAPES: ClassVar[dict[str, tuple[int, ...]]] = {"kx": (3,), "kv": (3,), "kR": (3,), "kw": (3,)}
    DOC: ClassVar[dict[str, str]] = {
        "kx": "position gain per unit mass, 1/s^2, world axes",
        "kv": "velocity gain per unit mass, 1/s, world axes",
        "kR": "attitude gain per unit inertia, 1/s^2, body axes",
        "kw": "body-rate gain per unit inertia, 1/s, body axes",
    }


#: the feedback gains a tuner moves by default (the subclasses add their own)
GEO_TUNED = ("kx", "kv", "kR", "kw")


class OuterLoop(NamedTuple):
    """Position loop output: thrust [B] N (F_des · R e3); R_des [B,3,3] commanded attitude R_c; omega_des
    [B,3] rad/s and omega_dot_des [B,3] rad/s² in the R_c frame (Lee's Ω_c, Ω̇_c); acc_cmd [B,3] m/s², world:
    F_des / m, the desired thrust acceleration (ẍ_d + g e3 + feedback + drag feed-forward / m + f_extra / m)."""

    thrust: Tensor
    R_des: Tensor
    omega_des: Tensor
    omega_dot_des: Tensor
    acc_cmd: Tensor


class AttitudeErrors(NamedTuple):
    """e_R [B,3], e_Ω [B,3] and the commanded rates/accelerations in the current body frame, Rᵀ R_c Ω_c and
    Rᵀ R_c Ω̇_c [B,3]."""

    e_R: Tensor
    e_w: Tensor
    omega_c_body: Tensor
    omega_dot_c_body: Tensor


class ThrustMomentLimiter:
    """Keeps a thrust/moment command inside what the reference model's rotors can produce, with priorities.

    The harness allocates u = G⁻¹ [f, M] and clips every rotor thrust to [u_min, u_max] of the reference model;
    clipping rotor by rotor can trade away thrust and roll/pitch authority for an unreachable yaw moment and
    loses control in aggressive manoeuvres. This limiter (all reference-model quantities, no host syncs):

    1. clamps the collective thrust to [floor, 0.999 · 4 u_max] with floor = max(4 u_min, min_thrust_ratio ·
       4 u_max) (a small floor keeps attitude authority when the commanded thrust would vanish, e.g. upside down);
    2. scales the roll/pitch moment by the largest s ∈ [0, 1] that keeps every rotor inside its bounds;
    3. then scales the yaw moment the same way on top of 1–2.

    Inside the bounds the command is returned unchanged (s = 1), so it does not alter nominal flight.
    Differentiable almost everywhere.
    """

    def __init__(self, reference: QuadParams, min_thrust_ratio: float = 0.05, air_mode: bool = True) -> None:
        self.air_mode = bool(air_mode)
        self.G_inv = reference.allocation_matrix_inv()  # [B,4,4]
        self.u_min, self.u_max = reference.rotor_thrust_limits()
        f_max = self.u_max.sum(-1)
        self.f_lo = torch.maximum(self.u_min.sum(-1), min_thrust_ratio * f_max)
        self.f_hi = 0.999 * f_max

    def _scale(self, base: Tensor, d: Tensor) -> Tensor:
        """Largest s ∈ [0,1] with u_min ≤ base + s d ≤ u_max for every rotor ([B,4] → [B])."""
        one = torch.ones_like(d)
        up = torch.where(d > 1e-12, (self.u_max - base) / d.clamp_min(1e-12), one)
        lo = torch.where(d < -1e-12, (self.u_min - base) / d.clamp_max(-1e-12), one)
        return torch.minimum(up, lo).amin(-1).clamp(0.0, 1.0)

    def _thrust_shift(self, u: Tensor, d0: Tensor) -> Tensor:
        """Thrust change δf [B] closest to 0 that brings u + d0 δf inside the rotor bounds (if none does, the
        midpoint of the conflicting limits)."""
        a = ((self.u_min - u) / d0).amax(-1)  # need δf ≥ a
        b = ((self.u_max - u) / d0).amin(-1)  # need δf ≤ b
        feasible = a <= b
        zero = torch.zeros_like(a)
        shift = torch.minimum(torch.maximum(zero, a), b)
        return torch.where(feasible, shift, 0.5 * (a + b))

    def __call__(self, thrust: Tensor, moments: Tensor) -> tuple[Tensor, Tensor]:
        f = torch.minimum(torch.maximum(thrust, self.f_lo), self.f_hi)
        Gi = self.G_inv
        d0 = Gi[..., 0]  # rotor thrusts per newton of collective thrust (> 0)
        u_rp = Gi[..., 1] * moments[..., 0:1] + Gi[..., 2] * moments[..., 1:2]
        if self.air_mode:
            df = self._thrust_shift(d0 * f.unsqueeze(-1) + u_rp, d0)
            f = torch.minimum(torch.maximum(f + df, self.f_lo), self.f_hi)
        u0 = d0 * f.unsqueeze(-1)
        s_rp = self._scale(u0, u_rp)
        u_y = Gi[..., 3] * moments[..., 2:3]
        s_y = self._scale(u0 + s_rp.unsqueeze(-1) * u_rp, u_y)
        scale = torch.stack((s_rp, s_rp, s_y), -1)
        return f, moments * scale


HEADINGS = ("zyx", "projection")
_E3 = torch.tensor((0.0, 0.0, 1.0))


def projection_heading(F: Tensor, F_dot: Tensor, F_ddot: Tensor, yaw: Tensor, yaw_rate: Tensor,
                       yaw_acc: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """ZYX yaw ψ + δ [B] (rad) and its first two time derivatives of Lee's projected b1c for the thrust vector
    F [B,3] (with Ḟ, F̈) and commanded heading ψ, ψ̇, ψ̈ [B] (see the module docstring)."""
    n = torch.linalg.vector_norm(F, dim=-1, keepdim=True).clamp_min(1e-9)
    z = F / n
    n_dot = (z * F_dot).sum(-1, keepdim=True)
    z_dot = (F_dot - n_dot * z) / n
    n_ddot = (z_dot * F_dot).sum(-1, keepdim=True) + (z * F_ddot).sum(-1, keepdim=True)
    z_ddot = (F_ddot - n_ddot * z - 2.0 * n_dot * z_dot) / n
    c, s, w, dw = torch.cos(yaw), torch.sin(yaw), yaw_rate, yaw_acc
    a, b = c * z[:, 0] + s * z[:, 1], -s * z[:, 0] + c * z[:, 1]  # b3c in the heading frame
    ax, bx = c * z_dot[:, 0] + s * z_dot[:, 1], -s * z_dot[:, 0] + c * z_dot[:, 1]
    a1, b1 = ax + w * b, bx - w * a
    a2 = c * z_ddot[:, 0] + s * z_ddot[:, 1] + w * bx + dw * b + w * b1
    b2 = -s * z_ddot[:, 0] + c * z_ddot[:, 1] - w * ax - dw * a - w * a1
    p, q = -a * b, 1.0 - a * a
    p1, q1 = -(a1 * b + a * b1), -2.0 * a * a1
    p2, q2 = -(a2 * b + 2.0 * a1 * b1 + a * b2), -2.0 * (a1 * a1 + a * a2)
    D = p * p + q * q
    N = q * p1 - p * q1
    d1 = N / D
    d2 = ((q * p2 - p * q2) * D - N * 2.0 * (p * p1 + q * q1)) / (D * D)
    return yaw + torch.atan2(p, q), yaw_rate + d1, yaw_acc + d2


class GeoController:
    """Lee et al. 2010 SE(3) controller (see the module docstring). Output level: thrust + moments.

    gains: `GeoGains` (or a dict / JSON path; None: defaults); dt: control period (s; unused by geo itself,
    used by the adaptive subclasses); device/dtype: where the gains are kept until `reset`, which moves them to
    the reference model's device and dtype. `drag_feedforward`: add the reference model's linear drag
    feed-forward (default True). `saturation`: pass the output through `ThrustMomentLimiter` (default True;
    `outer_loop` / `attitude_moments` are never limited) with `min_thrust_ratio` and `air_mode`. `heading`:
    "zyx" (default) or "projection" (Lee's b1c, as the paper's code; module docstring). `feedback_derivatives`
    (default False): Ω_c, Ω̇_c from the full Ḟ, F̈ of Lee et al. including the feedback terms, Ḟ = m (x⃛_d −
    k_x e_v − k_v ė_v), F̈ = m (x⁗_d − k_x ė_v − k_v ë_v), with the model's ė_v = f b3/m − g e3 − ẍ_d and
    ë_v = ḟ b3/m + f ḃ3/m − x⃛_d, ḃ3 = R (Ω × e3) (as the paper's code); by default only the feed-forward.
    """

    name = "geo"
    registry_order: ClassVar[int] = 10
    output_level = THRUST_MOMENTS
    gains_class: ClassVar[type[Gains]] = GeoGains
    gain_sets: ClassVar[dict[str, dict]] = {"paper": PAPER["geo"]}
    option_sets: ClassVar[dict[str, dict]] = {"paper": {"heading": "projection", "feedback_derivatives": True}}
    tuned_gains: ClassVar[tuple[str, ...]] = GEO_TUNED

    def __init__(self, gains: GeoGains | None = None, dt: float = 0.01, device="cpu", dtype=torch.float32,
                 drag_feedforward: bool = True, saturation: bool = True, min_thrust_ratio: float = 0.05,
                 air_mode: bool = True, heading: str = "zyx", feedback_derivatives: bool = False) -> None:
        check_dt(dt)
        if heading not in HEADINGS:
            raise ValueError(f"heading must be one of {HEADINGS}, got {heading!r}")
        self.heading = heading
        self.feedback_derivatives = bool(feedback_derivatives)
        self.gains = as_gains(self.gains_class, gains).to(device=device, dtype=dtype)
        self.dt = float(dt)
        self.device = torch.device(device)
        self.dtype = dtype
        self.drag_feedforward = bool(drag_feedforward)
        self.saturation = bool(saturation)
        self.min_thrust_ratio = float(min_thrust_ratio)
        self.air_mode = bool(air_mode)
        self.limiter: ThrustMomentLimiter | None = None
        self.batch_size: int | None = None
        self._mask_all: Tensor | None = None
        self.mass = self.inertia = self.drag = None

    # ------------------------------------------------------------------ set-up
    def reset(self, reference_params: QuadParams, env_ids=None) -> None:
        """Take the reference model [B] (the full batch) for the given envs (None: all)."""
        p = reference_params
        B = p.batch_size
        self.device, self.dtype = p.device, p.dtype
        if self.batch_size != B:
            env_ids = None  # a new batch: everything restarts
        self.batch_size = B
        self.gains.check_batch(B)
        self._g = self.gains.to(device=p.device, dtype=p.dtype)
        mask = env_mask(env_ids, B, p.device)
        self.mass = merge_envs(mask, p.mass, self.mass if env_ids is not None else None)
        self.inertia = merge_envs(mask, p.inertia, self.inertia if env_ids is not None else None)
        self.drag = merge_envs(mask, p.drag, self.drag if env_ids is not None else None)
        self.limiter = ThrustMomentLimiter(p, self.min_thrust_ratio, self.air_mode) if self.saturation else None
        self._reset_states(mask, env_ids is None)

    def _reset_states(self, mask: Tensor, all_envs: bool) -> None:
        """Hook for subclasses with internal states."""

    def _require_reset(self) -> None:
        if self.mass is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(reference_params) before using the controller")

    # ------------------------------------------------------------------ control law
    def _drag_world(self, R: Tensor, v: Tensor) -> Tensor:
        """R diag(k_d) Rᵀ v: the (negated) world-frame linear drag of the reference model at velocity v."""
        return mv(R, self.drag * mtv(R, v))

    def outer_loop(self, obs: Observation, ref, extra_force: Tensor | None = None) -> OuterLoop:
        """Position loop: desired force, thrust, commanded attitude R_c and analytic Ω_c, Ω̇_c.

        extra_force [B,3] (world, N) is added to the desired force F_des (e.g. minus an estimated disturbance).
        """
        self._require_reset()
        s = obs.state
        g = self._g
        R = quat_to_rotmat(s.quat)
        m = self.mass.unsqueeze(-1)
        e_x = s.pos - ref.pos
        e_v = s.vel - ref.vel
        ge3 = torch.zeros_like(e_x)
        ge3 = ge3 + torch.tensor((0.0, 0.0, GRAVITY), dtype=e_x.dtype, device=e_x.device)
        F = m * (ref.acc + ge3 - g.kx * e_x - g.kv * e_v)
        F_dot = m * ref.jerk
        F_ddot = m * ref.snap
        if self.feedback_derivatives:  # Lee et al.'s Ḟ, F̈ with the feedback terms (the model's ė_v, ë_v)
            b3 = R[..., :, 2]
            f = (F * b3).sum(-1, keepdim=True)
            b3_dot = mv(R, torch.linalg.cross(s.omega, torch.zeros_like(b3) + _E3.to(b3), dim=-1))
            ev_dot = f / m * b3 - ge3 - ref.acc
            F_dot = m * (ref.jerk - g.kx * e_v - g.kv * ev_dot)
            f_dot = (F_dot * b3).sum(-1, keepdim=True) + (F * b3_dot).sum(-1, keepdim=True)
            ev_ddot = f_dot / m * b3 + f / m * b3_dot - ref.jerk
            F_ddot = m * (ref.snap - g.kx * ev_dot - g.kv * ev_ddot)
        if self.drag_feedforward:
            F = F + self._drag_world(R, ref.vel)
            F_dot = F_dot + self._drag_world(R, ref.acc)
            F_ddot = F_ddot + self._drag_world(R, ref.jerk)
        if extra_force is not None:
            F = F + extra_force
        yaw = (ref.yaw, ref.yaw_rate, ref.yaw_acc)
        if self.heading == "projection":
            yaw = projection_heading(F, F_dot, F_ddot, *yaw)
        att = thrust_vector_attitude(F, F_dot, F_ddot, *yaw)
        thrust = (F * R[..., :, 2]).sum(-1)
        return OuterLoop(thrust, att.R, att.omega, att.omega_dot, F / m)

    def attitude_errors(self, obs: Observation, outer: OuterLoop) -> AttitudeErrors:
        """Lee's e_R, e_Ω and the commanded rates expressed in the current body frame."""
        s = obs.state
        R = quat_to_rotmat(s.quat)
        Rc = outer.R_des
        RtRc = R.transpose(-1, -2) @ Rc
        e_R = 0.5 * vee(RtRc.transpose(-1, -2) - RtRc)  # ½ (R_cᵀ R − Rᵀ R_c)^∨
        wc_b = mv(RtRc, outer.omega_des)
        dwc_b = mv(RtRc, outer.omega_dot_des)
        return AttitudeErrors(e_R, s.omega - wc_b, wc_b, dwc_b)

    def attitude_moments(self, obs: Observation, outer: OuterLoop, extra_moment: Tensor | None = None,
                         errors: AttitudeErrors | None = None) -> Tensor:
        """Body moments [B,3] (N m) tracking `outer`'s R_c, Ω_c, Ω̇_c; `extra_moment` [B,3] (body, N m) added."""
        self._require_reset()
        g = self._g
        err = errors if errors is not None else self.attitude_errors(obs, outer)
        w = obs.state.omega
        J = self.inertia
        Jw = mv(J, w)
        inner = -g.kR * err.e_R - g.kw * err.e_w - (torch.linalg.cross(w, err.omega_c_body, dim=-1)
                                                      - err.omega_dot_c_body)
        M = mv(J, inner) + torch.linalg.cross(w, Jw, dim=-1)
        if extra_moment is not None:
            M = M + extra_moment
        return M

    def limit(self, thrust: Tensor, moments: Tensor) -> tuple[Tensor, Tensor]:
        """The command after `ThrustMomentLimiter` (unchanged when `saturation` is off)."""
        if self.limiter is None:
            return thrust, moments
        return self.limiter(thrust, moments)

    def __call__(self, obs: Observation, ref) -> Command:
        outer = self.outer_loop(obs, ref)
        f, M = self.limit(outer.thrust, self.attitude_moments(obs, outer))
        return Command(thrust=f, moments=M)


__all__ = ["AttitudeErrors", "GeoController", "GeoGains", "OuterLoop", "ThrustMomentLimiter"]
