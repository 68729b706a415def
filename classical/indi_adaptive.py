"""`indi-a`: incremental nonlinear dynamic inversion with adaptive control effectiveness.

Inner loop after Tal & Karaman (IEEE TCST 2021, "Accurate tracking of aggressive quadrotor trajectories using
incremental nonlinear dynamic inversion and differential flatness"), effectiveness adaptation after Smeur,
Chu, de Croon (JGCD 2016, "Adaptive incremental nonlinear dynamic inversion for attitude control of micro air
vehicles"). Equations as implemented (world z up, body z along the thrust, R body → world):

Model. Input u = ω²/ω_h² ∈ ℝ⁴ (squared rotor speeds normalised by the reference hover speed); outputs the
specific thrust f_T (m/s², along body z) and the body angular acceleration Ω̇ (rad/s²):
(f_T, Ω̇ + J⁻¹ Ω × JΩ) = G u + d, d slowly varying (external wrench, unmodelled aerodynamics), with the
reference model's nominal effectiveness

    G₀ = diag(1/m, J⁻¹) · A · diag(k_eff,i k_t) · ω_h²        (A: allocation matrix, (T, τ) per rotor thrust).

Signals (subscript F: through the *same* second-order Butterworth low-pass, `diffquad.control.filters`, cutoff
`filter_cutoff`, so all delays match), at control instant k:
  p = R (f + k_d∘Rᵀv / m)           world specific force less the reference model's linear drag (accelerometer);
  q_i = R e3 u_i                    world thrust direction of each rotor, [B,3,4] (so p = q G₀,row0 + d/m);
  α = (Ω_k − Ω_{k−1})/dt + J⁻¹ Ω̄ × JΩ̄,  Ω̄ = (Ω_k + Ω_{k−1})/2   gyro, centred at k − ½, gyroscopic term removed;
  ū = mean of u over (k − 1, k]     from the measured speeds at both ends, exact for a first-order motor
                                     (reference τ_m) under a constant command, so ū and α refer to the same
                                     interval.
Outer loop: `classical.geo.GeoController.outer_loop` with the measured force disturbance beyond the modelled
drag (geo feeds the modelled drag forward itself) cancelled:

    Δ̂ = m (p_F − q_F G_row0)  (world, N),        extra_force = −Δ̂

(Tal & Karaman's τ_c = τ_f + a_ref − a_f written as a force estimate; world axes, so a constant world force is
estimated without the lag of rotating a filtered body-frame signal). Geo returns F_des, R_c, Ω_c, Ω̇_c.

Inner loop (INDI): with e_Ω = Ω − RᵀR_cΩ_c (`GeoController.attitude_errors`) and the quaternion attitude
error e_q = 2 sgn(w) vec(q_c⁻¹ ⊗ q) (equal to Lee's e_R to first order; unlike e_R it does not vanish as
the error approaches 180°, which otherwise loses vehicles that yaw around in aggressive flight),

    α_cmd = −k_R∘e_q − k_Ω∘e_Ω − (Ω × RᵀR_cΩ_c − RᵀR_cΩ̇_c)       (= Ω̇_des + k_Ω(Ω_des − Ω) + attitude term)
    thrust row:   G_row0 u_cmd = F_des · R e3 / m                 (the disturbance is already in F_des)
    angular rows: G_rows1..3 u_cmd = G_rows1..3 ū_F + (α_cmd + J⁻¹ Ω × JΩ − α_F)        (the increment)

solved with priorities when the rotors saturate (`prioritized_inverse`: thrust clamped, air-mode thrust
shift, roll/pitch scaled, then yaw scaled; exactly G⁻¹ inside the limits), ω_cmd = ω_h √u_cmd within the
reference model's [ω_min, ω_max]. With an exact G the angular rows reduce to G u_cmd = α_cmd + J⁻¹Ω×JΩ − d_F:
the attitude loop is not slowed by the filter, only the disturbance estimate is delayed by it.

Adaptation (Smeur et al. 2016, normalised-LMS form) on the increments of the filtered signals over one sample
(Δx = x_F,k − x_F,k−1; constant offsets such as a constant world force or body torque cancel):

    thrust row (world axes):  e = Σ_i G_0i Δq_i − Δp,   G_row0 ← G_row0 − μ_0 Δqᵀ e / (ε + ‖Δq‖²)
    angular rows:             e = G_1:3 Δū − Δα,        G_1:3 ← G_1:3 − diag(μ_1:3) e Δūᵀ / (ε + ‖Δū‖²)

(μ = `lms_rate`), then every entry's ratio G_ij / G₀,ij is clamped to [`eff_min`, `eff_max`] (signs kept).
For the X configuration with a centred COM, G₀ = D H with D a positive row scaling and H a ±1 matrix with
HᵀH = 4I; G = D (H + H∘E) with |E_ij| ≤ δ = max(1 − eff_min, eff_max − 1) < ½ gives ‖H∘E‖₂ ≤ ‖E‖_F ≤ 4δ <
2 = σ_min(H): G stays invertible (`validate` enforces δ < ½). `effectiveness()` is the mean over the thrust,
roll and pitch rows of G_ij / G₀,ij, per rotor. `lms_rate = 0` turns the adaptation off (plain INDI).

Options (the paper's code made other design choices; defaults are this project's):
  `outer_loop="geo"` (default) as above; `"se3"`: RotorPy's SE3Control outer loop as the paper's code uses it:
  F_des without the disturbance estimate, commanded rates Ω_c = (0, 0, ψ̇_d), Ω̇_c = 0 (no flatness
  feed-forward), and an incremental thrust row G_row0 u_cmd = G_row0 ū_F + F_des·R e3 / m − ‖p_F‖ (the
  measured specific force closes the thrust loop instead of the force estimate).
  `filtered="all"` (default): every INDI signal through the Butterworth filter; `"rotor_speeds"`: only the
  rotor-speed signal ū (the paper's code filters the rotor speeds only; gyro differences and the
  accelerometer are used raw). `heading`: the outer loop's heading construction (`classical.geo`; RotorPy's
  SE3Control uses Lee's "projection").

All batched torch ops, no host syncs in `__call__` (`solve`/`inv` via the `_ex` variants), differentiable
(the state keeps its autograd history; `detach_()` cuts it). `reset(reference, env_ids)` re-initialises only
those envs' filters, previous samples, estimates and geo.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from classical.gain_sets import PAPER
from classical.geo import GEO_TUNED, GeoController, GeoGains
from diffquad.control.controller import ROTOR_SPEEDS, Command, Observation
from diffquad.control.filters import ButterworthLowPass
from diffquad.control.gains import as_gains, gain
from diffquad.core.batch import env_mask, merge_envs
from diffquad.core.checks import check_dt
from diffquad.core.dynamics import inv3
from diffquad.core.params import QuadParams
from diffquad.core.rotation import mtv, mv, quat_conj, quat_mul, quat_to_rotmat, rotmat_to_quat
from diffquad.optim.params import Logit


@dataclass(eq=False)
class INDIAdaptiveGains(GeoGains):
    """Gains/config of `INDIAdaptiveController` (JSON round trip via `to_json` / `from_json`).

    kx (1/s²), kv (1/s): position/velocity gains per unit mass of geo's outer loop (world axes).
    kR (1/s²), kw (1/s): attitude and body-rate gains of the INDI angular-acceleration command (body axes).
    filter_cutoff (Hz): cutoff of the Butterworth low-pass applied to every INDI signal (one number).
    lms_rate (4,): normalised-LMS step per output row (thrust, roll, pitch, yaw), in [0, 1]; 0 = no adaptation.
    lms_eps (): regulariser ε of the normalisation, in (normalised input)², avoids division by zero.
    eff_min, eff_max (): bounds of the entry ratios G/G₀ (must satisfy 1 − eff_min < ½ and eff_max − 1 < ½).

    Defaults (for `QuadParams.large_quad` at 100 Hz): kx 25, kv 9 (position ω_n = 5 rad/s, ζ ≈ 0.9 plus drag;
    best of a small sweep on 100 random primitives); kR (300, 300, 100), kw (30, 30, 18) (attitude ω_n ≈ 17
    rad/s roll/pitch, 10 rad/s yaw, about critically damped; the motor lag τ_m = 10 ms and the 10 ms period
    bound the bandwidth); filter_cutoff 20 Hz (0.4 × Nyquist; with noise-free sensors the result hardly
    depends on it, lower it with noisy sensors); lms_rate (0.05, 0.05, 0.05, 0.01) (yaw is weakly excited);
    lms_eps 1e-8; eff_min 0.55, eff_max 1.45. Caveat: with sensor noise the closed-loop LMS estimate is
    biased (rotor-speed noise pulls it down, gyro noise up, by up to ~20–30 % over 10 s at 5 rad/s / 0.01
    rad/s); tracking stays good because INDI itself tolerates effectiveness errors, but for noisy sensors use
    smaller lms_rate.
    """

    kx: Tensor = gain(25.0, 25.0, 25.0)  # noqa: RUF009
    kv: Tensor = gain(9.0, 9.0, 9.0)  # noqa: RUF009
    kR: Tensor = gain(300.0, 300.0, 100.0)  # noqa: RUF009
    kw: Tensor = gain(30.0, 30.0, 18.0)  # noqa: RUF009
    filter_cutoff: Tensor = gain(20.0)  # noqa: RUF009
    lms_rate: Tensor = gain(0.05, 0.05, 0.05, 0.01)  # noqa: RUF009
    lms_eps: Tensor = gain(1e-8)  # noqa: RUF009
    eff_min: Tensor = gain(0.55)  # noqa: RUF009
    eff_max: Tensor = gain(1.45)  # noqa: RUF009

    SHAPES: ClassVar[dict[str, tuple[int, ...]]] = {
        **GeoGains.SHAPES, "filter_cutoff": (), "lms_rate": (4,), "lms_eps": (), "eff_min": (), "eff_max": (),
    }
    POSITIVE: ClassVar[frozenset[str]] = frozenset({"filter_cutoff", "lms_eps", "eff_min", "eff_max"})
    DOC: ClassVar[dict[str, str]] = {
        **GeoGains.DOC,
        "kR": "INDI attitude gain, 1/s^2 (angular acceleration per rad), body axes",
        "kw": "INDI body-rate gain, 1/s, body axes",
        "filter_cutoff": "Butterworth cutoff of every INDI signal, Hz",
        "lms_rate": "normalised-LMS step per output row (thrust, roll, pitch, yaw), 0..1",
        "lms_eps": "normalisation regulariser, (normalised rotor speed squared)^2",
        "eff_min": "lower bound of G/G0 entry ratios (> 0.5)",
        "eff_max": "upper bound of G/G0 entry ratios (< 1.5)",
    }

    def validate(self) -> INDIAdaptiveGains:
        super().validate()
        name = type(self).__name__
        if self.filter_cutoff.dim() != 0:
            raise ValueError(f"{name}.filter_cutoff must be one number (shape ()), got {tuple(self.filter_cutoff.shape)}")
        lo, hi, mu = self.eff_min.detach(), self.eff_max.detach(), self.lms_rate.detach()
        if not bool((lo > 0.5).all() and (lo <= 1).all()):
            raise ValueError(f"{name}.eff_min must be in (0.5, 1] to keep G invertible, got {lo.tolist()}")
        if not bool((hi < 1.5).all() and (hi >= 1).all()):
            raise ValueError(f"{name}.eff_max must be in [1, 1.5) to keep G invertible, got {hi.tolist()}")
        if not bool((mu <= 1).all()):
            raise ValueError(f"{name}.lms_rate must be in [0, 1], got {mu.tolist()}")
        return self


def nominal_effectiveness(p: QuadParams) -> tuple[Tensor, Tensor]:
    """(G₀ [B,4,4], ω_h² [B]): ν = (f_z, Ω̇) per unit normalised squared rotor speed u = ω²/ω_h²."""
    w_h2 = p.hover_omega() ** 2
    A = p.allocation_matrix()  # (T, τ) per rotor thrust, moment arms about the COM
    kt = p.motor_eff * p.k_thrust[:, None]  # N per (rad/s)², what the reference model believes
    Jinv = inv3(p.inertia)
    top = A[:, :1, :] / p.mass[:, None, None]
    bottom = Jinv @ A[:, 1:, :]
    G = torch.cat((top, bottom), -2) * (kt * w_h2[:, None])[:, None, :]
    return G, w_h2


#: `INDIAdaptiveController(outer_loop=...)` and `(filtered=...)` choices (see the module docstring)
OUTER_LOOPS = ("geo", "se3")
FILTERED_SIGNALS = ("all", "rotor_speeds")


class INDIAdaptiveController:
    """Adaptive INDI controller (see the module docstring); output level: rotor speeds.

    gains: `INDIAdaptiveGains` (or a dict / JSON path; None: defaults); dt: control period (s; the filters and
    finite differences use it: it must match the simulator's); device/dtype: where the gains are kept until
    `reset` moves everything to the reference model's device and dtype.
    State after `reset`: `G` [B,4,4] effectiveness estimate, `G0` [B,4,4] nominal, `effectiveness()` [B,4],
    `disturbance` [B,3] the last force estimate Δ̂ (world, N, beyond the modelled drag).
    """

    name = "indi-a"
    registry_order: ClassVar[int] = 40
    output_level = ROTOR_SPEEDS
    gains_class: ClassVar[type] = INDIAdaptiveGains
    gain_sets: ClassVar[dict[str, dict]] = {"paper": PAPER["indi-a"]}
    option_sets: ClassVar[dict[str, dict]] = {
        "paper": {"outer_loop": "se3", "filtered": "rotor_speeds", "heading": "projection"}}
    #: geo's feedback gains plus the LMS rates (a rate in (0, 1): tuned through a logit)
    tuned_gains: ClassVar[tuple[str, ...]] = (*GEO_TUNED, "lms_rate")
    gain_transforms: ClassVar[dict[str, Logit]] = {"lms_rate": Logit(0.0, 1.0)}
    #: the tuner's robust objective for indi-a (docs/tuning.md, "A controller's own defaults"): a tenth of each
    #: batch nominal, the only trials whose heading is weighed (chosen on the tuner's tune-validation stream)
    robust_defaults: ClassVar[dict[str, float]] = {"robust_nominal_share": 0.1}

    def __init__(self, gains: INDIAdaptiveGains | None = None, dt: float = 0.01, device="cpu",
                 dtype=torch.float32, min_thrust_ratio: float = 0.05, air_mode: bool = True,
                 outer_loop: str = "geo", filtered: str = "all", heading: str = "zyx") -> None:
        check_dt(dt)
        if outer_loop not in OUTER_LOOPS:
            raise ValueError(f"outer_loop must be one of {OUTER_LOOPS}, got {outer_loop!r}")
        if filtered not in FILTERED_SIGNALS:
            raise ValueError(f"filtered must be one of {FILTERED_SIGNALS}, got {filtered!r}")
        self.outer_mode, self.filtered = outer_loop, filtered
        self.gains = as_gains(self.gains_class, gains).to(device=device, dtype=dtype)
        self.dt = float(dt)
        self.device, self.dtype = torch.device(device), dtype
        self.min_thrust_ratio, self.air_mode = float(min_thrust_ratio), bool(air_mode)
        self.geo = GeoController(self.gains, dt=dt, device=device, dtype=dtype, drag_feedforward=True,
                                 heading=heading)
        self.filter = ButterworthLowPass(float(self.gains.filter_cutoff.detach()), self.dt, device=device, dtype=dtype)
        self.batch_size: int | None = None
        self.G = self.G0 = self.w_h2 = None

    # ------------------------------------------------------------------ set-up
    def reset(self, reference_params: QuadParams, env_ids=None) -> None:
        """Take the reference model [B] (the full batch); re-initialise the given envs (None: all): geo, the
        filters (they restart at steady state on the next sample), the effectiveness estimate (G ← G₀)."""
        p = reference_params
        B = p.batch_size
        if self.batch_size != B:
            env_ids = None
        self.batch_size = B
        self.device, self.dtype = p.device, p.dtype
        self.gains.check_batch(B)
        self._g = self.gains.to(device=p.device, dtype=p.dtype)
        self.geo.reset(p, env_ids)
        mask = env_mask(env_ids, B, p.device)
        keep = env_ids is not None

        def merge(name: str, value: Tensor) -> None:
            setattr(self, name, merge_envs(mask, value, getattr(self, name, None) if keep else None))

        G0, w_h2 = nominal_effectiveness(p)
        merge("G0", G0)
        merge("G", G0)
        merge("w_h2", w_h2)
        merge("mass", p.mass)
        merge("drag", p.drag)
        merge("inertia", p.inertia)
        merge("inertia_inv", inv3(p.inertia))
        merge("motor_decay", torch.exp(-self.dt / p.tau_motor))  # e^{−dt/τ_m} of the reference motors
        merge("u_min", p.omega_min**2 / w_h2)
        merge("u_max", p.omega_max**2 / w_h2)
        if keep:
            self.filter.reset(mask)
            self._fresh = self._fresh | mask
        else:
            self.filter.reset()
            self._fresh = torch.ones(B, dtype=torch.bool, device=p.device)
            z3 = torch.zeros(B, 3, device=p.device, dtype=p.dtype)
            z4 = torch.zeros(B, 4, device=p.device, dtype=p.dtype)
            self._prev_raw = (z3, z4)  # Ω, ω of the previous sample
            self._prev_F = (z3, torch.zeros(B, 3, 4, device=p.device, dtype=p.dtype), z3, z4)  # p, q, α, ū
            self.disturbance = z3

    def _require_reset(self) -> None:
        if self.G is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(reference_params) before using the controller")

    def effectiveness(self) -> Tensor:
        """Estimated per-rotor effectiveness [B,4]: mean of G/G₀ over the thrust, roll and pitch rows."""
        self._require_reset()
        return (self.G / self.G0)[:, :3, :].mean(-2)

    def detach_(self) -> INDIAdaptiveController:
        """Cut the autograd history of the internal state (filters, previous samples, estimate)."""
        self.filter.detach_()
        self.G = self.G.detach()
        self.disturbance = self.disturbance.detach()
        self._prev_raw = tuple(t.detach() for t in self._prev_raw)
        self._prev_F = tuple(t.detach() for t in self._prev_F)
        return self

    # ------------------------------------------------------------------ signals
    def _interval_mean_u(self, w0: Tensor, w1: Tensor) -> Tensor:
        """Mean of ω²/ω_h² over the last period for a first-order motor (reference τ_m) under a constant
        command, from the measured speeds at its ends: ω(t) = c + a e^{−t/τ}, a = (ω₀ − ω₁)/(1 − e)."""
        e = self.motor_decay[:, None]
        tau_dt = -1.0 / torch.log(e)  # τ/dt
        a = (w0 - w1) / (1.0 - e)
        c = w1 - a * e
        k1 = tau_dt * (1.0 - e)
        k2 = 0.5 * tau_dt * (1.0 - e * e)
        return (c * c + 2.0 * c * a * k1 + a * a * k2) / self.w_h2[:, None]

    def _filtered(self, obs: Observation, R: Tensor):
        """Filtered world specific force p_F [B,3] (modelled drag removed), per-rotor world thrust directions
        q_F [B,3,4] (R e3 u_i), corrected angular acceleration α_F [B,3] and interval-mean ū_F [B,4]."""
        s = obs.state
        # specific force less the reference model's linear drag (−k_d∘v_b/m): thrust + unmodelled forces
        f = obs.specific_force + self.drag * mtv(R, s.vel) / self.mass[:, None]
        w, rot = s.omega, obs.rotor_speeds
        fresh = self._fresh[:, None]
        w0, rot0 = (torch.where(fresh, x, x0) for x, x0 in zip((w, rot), self._prev_raw))
        self._prev_raw = (w, rot)
        u = rot**2 / self.w_h2[:, None]
        p = mv(R, f)
        q = R[:, :, 2:3] * u[:, None, :]
        # angular acceleration over the period (centred at k − ½) less the modelled gyroscopic term
        wm = 0.5 * (w + w0)
        alpha = (w - w0) / self.dt + mv(self.inertia_inv, torch.linalg.cross(wm, mv(self.inertia, wm), dim=-1))
        ubar = self._interval_mean_u(rot0, rot)
        B = p.shape[0]
        if self.filtered == "rotor_speeds":
            return p, q, alpha, self.filter(ubar)
        y = self.filter(torch.cat((p, q.reshape(B, 12), alpha, ubar), -1))
        return y[:, :3], y[:, 3:15].reshape(B, 3, 4), y[:, 15:18], y[:, 18:]

    def _adapt(self, p_F: Tensor, q_F: Tensor, a_F: Tensor, u_F: Tensor) -> None:
        """Normalised-LMS step on the increments of the filtered signals (thrust row in world axes)."""
        g = self._g
        fresh = self._fresh
        prev = tuple(torch.where(fresh.reshape(-1, *([1] * (x.dim() - 1))), x, x0)
                     for x, x0 in zip((p_F, q_F, a_F, u_F), self._prev_F))
        self._prev_F = (p_F, q_F, a_F, u_F)
        dp, dq, da, du = (x - x0 for x, x0 in zip((p_F, q_F, a_F, u_F), prev))
        mu = g.lms_rate.expand(p_F.shape[0], 4) if g.lms_rate.dim() == 1 else g.lms_rate
        # thrust row: world specific-force increment Δp = Σ_i G_0i Δq_i (constant world forces cancel)
        e_t = mv(dq, self.G[:, 0, :]) - dp  # [B,3]
        step_t = mu[:, :1] * mtv(dq, e_t) / (g.lms_eps + (dq * dq).sum((-1, -2))[:, None])  # [B,4]
        # angular rows: Δα = G_1:3 Δū
        e_a = mv(self.G[:, 1:, :], du) - da  # [B,3]
        step_a = (mu[:, 1:] * e_a)[:, :, None] * du[:, None, :] / (g.lms_eps + (du * du).sum(-1))[:, None, None]
        G = self.G - torch.cat((step_t[:, None, :], step_a), -2)
        ratio = (G / self.G0).clamp(g.eff_min.reshape(-1, 1, 1), g.eff_max.reshape(-1, 1, 1))
        self.G = ratio * self.G0

    # ------------------------------------------------------------------ control law
    def __call__(self, obs: Observation, ref) -> Command:
        self._require_reset()
        g = self._g
        s = obs.state
        R = quat_to_rotmat(s.quat)
        p_F, q_F, a_F, u_F = self._filtered(obs, R)
        self._adapt(p_F, q_F, a_F, u_F)
        self._fresh = torch.zeros_like(self._fresh)

        # outer loop with the measured force disturbance (beyond the modelled drag) cancelled
        m = self.mass[:, None]
        self.disturbance = m * (p_F - mv(q_F, self.G[:, 0, :]))
        if self.outer_mode == "se3":
            outer = self.geo.outer_loop(obs, ref)
            zero = torch.zeros_like(outer.omega_des)
            w_c = torch.cat((zero[:, :2], ref.yaw_rate[:, None].to(zero.dtype)), -1)
            outer = outer._replace(omega_des=w_c, omega_dot_des=zero)
            thrust_sp = (self.G[:, 0, :] * u_F).sum(-1) + outer.thrust / self.mass - p_F.norm(dim=-1)
        else:
            outer = self.geo.outer_loop(obs, ref, extra_force=-self.disturbance)
            thrust_sp = outer.thrust / self.mass

        # inner loop: angular-acceleration command and the INDI increment
        err = self.geo.attitude_errors(obs, outer)
        w = s.omega
        # attitude error from the error quaternion q_c⁻¹ ⊗ q (= 2 sin(θ/2) along the axis, θ ∈ [0, π]): the
        # same as Lee's e_R to first order, but it does not vanish as the error approaches 180°
        q_e = quat_mul(quat_conj(rotmat_to_quat(outer.R_des)), s.quat)
        e_att = 2.0 * torch.where(q_e[:, :1] < 0, -q_e[:, 1:], q_e[:, 1:])
        alpha = -g.kR * e_att - g.kw * err.e_w - (torch.linalg.cross(w, err.omega_c_body, dim=-1)
                                                    - err.omega_dot_c_body)
        gyro = mv(self.inertia_inv, torch.linalg.cross(w, mv(self.inertia, w), dim=-1))
        rhs_att = mv(self.G[:, 1:, :], u_F) + alpha + gyro - a_F
        u_cmd = prioritized_inverse(self.G, thrust_sp, rhs_att, self.u_min, self.u_max,
                                    self.min_thrust_ratio, self.air_mode)
        u_floor = torch.maximum(self.u_min, 1e-6 * self.u_max)
        u_cmd = torch.minimum(torch.maximum(u_cmd, u_floor[:, None]), self.u_max[:, None])
        return Command(rotor_speeds=torch.sqrt(u_cmd * self.w_h2[:, None]))


def _max_step(base: Tensor, d: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """Largest s ∈ [0, 1] with lo ≤ base + s d ≤ hi for every rotor ([B,4] → [B])."""
    one = torch.ones_like(d)
    up = torch.where(d > 1e-12, (hi - base) / d.clamp_min(1e-12), one)
    dn = torch.where(d < -1e-12, (lo - base) / d.clamp_max(-1e-12), one)
    return torch.minimum(up, dn).amin(-1).clamp(0.0, 1.0)


def prioritized_inverse(G: Tensor, thrust: Tensor, att: Tensor, u_min: Tensor, u_max: Tensor,
                        min_thrust_ratio: float = 0.05, air_mode: bool = True) -> Tensor:
    """Inputs u [B,4] with G u = (thrust, att) where the rotor bounds [u_min, u_max] [B] allow, else with
    priorities: thrust (specific, [B]) clamped to what the rotors can give (floor `min_thrust_ratio` of the
    max, so attitude authority remains when the command would vanish); with `air_mode` shifted by the least
    amount that fits the roll/pitch part; roll/pitch `att[:, :2]` scaled down to fit; then yaw `att[:, 2]`
    scaled down to fit on top. Inside the bounds this is exactly G⁻¹ (thrust, att). No host syncs."""
    Gi = torch.linalg.inv_ex(G)[0]  # inv_ex: no error check, no host sync (G is kept invertible)
    lo, hi = u_min[:, None], u_max[:, None]
    d0 = Gi[..., 0]  # inputs per unit specific thrust (all > 0 for an invertible X-configuration estimate)
    d0 = d0.clamp_min(1e-9)
    f_max = (hi / d0).amin(-1)
    f_lo = torch.maximum((lo / d0).amax(-1), min_thrust_ratio * f_max)
    f_hi = 0.999 * f_max
    f = torch.minimum(torch.maximum(thrust, f_lo), f_hi)
    u_rp = Gi[..., 1] * att[:, 0:1] + Gi[..., 2] * att[:, 1:2]
    if air_mode:  # the thrust change closest to 0 that makes room for the roll/pitch pattern
        base = d0 * f[:, None] + u_rp
        a = ((lo - base) / d0).amax(-1)
        b = ((hi - base) / d0).amin(-1)
        shift = torch.where(a <= b, torch.minimum(torch.maximum(torch.zeros_like(a), a), b), 0.5 * (a + b))
        f = torch.minimum(torch.maximum(f + shift, f_lo), f_hi)
    u0 = d0 * f[:, None]
    s_rp = _max_step(u0, u_rp, lo, hi)
    u1 = u0 + s_rp[:, None] * u_rp
    u_y = Gi[..., 3] * att[:, 2:3]
    s_y = _max_step(u1, u_y, lo, hi)
    return u1 + s_y[:, None] * u_y




__all__ = ["INDIAdaptiveController", "INDIAdaptiveGains", "nominal_effectiveness", "prioritized_inverse"]
