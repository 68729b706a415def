"""Rotation formulas: the one place for quaternions, rotation matrices and hat maps.

Conventions (the project's, README.md "Using the simulator"): quaternions are (w, x, y, z), Hamilton product, and rotate body-frame vectors into
the world frame: v_world = R(q) v_body. All functions are batched over any leading dimensions and differentiable.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _coeffs(rows: list[dict[tuple[int, ...], float]], n_in: int) -> list[list[float]]:
    """A constant matrix [n_in, len(rows)] from sparse {input index: coefficient} columns."""
    out = [[0.0] * len(rows) for _ in range(n_in)]
    for j, col in enumerate(rows):
        for i, c in col.items():
            out[i][j] = c
    return out


# R(q) = I + 2 [[−(yy+zz), xy−wz, xz+wy], [xy+wz, −(xx+zz), yz−wx], [xz−wy, yz+wx, −(xx+yy)]] as a linear map
# of the 16 products q_i q_j (index 4i + j, q = (w, x, y, z)); the constant I is added separately.
_W, _X, _Y, _Z = 0, 1, 2, 3


def _qq(i: int, j: int) -> int:
    return 4 * i + j


_ROTMAT_COLS = [
    {_qq(_Y, _Y): -2.0, _qq(_Z, _Z): -2.0},
    {_qq(_X, _Y): 2.0, _qq(_W, _Z): -2.0},
    {_qq(_X, _Z): 2.0, _qq(_W, _Y): 2.0},
    {_qq(_X, _Y): 2.0, _qq(_W, _Z): 2.0},
    {_qq(_X, _X): -2.0, _qq(_Z, _Z): -2.0},
    {_qq(_Y, _Z): 2.0, _qq(_W, _X): -2.0},
    {_qq(_X, _Z): 2.0, _qq(_W, _Y): -2.0},
    {_qq(_Y, _Z): 2.0, _qq(_W, _X): 2.0},
    {_qq(_X, _X): -2.0, _qq(_Y, _Y): -2.0},
]
_ROTMAT_C = _coeffs(_ROTMAT_COLS, 16)
_EYE9 = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]

# q̇ = ½ q ⊗ (0, Ω) as a linear map of the 12 products q_i Ω_k (index 3i + k)
_QDOT_COLS = [
    {3 * _X + 0: -0.5, 3 * _Y + 1: -0.5, 3 * _Z + 2: -0.5},
    {3 * _W + 0: 0.5, 3 * _Y + 2: 0.5, 3 * _Z + 1: -0.5},
    {3 * _W + 1: 0.5, 3 * _X + 2: -0.5, 3 * _Z + 0: 0.5},
    {3 * _W + 2: 0.5, 3 * _X + 1: 0.5, 3 * _Y + 0: -0.5},
]
_QDOT_C = _coeffs(_QDOT_COLS, 12)

# a × b as a linear map of the 9 products a_i b_j (index 3i + j)
_CROSS_COLS = [{5: 1.0, 7: -1.0}, {6: 1.0, 2: -1.0}, {1: 1.0, 3: -1.0}]
_CROSS_C = _coeffs(_CROSS_COLS, 9)

_CONST_CACHE: dict[tuple, Tensor] = {}


def _const(name: str, data, ref: Tensor) -> Tensor:
    """A constant tensor on ref's device and dtype, cached (no allocation in the step loop). The cached tensor
    is always a normal one, even when first asked for under `torch.inference_mode` (an inference tensor
    cannot be saved for backward, so a later flight with gradients could not use it)."""
    key = (name, ref.device, ref.dtype)
    t = _CONST_CACHE.get(key)
    if t is None:
        if torch.compiler.is_compiling():  # a graph constant, not cached
            return torch.tensor(data, dtype=ref.dtype, device=ref.device)
        with torch.inference_mode(False):
            t = torch.tensor(data, dtype=ref.dtype, device=ref.device)
        _CONST_CACHE[key] = t
    return t


def _outer_flat(a: Tensor, b: Tensor) -> Tensor:
    """Flattened outer product [..., n·m] of a [..., n] and b [..., m]."""
    return (a.unsqueeze(-1) * b.unsqueeze(-2)).flatten(-2)


def _bilinear(a: Tensor, b: Tensor, cols: list[dict[int, float]], name: str, coeffs) -> Tensor:
    """out_j = Σ_i C[i, j] (a ⊗ b)_i for a sparse constant C given by `cols` (index i = m·p + q of a_p b_q).

    Eager: one outer product and one matrix product (few kernel launches, the CPU's bottleneck at small
    batch). Under torch.compile: the same sums written elementwise, so the compiler fuses them into the
    surrounding kernel instead of calling a matrix-multiply library routine.
    """
    if torch.compiler.is_compiling():
        m = b.shape[-1]
        outs = []
        for col in cols:
            terms = [c * a[..., i // m] * b[..., i % m] for i, c in col.items()]
            acc = terms[0]
            for t in terms[1:]:
                acc = acc + t
            outs.append(acc)
        return torch.stack(outs, -1)
    return _outer_flat(a, b) @ _const(name, coeffs, a)


def quat_to_rotmat(q: Tensor) -> Tensor:
    """Rotation matrix R [...,3,3] (body → world) of a unit quaternion q [...,4] (w, x, y, z).

    R = I + 2 [[−(y²+z²), xy−wz, xz+wy], [xy+wz, −(x²+z²), yz−wx], [xz−wy, yz+wx, −(x²+y²)]], evaluated as one
    matrix product of the 16 products q_i q_j (few kernels: this sits in every RK4 stage)."""
    flat = _bilinear(q, q, _ROTMAT_COLS, "rotmat", _ROTMAT_C) + _const("eye9", _EYE9, q)
    return flat.unflatten(-1, (3, 3))


# Eager CPU kernels for an elementwise product broadcast across two tiny inner dimensions (M [...,3,3] · v
# [...,1,3], or the outer product a [...,3,1] · b [...,1,3]) take a scalar loop, ≈ 8 ns per element on the
# 2-core VM: at B = 1024 the old elementwise `mv` took 172 µs against 46 µs for a batched matrix product, and
# `cross` as a bilinear form 586 µs against 85 µs for `torch.linalg.cross` (B = 100: 26 → 20 µs, 85 → 12 µs;
# bench/sim_throughput.py has the effect on whole steps). Under torch.compile the elementwise forms stay:
# there the compiler fuses them into the surrounding kernel, where a library call would break the fusion.


def mv(M: Tensor, v: Tensor) -> Tensor:
    """M v for batched matrices [...,n,m] (3×3 rotations, the 4×4 wrench matrix) and vectors [...,m] (broadcasting)."""
    if torch.compiler.is_compiling():
        return (M * v.unsqueeze(-2)).sum(-1)
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def mtv(M: Tensor, v: Tensor) -> Tensor:
    """Mᵀ v for [...,3,3] and [...,3] (e.g. world → body with M = R)."""
    if torch.compiler.is_compiling():
        return (M * v.unsqueeze(-1)).sum(-2)
    return (M.mT @ v.unsqueeze(-1)).squeeze(-1)


def cross(a: Tensor, b: Tensor) -> Tensor:
    """a × b for [...,3] vectors (broadcasting)."""
    a, b = torch.broadcast_tensors(a, b)
    if torch.compiler.is_compiling():
        return _bilinear(a, b, _CROSS_COLS, "cross", _CROSS_C)
    return torch.linalg.cross(a, b, dim=-1)


def rotmat_to_quat(R: Tensor) -> Tensor:
    """Unit quaternion (w, x, y, z) with w ≥ 0 of a rotation matrix R [...,3,3] (Shepperd's method, branch-free).

    All four candidate quaternions are formed and the best-conditioned one is selected per element, so the
    result is differentiable almost everywhere and has no host-side branching.
    """
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = torch.stack(
        (
            torch.stack((1 + tr, m21 - m12, m02 - m20, m10 - m01), -1),
            torch.stack((m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20), -1),
            torch.stack((m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21), -1),
            torch.stack((m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22), -1),
        ),
        -2,
    )  # [...,4,4]; row k is 4·q·q_k, largest when q_k² is largest
    diag = torch.stack((1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22), -1)
    idx = diag.argmax(-1, keepdim=True)
    q = torch.gather(cand, -2, idx.unsqueeze(-1).expand(*idx.shape[:-1], 1, 4)).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return q * torch.where(q[..., :1] < 0, -1.0, 1.0).to(q.dtype)


def quat_mul(p: Tensor, q: Tensor) -> Tensor:
    """Hamilton product p ⊗ q of quaternions [...,4] (w, x, y, z)."""
    pw, px, py, pz = p.unbind(-1)
    qw, qx, qy, qz = q.unbind(-1)
    return torch.stack(
        (
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ),
        -1,
    )


def quat_derivative(q: Tensor, omega: Tensor) -> Tensor:
    """q̇ = ½ q ⊗ (0, Ω) for body rates Ω [...,3] in the body frame (equivalent to Ṙ = R [Ω]×, paper eq. 3)."""
    return _bilinear(q, omega, _QDOT_COLS, "qdot", _QDOT_C)


def quat_conj(q: Tensor) -> Tensor:
    """Conjugate (inverse of a unit quaternion)."""
    return q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """R(q) v for v [...,3] (body → world)."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * torch.linalg.cross(u, v, dim=-1)
    return v + w * t + torch.linalg.cross(u, t, dim=-1)


def quat_rotate_inverse(q: Tensor, v: Tensor) -> Tensor:
    """R(q)ᵀ v for v [...,3] (world → body)."""
    w = q[..., :1]
    u = -q[..., 1:]
    t = 2.0 * torch.linalg.cross(u, v, dim=-1)
    return v + w * t + torch.linalg.cross(u, t, dim=-1)


def quat_from_axis_angle(axis: Tensor, angle: Tensor) -> Tensor:
    """Unit quaternion of a rotation by `angle` [...] rad about unit `axis` [...,3]."""
    half = 0.5 * angle.unsqueeze(-1)
    return torch.cat((torch.cos(half), torch.sin(half) * axis), -1)


def yaw_from_quat(q: Tensor) -> Tensor:
    """Heading ψ [...] in (−π, π] of the body x axis projected on the world xy plane (ZYX Euler yaw)."""
    w, x, y, z = q.unbind(-1)
    return torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def hat(v: Tensor) -> Tensor:
    """Skew matrix [v]× [...,3,3] with [v]× u = v × u."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack(
        (torch.stack((o, -z, y), -1), torch.stack((z, o, -x), -1), torch.stack((-y, x, o), -1)), -2
    )


def vee(M: Tensor) -> Tensor:
    """Inverse of `hat`: the vector of the skew part of M [...,3,3]."""
    return 0.5 * torch.stack((M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]), -1)


def wrap_angle(a: Tensor) -> Tensor:
    """Angle wrapped to [−π, π)."""
    return torch.remainder(a + torch.pi, 2 * torch.pi) - torch.pi
