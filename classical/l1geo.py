"""`l1geo`: L1 adaptive augmentation of the geometric controller (after Wu et al. 2025, "L1Quad: L1 adaptive
augmentation of geometric control for agile quadrotors with performance guarantees").

The L1 part is a reusable component, `L1Augmentation`, that turns any baseline thrust/moment command into a
correction (`l1mpc` reuses it with MPC's output). Model of the uncertain vehicle (world z up), z = (v, Ω):

    v̇ = −g e3 − D(v)/m + (R e3 (f + σ_f) + R e1 σ_u1 + R e2 σ_u2) / m
    Ω̇ = J⁻¹ (M + σ_M − Ω × JΩ)

σ_m = (σ_f [N], σ_M [N m, body]) is the *matched* uncertainty (it enters where the inputs do), σ_um = (σ_u1,
σ_u2) [N, body x/y] the *unmatched* one. D(v) = R diag(k_d) Rᵀ v is the reference model's known linear drag.

State predictor (ẑ = (v̂, Ω̂), z̃ = ẑ − z, A_s = −diag(as_v, as_w) Hurwitz):

    ż̂ = F(z, R) + B(R) (u + σ̂_m) + B⊥(R) σ̂_um + A_s z̃,     u = the applied thrust and moments

u is, by default, the wrench of the *measured* rotor speeds through the reference model, G diag(k_t) ω²
(`measured_input=True`). L1Quad drives the predictor with the commanded total instead (`measured_input=False`):
that is exact only if the rotors follow the command within a period; with slow motors the lag itself enters
σ̂, is "cancelled" and destabilises the loop (the Crazyflie, τ_m = 72 ms: l1geo failed every trial of the
random set with the command, RMSE 0.035 m on the circle with the measured wrench; tests/test_l1geo.py).

discretised over the control period T_s for frozen R, Ω, u: the known part F + Bu is integrated like the
plant integrates it (T_s (F + Bu)), the prediction error part exactly (ZOH),
ẑ⁺ = z + T_s (F + B u) + e^{A_s T_s} z̃ + Φ σ̂',  Φ = A_s⁻¹ (e^{A_s T_s} − I), σ̂' = [B B⊥] σ̂;
so z̃⁺ = e^{A_s T_s} z̃ + Φ σ̂' − T_s σ' (no bias from the known dynamics).

Piecewise-constant adaptation law: σ̂ = −[B B⊥]⁻¹ Φ⁻¹ μ, μ = e^{A_s T_s} z̃. With r = −Φ⁻¹ μ (a velocity /
rate residual), the body-frame split is (σ̂_u1, σ̂_u2, σ̂_f) = m Rᵀ r_v and σ̂_M = J r_Ω. (For a constant
uncertainty the estimate settles at T_s Φ⁻¹ e^{A_s T_s} σ, i.e. 97.5 % of it for the default A_s and
T_s = 0.01 s.)

Low-pass filters (discrete first order, y ← y + (1 − e^{−ω T_s}) (x − y)): thrust channel one stage of
bandwidth `w_thrust`; moment channel two cascaded stages `w_moment1`, `w_moment2`. The correction is minus the
filtered matched estimate: Δf = −C_f σ̂_f, ΔM = −C_M σ̂_M. The unmatched estimate is not compensated (it is
kept in `sigma_um` for diagnostics): a horizontal external force on a level vehicle is therefore left to the
baseline's position feedback; only its component along body z (≈ sin(tilt) of it) is cancelled.

Defaults (`L1Config`, tuned for `large_quad` at 100 Hz): as_v = as_w = 5 1/s (A_s = −5 I), w_thrust = 10 rad/s,
w_moment1 = w_moment2 = 10 rad/s.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import ClassVar

import torch
from torch import Tensor

from classical.gain_sets import PAPER
from classical.geo import GEO_TUNED, GeoController, GeoGains
from diffquad.control.controller import Command, Observation
from diffquad.control.gains import Gains, as_gains, gain
from diffquad.core.batch import env_mask, merge_envs
from diffquad.core.checks import check_dt
from diffquad.core.constants import GRAVITY
from diffquad.core.params import QuadParams
from diffquad.core.rotation import mtv, mv, quat_to_rotmat
from diffquad.optim.params import Log

_L1_SHAPES: dict[str, tuple[int, ...]] = {
    "as_v": (3,), "as_w": (3,), "w_thrust": (), "w_moment1": (3,), "w_moment2": (3,),
}
_L1_DOC = {
    "as_v": "predictor rate of the velocity states, 1/s (A_s = -diag(as_v, as_w))",
    "as_w": "predictor rate of the body-rate states, 1/s",
    "w_thrust": "thrust-channel low-pass bandwidth, rad/s",
    "w_moment1": "first moment-channel low-pass bandwidth, rad/s, body axes",
    "w_moment2": "second moment-channel low-pass bandwidth, rad/s, body axes",
}


@dataclass(eq=False)
class L1Config(Gains):
    """Parameters of `L1Augmentation` (all > 0): predictor rates as_v, as_w (1/s; A_s = −diag(as_v, as_w))
    and low-pass bandwidths w_thrust, w_moment1, w_moment2 (rad/s)."""

    as_v: Tensor = gain(5.0, 5.0, 5.0)
    as_w: Tensor = gain(5.0, 5.0, 5.0)
    w_thrust: Tensor = gain(10.0)
    w_moment1: Tensor = gain(10.0, 10.0, 10.0)
    w_moment2: Tensor = gain(10.0, 10.0, 10.0)

    SHAPES: ClassVar[dict[str, tuple[int, ...]]] = dict(_L1_SHAPES)
    POSITIVE: ClassVar[frozenset[str]] = frozenset(_L1_SHAPES)
    DOC: ClassVar[dict[str, str]] = dict(_L1_DOC)


class L1Augmentation:
    """Batched L1 adaptive augmentation of a thrust/moment controller (see the module docstring).

    Use: `reset(reference, env_ids)` with the reference model [B]; then at every control step
    `dthrust, dmoment = aug.update(obs, thrust_cmd, moment_cmd)` with the baseline command [B], [B,3] and send
    thrust_cmd + dthrust, moment_cmd + dmoment. The predictor is driven by the wrench of the measured rotor
    speeds (`measured_input`, default) or assumes the commanded total acts over the next period. `limiter` (optional callable (thrust, moments) → (thrust, moments), e.g. a
    `classical.geo.ThrustMomentLimiter`) is applied to the total first; the returned corrections then make
    baseline + correction equal the limited total (so the predictor sees what is actually commanded). Diagnostics: `sigma_f` [B] N, `sigma_M` [B,3] N m (raw matched estimates), `sigma_um` [B,2] N,
    `thrust_correction`, `moment_correction` (the last outputs).
    """

    def __init__(self, config: L1Config | None = None, dt: float = 0.01, device="cpu", dtype=torch.float32,
                 limiter=None, measured_input: bool = True):
        check_dt(dt)
        self.config = as_gains(L1Config, config)
        self.limiter = limiter
        self.measured_input = bool(measured_input)
        self.dt = float(dt)
        self.device, self.dtype = torch.device(device), dtype
        self.batch_size: int | None = None
        self._state: dict[str, Tensor] = {}

    # ------------------------------------------------------------------ set-up
    def reset(self, reference: QuadParams, env_ids=None) -> None:
        """(Re)initialise the given envs (None: all): the predictor restarts at the next measured state, the
        estimates, filters and stored command restart at zero / hover."""
        p = reference
        B = p.batch_size
        if self.batch_size != B or not self._state:
            env_ids = None
        self.batch_size = B
        self.device, self.dtype = p.device, p.dtype
        self.config.check_batch(B)
        c = self.config.to(device=p.device, dtype=p.dtype)
        T = self.dt

        a_v, a_w = torch.broadcast_tensors(c.as_v, c.as_w)
        aT = -torch.cat((a_v, a_w), -1) * T
        eAT = torch.exp(aT)  # e^{A_s T} (diagonal)
        self._eAT = eAT
        self._Phi = (eAT - 1.0) / (aT / T)  # A_s⁻¹ (e^{A_s T} − I) (diagonal, s)
        self._adapt = eAT / self._Phi  # Φ⁻¹ e^{A_s T}
        self._alpha_f = 1.0 - torch.exp(-c.w_thrust * T)
        self._alpha_m1 = 1.0 - torch.exp(-c.w_moment1 * T)
        self._alpha_m2 = 1.0 - torch.exp(-c.w_moment2 * T)

        mask = env_mask(env_ids, B, p.device)
        keep = env_ids is not None
        old = self._state if keep else {}
        z1 = torch.zeros(B, device=p.device, dtype=p.dtype)
        z3 = torch.zeros(B, 3, device=p.device, dtype=p.dtype)
        kt = p.k_thrust[:, None] * p.motor_eff
        new = {
            "mass": p.mass, "inertia": p.inertia, "inertia_inv": torch.linalg.inv(p.inertia), "drag": p.drag,
            "wrench": p.allocation_matrix() * kt[:, None, :],
            "z_hat": torch.zeros(B, 6, device=p.device, dtype=p.dtype),
            "fresh": torch.ones(B, dtype=torch.bool, device=p.device),
            "sigma_f": z1, "sigma_M": z3, "sigma_um": torch.zeros(B, 2, device=p.device, dtype=p.dtype),
            "filt_f": z1, "filt_m1": z3, "filt_m2": z3,
            "thrust_correction": z1, "moment_correction": z3,
        }
        self._state = {k: merge_envs(mask, v, old.get(k)) for k, v in new.items()}

    def __getattr__(self, name: str):
        state = self.__dict__.get("_state")
        if state is not None and name in state:
            return state[name]
        raise AttributeError(name)

    # ------------------------------------------------------------------ one step
    def update(self, obs: Observation, thrust_cmd: Tensor, moment_cmd: Tensor) -> tuple[Tensor, Tensor]:
        """Adapt from the measured state, return (thrust_correction [B] N, moment_correction [B,3] N m) for
        the baseline command (thrust_cmd [B], moment_cmd [B,3]), and predict the next state."""
        st = self._state
        if not st:
            raise RuntimeError("L1Augmentation: call reset(reference) before update")
        s = obs.state
        R = quat_to_rotmat(s.quat)
        z = torch.cat((s.vel, s.omega), -1)
        fresh = st["fresh"].unsqueeze(-1)
        z_hat = torch.where(fresh, z, st["z_hat"])
        z_tilde = z_hat - z
        r = -self._adapt * z_tilde  # −Φ⁻¹ μ
        m = st["mass"]
        J = st["inertia"]
        sig_body = m.unsqueeze(-1) * mtv(R, r[..., :3])  # (σ_u1, σ_u2, σ_f), N body
        sigma_f = sig_body[..., 2]
        sigma_um = sig_body[..., :2]
        sigma_M = mv(J, r[..., 3:])

        filt_f = st["filt_f"] + self._alpha_f * (sigma_f - st["filt_f"])
        filt_m1 = st["filt_m1"] + self._alpha_m1 * (sigma_M - st["filt_m1"])
        filt_m2 = st["filt_m2"] + self._alpha_m2 * (filt_m1 - st["filt_m2"])
        d_f, d_M = -filt_f, -filt_m2

        # predictor over the next period with the total command (exact for frozen R, Ω, u)
        f_tot = thrust_cmd + d_f
        M_tot = moment_cmd + d_M
        if self.limiter is not None:
            f_tot, M_tot = self.limiter(f_tot, M_tot)
            d_f, d_M = f_tot - thrust_cmd, M_tot - moment_cmd
        if self.measured_input:
            # drive the predictor with the wrench the measured rotor speeds give (reference model): the motor
            # lag then stays out of the estimated uncertainty
            tw = (st["wrench"] * (obs.rotor_speeds * obs.rotor_speeds)[:, None, :]).sum(-1)
            f_tot, M_tot = tw[:, 0], tw[:, 1:]
        g = torch.zeros_like(s.vel) + torch.tensor((0.0, 0.0, -GRAVITY), dtype=s.vel.dtype, device=s.vel.device)
        drag = mv(R, st["drag"] * mtv(R, s.vel))
        v_dot = g + (R[..., :, 2] * f_tot.unsqueeze(-1) - drag) / m.unsqueeze(-1)
        w = s.omega
        Jw = mv(J, w)
        w_dot = mv(st["inertia_inv"], M_tot - torch.linalg.cross(w, Jw, dim=-1))
        z_next = z + self.dt * torch.cat((v_dot, w_dot), -1) + self._eAT * z_tilde + self._Phi * r

        st.update(z_hat=z_next, fresh=torch.zeros_like(st["fresh"]), sigma_f=sigma_f, sigma_M=sigma_M,
                  sigma_um=sigma_um, filt_f=filt_f, filt_m1=filt_m1, filt_m2=filt_m2,
                  thrust_correction=d_f, moment_correction=d_M)
        return d_f, d_M


#: the low-pass bandwidths a tuner moves by default
L1_BANDWIDTHS = ("w_thrust", "w_moment1", "w_moment2")
#: how they are tuned: in log space within 1–50 rad/s. A first-order filter of bandwidth ω lags a loop delayed
#: by τ by about ω τ; ω τ ≤ 0.5 for a one-period delay (0.01 s at 100 Hz) gives ω ≤ 50 rad/s. The bound was
#: chosen on the tuner's validation stream among 10, 50 and 1000 rad/s (docs/tuning.md, "Other controllers");
#: a start above it (the `paper` set's 500 rad/s) is tuned from its edge; 1 rad/s is far below every loop.
BANDWIDTH_TRANSFORM = Log(1.0, 50.0)
#: the moment filters (body x, y, z): roll and pitch within 1–50 rad/s as above, yaw within 1–500 rad/s (so
#: the `paper` set's 500 rad/s is kept as the start): the yaw filter does not set the delay margin (the
#: tuned roll/pitch filters with the yaw filters at 50 or at 500 rad/s: 0.03 s on all five trajectories) and
#: the fast one cancels the `torque` experiment's yaw moment (heading error 2.74° → 2.18°, 30 trials), measured on the
#: tuner's validation stream (docs/tuning.md, "Other controllers")
MOMENT_BANDWIDTH_TRANSFORM = Log(1.0, (50.0, 50.0, 500.0))


@dataclass(eq=False)
class L1GeoGains(GeoGains):
    """`GeoGains` plus the `L1Config` parameters (same names, units and defaults)."""

    as_v: Tensor = gain(5.0, 5.0, 5.0)
    as_w: Tensor = gain(5.0, 5.0, 5.0)
    w_thrust: Tensor = gain(10.0)
    w_moment1: Tensor = gain(10.0, 10.0, 10.0)
    w_moment2: Tensor = gain(10.0, 10.0, 10.0)

    SHAPES: ClassVar[dict[str, tuple[int, ...]]] = {**GeoGains.SHAPES, **_L1_SHAPES}
    POSITIVE: ClassVar[frozenset[str]] = frozenset(_L1_SHAPES)
    DOC: ClassVar[dict[str, str]] = {**GeoGains.DOC, **_L1_DOC}

    def l1_config(self) -> L1Config:
        return L1Config._unchecked({f.name: getattr(self, f.name) for f in fields(L1Config)})

    def geo_gains(self) -> GeoGains:
        return GeoGains._unchecked({f.name: getattr(self, f.name) for f in fields(GeoGains)})


class L1GeoController(GeoController):
    """`geo` + `L1Augmentation` (matched uncertainty cancelled from thrust and moments)."""

    name = "l1geo"
    registry_order: ClassVar[int] = 30
    gains_class: ClassVar[type[Gains]] = L1GeoGains
    gain_sets: ClassVar[dict[str, dict]] = {"paper": PAPER["l1geo"]}
    option_sets: ClassVar[dict[str, dict]] = {
        "paper": {"measured_input": False, "heading": "projection", "feedback_derivatives": True}}
    #: geo's feedback gains, the predictor's Hurwitz poles (1/s) and the low-pass bandwidths (rad/s): with the
    #: predictor on the commanded wrench the bandwidths set the delay margin (500 rad/s: none; 10 rad/s: 0.05 s)
    tuned_gains: ClassVar[tuple[str, ...]] = (*GEO_TUNED, "as_v", "as_w", *L1_BANDWIDTHS)
    gain_transforms: ClassVar[dict[str, Log]] = {"w_thrust": BANDWIDTH_TRANSFORM, "w_moment1": MOMENT_BANDWIDTH_TRANSFORM,
                                                 "w_moment2": MOMENT_BANDWIDTH_TRANSFORM}
    #: the tuner's robust objective for l1geo (docs/tuning.md, "A controller's own defaults"): latency 0-2 periods,
    #: what the boxed bandwidths fly; a quarter of each batch nominal, the only trials whose heading is weighed,
    #: at 8 x the robust objective's heading weight (chosen on the tuner's tune-validation stream)
    robust_defaults: ClassVar[dict[str, float]] = {"robust_latency_steps": 2, "robust_nominal_share": 0.25,
                                                   "heading_weight": 32.0}

    def __init__(self, gains: L1GeoGains | None = None, dt: float = 0.01, device="cpu", dtype=torch.float32,
                 measured_input: bool = True, **options) -> None:
        super().__init__(gains, dt, device, dtype, **options)
        self.l1 = L1Augmentation(self.gains.l1_config(), dt, device, dtype, measured_input=measured_input)

    def reset(self, reference_params: QuadParams, env_ids=None) -> None:
        super().reset(reference_params, env_ids)
        self.l1.config = self.gains.l1_config()
        self.l1.limiter = self.limiter
        self.l1.reset(reference_params, env_ids)

    def __call__(self, obs: Observation, ref) -> Command:
        outer = self.outer_loop(obs, ref)
        f = outer.thrust
        M = self.attitude_moments(obs, outer)
        d_f, d_M = self.l1.update(obs, f, M)  # limited inside (the predictor uses the limited total)
        return Command(thrust=f + d_f, moments=M + d_M)


__all__ = ["L1Augmentation", "L1Config", "L1GeoController", "L1GeoGains"]
