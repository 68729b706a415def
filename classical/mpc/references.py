"""References of the MPC over its horizon (stage times t + k·Δt, Δt = horizon / N, k = 0..N).

Flat outputs at the stage times come from the trajectory (`stack_refs` of its samples) or, without one, from
the current reference extrapolated with its derivatives (`taylor_refs`: Taylor to 4th order in position,
p + vτ + aτ²/2 + jτ³/6 + sτ⁴/24 and consistently for vel, acc, jerk; yaw to 2nd order). `horizon_references`
turns them into stage states (attitude and body rates from differential flatness, `diffquad.control.flatness`,
of the reference model, with its linear drag R diag(k_d) Rᵀ v in the thrust vector, R from a first drag-free
pass; quaternions sign-aligned with the measured one and along the horizon) and the feed-forward rotor thrusts
u_ref = G⁻¹ [T, J Ω̇ + Ω × JΩ], clipped to the rotor thrust bounds.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from diffquad.control.flatness import thrust_vector_attitude
from diffquad.core.constants import GRAVITY
from diffquad.core.rotation import rotmat_to_quat
from diffquad.trajectories import FlatRef

__all__ = ["FLAT_NAMES", "horizon_references", "stack_refs", "taylor_refs"]

FLAT_NAMES = tuple(f.name for f in dataclasses.fields(FlatRef))  # pos … yaw_acc


def stack_refs(refs: list) -> dict[str, Tensor]:
    """K flat references [B] (e.g. a trajectory sampled at the stage times) → FLAT_NAMES → [K,B,…] (float64, CPU)."""
    return {n: torch.stack([getattr(r, n).detach().to("cpu", torch.float64) for r in refs], 0) for n in FLAT_NAMES}


def taylor_refs(ref, taus: Tensor) -> dict[str, Tensor]:
    """Extrapolate `ref` [B] to the offsets taus [K] (s): polynomial of its derivatives (see module doc)."""
    tau = taus.to(torch.float64)[:, None, None]  # [K,1,1]
    p, v, a, j, s = (getattr(ref, n).to(torch.float64)[None] for n in ("pos", "vel", "acc", "jerk", "snap"))
    out = {
        "pos": p + v * tau + a * tau**2 / 2 + j * tau**3 / 6 + s * tau**4 / 24,
        "vel": v + a * tau + j * tau**2 / 2 + s * tau**3 / 6,
        "acc": a + j * tau + s * tau**2 / 2,
        "jerk": j + s * tau,
        "snap": s.expand_as(j + s * tau),
    }
    t1 = tau[..., 0]
    y, yr, ya = (getattr(ref, n).to(torch.float64)[None] for n in ("yaw", "yaw_rate", "yaw_acc"))
    out["yaw"] = y + yr * t1 + ya * t1**2 / 2
    out["yaw_rate"] = yr + ya * t1
    out["yaw_acc"] = ya + 0.0 * t1
    return out


def horizon_references(ref_stages: dict[str, Tensor], mass: Tensor, inertia: Tensor, drag: Tensor,
                       G_inv: Tensor, u_lo: Tensor, u_hi: Tensor, quat_now: Tensor | None = None
                       ) -> tuple[Tensor, Tensor]:
    """Stage states x_ref [B,K,13] and feed-forward rotor thrusts u_ref [B,K−1,4] (float64) from flat outputs
    at K stage times (`ref_stages`: pos … snap [K,B,3], yaw … yaw_acc [K,B]) of the reference model (mass [B],
    inertia [B,3,3], drag [B,3], G_inv [B,4,4], rotor thrust bounds u_lo, u_hi [B]). `quat_now` [B,4]: the
    measured attitude the first reference quaternion's sign is aligned with."""
    r = ref_stages
    m = mass[None, :, None]
    ge3 = torch.zeros_like(r["acc"])
    ge3[..., 2] = GRAVITY
    F0 = m * (r["acc"] + ge3)
    att0 = thrust_vector_attitude(F0, m * r["jerk"], m * r["snap"], r["yaw"], r["yaw_rate"], r["yaw_acc"])
    R0 = att0.R

    def drag_world(v: Tensor) -> Tensor:  # R diag(kd) Rᵀ v with the drag-free attitude
        vb = (R0 * v.unsqueeze(-1)).sum(-2)
        return (R0 * (drag[None] * vb).unsqueeze(-2)).sum(-1)

    att = thrust_vector_attitude(F0 + drag_world(r["vel"]), m * r["jerk"] + drag_world(r["acc"]),
                                 m * r["snap"] + drag_world(r["jerk"]), r["yaw"], r["yaw_rate"], r["yaw_acc"])
    q = rotmat_to_quat(att.R)  # [K,B,4]
    prev = quat_now.to(q.dtype) if quat_now is not None else q[0]
    qs = []
    for k in range(q.shape[0]):  # sign continuity (the cost is sign invariant; the shooting guess is not)
        qk = q[k] * torch.where((q[k] * prev).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(q.dtype)
        qs.append(qk)
        prev = qk
    q = torch.stack(qs, 0)
    w, dw = att.omega, att.omega_dot
    J = inertia[None]
    Jw = (J * w.unsqueeze(-2)).sum(-1)
    tau = (J * dw.unsqueeze(-2)).sum(-1) + torch.linalg.cross(w, Jw, dim=-1)
    wrench = torch.cat((att.thrust.unsqueeze(-1), tau), -1)  # [K,B,4]
    u = (G_inv[None] * wrench.unsqueeze(-2)).sum(-1)
    u = torch.minimum(torch.maximum(u, u_lo[None, :, None]), u_hi[None, :, None])
    x_ref = torch.cat((r["pos"], r["vel"], q, w), -1)
    return x_ref.transpose(0, 1), u[:-1].transpose(0, 1)
