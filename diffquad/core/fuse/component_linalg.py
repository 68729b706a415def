"""Component-wise forms of the small linear algebra of an exported period (`diffquad.core.fuse.scalarize`):
cross products, matrix products and inverses of [B, n, n] fields as explicit sums of [B] vectors (the rules'
protocol is `diffquad.core.fuse.components`'s).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from diffquad.core.fuse.components import (
    Comp,
    _broadcast_tensors,
    _const_arr,
    _elementwise,
    _inner_dim,
    _obj,
)

aten = torch.ops.aten


def _cross(s, target, a, b, dim=-1):
    if not (isinstance(a, Comp) and isinstance(b, Comp)):
        return NotImplemented
    a, b = _broadcast_tensors(s, None, [a, b])
    d = _inner_dim(dim, 1 + a.arr.ndim)
    if d is None or a.arr.shape[d] != 3:
        return NotImplemented
    A = [np.take(a.arr, i, axis=d) for i in range(3)]
    Bv = [np.take(b.arr, i, axis=d) for i in range(3)]
    mul = lambda u, v: _elementwise(torch.mul, u, v)
    sub = lambda u, v: _elementwise(torch.sub, u, v)
    comps = [sub(mul(A[1], Bv[2]), mul(A[2], Bv[1])), sub(mul(A[2], Bv[0]), mul(A[0], Bv[2])),
             sub(mul(A[0], Bv[1]), mul(A[1], Bv[0]))]
    if a.arr.ndim == 1:
        return Comp(_obj(comps, (3,)), s.B)
    return Comp(np.stack(comps, axis=d), s.B)


def _matmul(s, target, a, b):
    """[B,n,m] @ [B,m,k] (either a constant [n,m] / [m,k]), as explicit sums."""
    A = a.arr if isinstance(a, Comp) else (_const_arr(a) if isinstance(a, Tensor) and not s.is_batched(a) else None)
    Bm = b.arr if isinstance(b, Comp) else (_const_arr(b) if isinstance(b, Tensor) and not s.is_batched(b) else None)
    if A is None or Bm is None or A.ndim != 2 or Bm.ndim != 2 or A.shape[1] != Bm.shape[0]:
        return NotImplemented
    n, m = A.shape
    k = Bm.shape[1]
    out = np.empty((n, k), dtype=object)
    for i in range(n):
        for j in range(k):
            acc = A[i, 0] * Bm[0, j]
            for q in range(1, m):
                acc = acc + A[i, q] * Bm[q, j]
            out[i, j] = acc
    return Comp(out, s.B)


def _det(m: np.ndarray):
    """Determinant of a k×k object array of [B] tensors (Laplace expansion along the first row; k ≤ 4)."""
    k = m.shape[0]
    if k == 1:
        return m[0, 0]
    if k == 2:
        return m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
    acc = None
    for j in range(k):
        term = m[0, j] * _det(np.delete(np.delete(m, 0, 0), j, 1))
        acc = term if acc is None else (acc + term if j % 2 == 0 else acc - term)
    return acc


def _inverse_arr(a: np.ndarray) -> tuple[np.ndarray, object]:
    """(inverse, determinant) of an n×n object array of [B] tensors by the adjugate: inv[j, i] =
    (−1)^(i+j) det(minor i, j) / det."""
    n = a.shape[0]
    det = _det(a)
    if n == 1:
        return _obj([1.0 / det], (1, 1)), det
    rdet = 1.0 / det
    out = np.empty((n, n), dtype=object)
    for i in range(n):
        for j in range(n):
            cof = _det(np.delete(np.delete(a, i, 0), j, 1))
            out[j, i] = (cof if (i + j) % 2 == 0 else -cof) * rdet
    return out, det


def _inv_ex(s, target, x, *, check_errors=False):
    """linalg.inv_ex of [B,n,n] (n ≤ 4) by cofactors: (inverse, info), info [B] int32 nonzero where the
    determinant is zero (LU's info names the first zero pivot; here 1). The values are the LU inverse's to
    the round-off of the matrix's condition."""
    if not isinstance(x, Comp) or x.arr.ndim != 2 or x.arr.shape[0] != x.arr.shape[1] or x.arr.shape[0] > 4 \
            or check_errors:
        return NotImplemented
    inv, det = _inverse_arr(x.arr)
    return Comp(inv, s.B), Comp(_obj([(det == 0).to(torch.int32)], ()), s.B)


def _inv(s, target, x):
    out = _inv_ex(s, target, x)
    return out if out is NotImplemented else out[0]


LINALG_RULES = {
    aten.linalg_cross.default: _cross,
    aten.matmul.default: _matmul,
    aten.bmm.default: _matmul,
    aten.linalg_inv_ex.default: _inv_ex,
    aten.linalg_inv.default: _inv,
}
