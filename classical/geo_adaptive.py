"""`geo-a`: geometric adaptive tracking control (Goodarzi, Lee, Lee, ASME JDSMC 2015), on top of `geo`.

Model with unknown, slowly varying disturbances (world z up):

    m v̇ = f R e3 − m g e3 − D v + Δ_x          Δ_x: world force (N)
    J Ω̇ = M − Ω × JΩ + Δ_R                     Δ_R: body moment (N m)

The controller is `geo` with the estimates cancelled: F_des gets −Δ̂_x (`extra_force`), M gets −Δ̂_R
(`extra_moment`).

Adaptation law and its sign (derived here, not copied). With e_x = x − x_d, e_v = v − v_d and the attitude
aligned, the position error dynamics is m ė_v = −m k_x e_x − m k_v e_v + Δ̃_x, Δ̃_x = Δ_x − Δ̂_x. Take

    V = ½ m k_x ‖e_x‖² + ½ m ‖e_v‖² + c_x m e_x·e_v + ‖Δ̃_x‖² / (2 m γ_x)

(positive definite for small c_x). For constant Δ_x, Δ̃̇_x = −Δ̂̇_x, and the Δ̃_x terms of V̇ are
Δ̃_x · (e_v + c_x e_x) − Δ̃_x · Δ̂̇_x / (m γ_x). They vanish with

    Δ̂̇_x = m γ_x (e_v + c_x e_x)                                                      (+ sign)

leaving V̇ = −m (k_v − c_x) ‖e_v‖² − m c_x k_x ‖e_x‖² − m c_x k_v e_x·e_v ≤ 0 for small c_x. The attitude
part is the same with J: J ė_Ω = −J k_R e_R − J k_Ω e_Ω + Δ̃_R (plus the e_R kinematics), V_R = ½ k_R ‖e_R‖² +
½ e_Ωᵀ J e_Ω + c_R e_R·J e_Ω + ‖Δ̃_R‖²/(2γ_R J) and Δ̂̇_R = J γ_R (e_Ω + c_R e_R) (per axis for diagonal J).
Check: a constant downward force makes the vehicle sag (e_x,z < 0), so Δ̂_x,z decreases towards the negative
true force and −Δ̂_x adds thrust: the steady-state error goes to zero. (A law with the opposite sign, as in the
paper's reference code, makes the estimate run away from the disturbance and *increases* the error.)
In effect Δ̂_x / m is an integral action k_i ∫ e_x with k_i = γ_x c_x plus extra stiffness γ_x.

Projection: the estimates live in boxes |Δ̂_x,i| ≤ bound_x,i, |Δ̂_R,i| ≤ bound_R,i (configurable gains); after
each forward-Euler step of length dt the estimate is clamped to its box, the exact projection onto a box,
which never increases ‖Δ̃‖ when the true disturbance is in the box (so the Lyapunov argument is kept).

The estimates are updated at every call (control period dt) from the current errors, then used in the same
call. `force_along_thrust=True` (the paper's code; default False) cancels only the component of Δ̂_x along
the current thrust axis R e3 (f ← f − Δ̂_x · R e3), leaving the commanded attitude to geo's own feedback;
by default −Δ̂_x enters F_des, so it tilts the commanded thrust too. `reset(reference, env_ids)` zeroes the estimates of only those envs. Current estimates: `delta_x` [B,3]
(world, N) and `delta_R` [B,3] (body, N m).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from classical.gain_sets import PAPER
from classical.geo import GEO_TUNED, GeoController, GeoGains
from diffquad.control.controller import Command, Observation
from diffquad.control.gains import Gains, gain
from diffquad.core.batch import merge_envs
from diffquad.core.rotation import mv, quat_to_rotmat


@dataclass(eq=False)
class GeoAdaptiveGains(GeoGains):
    """`GeoGains` plus the adaptation gains of `GeoAdaptiveController`.

    gamma_x (1/s per axis, world): position adaptation rate per unit mass (Δ̂̇_x = m γ_x (e_v + c_x e_x));
    c_x (1/s): weight of the position error; bound_x (N, per axis): box bound of Δ̂_x;
    gamma_R (1/s, body): attitude adaptation rate per unit inertia (Δ̂̇_R = J γ_R (e_Ω + c_R e_R));
    c_R (1/s): weight of the attitude error; bound_R (N m, per axis): box bound of Δ̂_R.
    Defaults give a position integral gain k_i = γ_x c_x = 30 1/s³ with the stiffness k_x + γ_x = 31 1/s²
    (closed-loop poles −1.35 and −3.2 ± 3.4j rad/s with the default geo gains and drag: a 1 N force is 98 %
    rejected within 3 s, and a 1 m position step does not overshoot).
    """

    gamma_x: Tensor = gain(15.0, 15.0, 15.0)
    c_x: Tensor = gain(2.0)
    bound_x: Tensor = gain(4.0, 4.0, 4.0)
    gamma_R: Tensor = gain(20.0, 20.0, 10.0)
    c_R: Tensor = gain(4.0)
    bound_R: Tensor = gain(0.3, 0.3, 0.1)

    SHAPES: ClassVar[dict[str, tuple[int, ...]]] = {
        **GeoGains.SHAPES, "gamma_x": (3,), "c_x": (), "bound_x": (3,), "gamma_R": (3,), "c_R": (),
        "bound_R": (3,),
    }
    DOC: ClassVar[dict[str, str]] = {
        **GeoGains.DOC,
        "gamma_x": "force adaptation rate per unit mass, 1/s, world axes",
        "c_x": "position-error weight in the force adaptation, 1/s",
        "bound_x": "box bound of the force estimate, N, world axes",
        "gamma_R": "moment adaptation rate per unit inertia, 1/s, body axes",
        "c_R": "attitude-error weight in the moment adaptation, 1/s",
        "bound_R": "box bound of the moment estimate, N m, body axes",
    }


def _box(x: Tensor, bound: Tensor) -> Tensor:
    return torch.maximum(torch.minimum(x, bound), -bound)


class GeoAdaptiveController(GeoController):
    """Goodarzi et al. 2015 geometric adaptive controller (see the module docstring)."""

    name = "geo-a"
    registry_order: ClassVar[int] = 20
    gains_class: ClassVar[type[Gains]] = GeoAdaptiveGains
    gain_sets: ClassVar[dict[str, dict]] = {"paper": PAPER["geo-a"]}
    option_sets: ClassVar[dict[str, dict]] = {
        "paper": {"force_along_thrust": True, "heading": "projection", "feedback_derivatives": True}}
    tuned_gains: ClassVar[tuple[str, ...]] = (*GEO_TUNED, "gamma_x", "c_x", "gamma_R", "c_R")

    def __init__(self, gains: GeoAdaptiveGains | None = None, dt: float = 0.01, device="cpu",
                 dtype=torch.float32, force_along_thrust: bool = False, **options) -> None:
        super().__init__(gains, dt, device, dtype, **options)
        self.force_along_thrust = bool(force_along_thrust)
        self.delta_x: Tensor | None = None
        self.delta_R: Tensor | None = None

    def _reset_states(self, mask: Tensor, all_envs: bool) -> None:
        z = torch.zeros(self.batch_size, 3, device=self.device, dtype=self.dtype)
        self.delta_x = merge_envs(~mask, self.delta_x, z) if not all_envs and self.delta_x is not None else z
        self.delta_R = merge_envs(~mask, self.delta_R, z) if not all_envs and self.delta_R is not None else z.clone()

    def __call__(self, obs: Observation, ref) -> Command:
        self._require_reset()
        g = self._g
        s = obs.state
        m = self.mass.unsqueeze(-1)
        e_x = s.pos - ref.pos
        e_v = s.vel - ref.vel
        dx = self.delta_x + self.dt * m * g.gamma_x * (e_v + g.view("c_x") * e_x)
        self.delta_x = _box(dx, g.bound_x)
        if self.force_along_thrust:
            outer = self.outer_loop(obs, ref)
            b3 = quat_to_rotmat(s.quat)[..., :, 2]
            outer = outer._replace(thrust=outer.thrust - (self.delta_x * b3).sum(-1))
        else:
            outer = self.outer_loop(obs, ref, extra_force=-self.delta_x)
        err = self.attitude_errors(obs, outer)
        dR = self.delta_R + self.dt * mv(self.inertia, g.gamma_R * (err.e_w + g.view("c_R") * err.e_R))
        self.delta_R = _box(dR, g.bound_R)
        M = self.attitude_moments(obs, outer, extra_moment=-self.delta_R, errors=err)
        f, M = self.limit(outer.thrust, M)
        return Command(thrust=f, moments=M)


__all__ = ["GeoAdaptiveController", "GeoAdaptiveGains"]
