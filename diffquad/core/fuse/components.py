"""Component-wise forms of the ATen ops of an exported period (`diffquad.core.fuse.scalarize`).

`Comp` holds a tensor [B, *inner] as an object array of shape `inner` whose items are [B] tensors (or 0-d
tensors, constant over the batch). `RULES` maps an op to its component-wise form (`rule(s, op, *args,
**kwargs)` with `s` the scalarizer, which knows the batch size; `NotImplemented` where the arguments are
not of the form the rule handles: the op then runs on stacked tensors); `pointwise` handles every op
`is_pointwise` names.
"""

from __future__ import annotations

import operator

import numpy as np
import torch
from torch import Tensor

aten = torch.ops.aten


class Comp:
    """A tensor [B, *inner] as an object array of shape `inner` whose items are [B] tensors (or 0-d tensors,
    constant over the batch); `dtype` of the items."""

    __slots__ = ("arr", "batch")

    def __init__(self, arr: np.ndarray, batch: int) -> None:
        self.arr, self.batch = arr, batch

    @property
    def inner(self) -> tuple:
        return self.arr.shape

    def tensor(self) -> Tensor:
        """The components stacked back into one [B, *inner] tensor, stored batch-major (`period_graph.
        batch_major`: each component a contiguous row of B values, written with contiguous stores)."""
        B, inner = self.batch, self.arr.shape
        items = [x.expand(B) for x in self.arr.reshape(-1)]
        if not inner:
            return items[0]
        rows = torch.stack(items, 0).reshape(*inner, B)
        return rows.permute(len(inner), *range(len(inner)))


def _obj(items, shape) -> np.ndarray:
    a = np.empty(len(items), dtype=object)
    for i, x in enumerate(items):
        a[i] = x
    return a.reshape(shape)


def split(t: Tensor, batch: int) -> Comp:
    """A [B, *inner] tensor as its components."""
    inner = tuple(t.shape[1:])
    flat = t.reshape(batch, -1) if inner else t.reshape(batch, 1)
    return Comp(_obj([flat[:, i] for i in range(flat.shape[1])], inner), batch)


def _const_arr(t: Tensor) -> np.ndarray:
    """A tensor without a batch dimension as an object array of its 0-d elements."""
    flat = t.reshape(-1)
    return _obj([flat[i] for i in range(flat.numel())], tuple(t.shape))


def leaves(args, kwargs):
    for a in list(args) + list(kwargs.values()):
        if isinstance(a, (list, tuple)):
            yield from a
        else:
            yield a


# ---------------------------------------------------------------------- pointwise
_POINTWISE_NAMES = {
    "add", "sub", "mul", "div", "neg", "minimum", "maximum", "where", "clamp", "clamp_min", "clamp_max", "lt",
    "gt", "le", "ge", "eq", "ne", "bitwise_and", "bitwise_or", "bitwise_not", "bitwise_xor", "logical_and",
    "logical_or", "logical_not", "__and__", "__or__", "__xor__", "cos", "sin", "tan", "abs", "sqrt", "rsqrt",
    "isfinite", "isnan", "atan2", "atan", "asin", "acos", "pow", "reciprocal", "exp", "log", "tanh", "sign",
    "sigmoid", "rsub", "remainder", "fmod", "floor", "ceil", "round", "square", "relu", "copysign", "hypot",
    "erf", "expm1", "log1p", "sgn", "trunc", "frac", "nan_to_num", "masked_fill", "lerp", "clone",
    "alias", "detach", "lift_fresh_copy", "contiguous", "_to_copy",
}


def is_pointwise(target) -> bool:
    name = getattr(target, "__name__", "").split(".")[0]
    return name in _POINTWISE_NAMES


def _arr_of(s: object, v, ndim_out: int):
    """(object array aligned to the output's inner dims, or a Python value)."""
    if isinstance(v, Comp):
        return v.arr
    if isinstance(v, Tensor):
        if s.is_batched(v):
            return None
        if v.dim() == ndim_out:  # [1, ...] broadcast along the batch
            if v.shape[0] != 1:
                return None
            v = v[0]
        return _const_arr(v)
    return v


def pointwise(s: object, target, *args, **kwargs):
    ndim = 1 + max(a.arr.ndim for a in leaves(args, kwargs) if isinstance(a, Comp))
    for a in leaves(args, kwargs):
        if isinstance(a, Tensor) and a.dim() > ndim:
            return NotImplemented
    pos = [i for i, a in enumerate(args) if isinstance(a, (Comp, Tensor))]
    keys = [k for k, a in kwargs.items() if isinstance(a, (Comp, Tensor))]
    arrs = [_arr_of(s, args[i], ndim) for i in pos] + [_arr_of(s, kwargs[k], ndim) for k in keys]
    if any(a is None for a in arrs):
        return NotImplemented
    try:
        arrs = np.broadcast_arrays(*[np.asarray(a, dtype=object) if isinstance(a, np.ndarray) else a
                                     for a in arrs])
    except ValueError:
        return NotImplemented
    shape = arrs[0].shape
    out = np.empty(shape, dtype=object)
    for idx in np.ndindex(*shape):
        a = list(args)
        k = dict(kwargs)
        for j, i in enumerate(pos):
            a[i] = arrs[j][idx]
        for j, key in enumerate(keys):
            k[key] = arrs[len(pos) + j][idx]
        out[idx] = target(*a, **k)
    return Comp(out, s.B)


# ---------------------------------------------------------------------- structural ops
def _inner_dim(dim: int, ndim: int) -> int | None:
    """The index into the inner dims of tensor dim `dim` of an ndim-dimensional tensor (None: the batch)."""
    d = dim % ndim if ndim else 0
    return None if d == 0 else d - 1


def _select(s, target, x, dim, index):
    if not isinstance(x, Comp):
        return NotImplemented
    d = _inner_dim(dim, 1 + x.arr.ndim)
    if d is None:
        return NotImplemented
    return Comp(np.take(x.arr, index, axis=d), s.B) if x.arr.ndim > 1 else Comp(_obj([x.arr[index]], ()), s.B)


def _slice(s, target, x, dim=0, start=None, end=None, step=1):
    if not isinstance(x, Comp):
        return NotImplemented
    d = _inner_dim(dim, 1 + x.arr.ndim)
    if d is None:
        if (start in (None, 0)) and (end is None or end >= s.B) and step == 1:
            return x
        return _batch_slice(s, x, start, end, step)
    sl = [slice(None)] * x.arr.ndim
    sl[d] = slice(start, end, step)
    return Comp(x.arr[tuple(sl)], s.B)


def _batch_slice(s, x: Comp, start, end, step):
    """Envs start … end of every component (a stack's controller taking its slice of the batch), where that
    many envs are one of the graph's batches."""
    lo, hi = start or 0, s.B if end is None else end
    if not all(isinstance(v, int) for v in (lo, hi, step)):
        return NotImplemented
    hi = min(hi, s.B)
    if step != 1 or lo < 0 or hi - lo not in s.batches:
        return NotImplemented
    out = np.empty(x.arr.shape, dtype=object)
    for idx in np.ndindex(*x.arr.shape):
        t = x.arr[idx]
        out[idx] = t if t.dim() == 0 else t[lo:hi]
    return Comp(out, hi - lo)


def _batch_cat(s, tensors):
    """Comps one after the other along the batch (the stack's commands), where the total is a batch."""
    total = sum(t.batch for t in tensors)
    shapes = {t.arr.shape for t in tensors}
    if total not in s.batches or len(shapes) != 1:
        return NotImplemented
    out = np.empty(tensors[0].arr.shape, dtype=object)
    for idx in np.ndindex(*tensors[0].arr.shape):
        out[idx] = torch.cat([t.arr[idx].expand(t.batch) for t in tensors], 0)
    return Comp(out, total)


def _unsqueeze(s, target, x, dim):
    if not isinstance(x, Comp):
        return NotImplemented
    d = _inner_dim(dim, 2 + x.arr.ndim)
    if d is None:
        return NotImplemented
    return Comp(np.expand_dims(x.arr, d), s.B)


def _reshape_to(s, x, shape):
    shape = list(shape)
    if -1 in shape:
        known = int(np.prod([n for n in shape if n != -1]))
        shape[shape.index(-1)] = (s.B * int(np.prod(x.arr.shape))) // max(known, 1)
    if not shape or shape[0] != s.B:
        return NotImplemented
    return Comp(x.arr.reshape(tuple(shape[1:])), s.B)


def _view(s, target, x, shape):
    if not isinstance(x, Comp):
        return NotImplemented
    return _reshape_to(s, x, shape)


def _unflatten(s, target, x, dim, sizes):
    if not isinstance(x, Comp):
        return NotImplemented
    d = _inner_dim(dim, 1 + x.arr.ndim)
    if d is None:
        return NotImplemented
    inner = list(x.arr.shape)
    sizes = list(sizes)
    if -1 in sizes:
        known = int(np.prod([n for n in sizes if n != -1]))
        sizes[sizes.index(-1)] = inner[d] // known
    return Comp(x.arr.reshape(tuple(inner[:d] + sizes + inner[d + 1:])), s.B)


def _flatten(s, target, x, start_dim=0, end_dim=-1):
    if not isinstance(x, Comp):
        return NotImplemented
    n = 1 + x.arr.ndim
    a, b = start_dim % n, end_dim % n
    if a == 0:
        return NotImplemented
    inner = list(x.arr.shape)
    new = inner[:a - 1] + [int(np.prod(inner[a - 1:b]))] + inner[b:]
    return Comp(x.arr.reshape(tuple(new)), s.B)


def _expand(s, target, x, sizes, implicit=False):
    if not isinstance(x, Comp):
        return NotImplemented
    sizes = list(sizes)
    if len(sizes) != 1 + x.arr.ndim or sizes[0] not in (-1, s.B):
        return NotImplemented
    inner = tuple(x.arr.shape[i] if n == -1 else n for i, n in enumerate(sizes[1:]))
    return Comp(np.broadcast_to(x.arr, inner).copy(), s.B)


def _stack(s, target, tensors, dim=0):
    if not all(isinstance(t, Comp) for t in tensors):
        return NotImplemented
    d = _inner_dim(dim, 2 + tensors[0].arr.ndim)
    if d is None:
        return NotImplemented
    return Comp(np.stack([t.arr for t in tensors], axis=d), s.B)


def _cat(s, target, tensors, dim=0):
    if not all(isinstance(t, Comp) for t in tensors):
        return NotImplemented
    d = _inner_dim(dim, 1 + tensors[0].arr.ndim)
    if d is None:
        return _batch_cat(s, tensors)
    if tensors[0].arr.ndim == 0 or len({t.batch for t in tensors}) != 1:
        return NotImplemented
    return Comp(np.concatenate([t.arr for t in tensors], axis=d), s.B)


def _transpose(s, target, x, d0, d1):
    if not isinstance(x, Comp):
        return NotImplemented
    n = 1 + x.arr.ndim
    a, b = _inner_dim(d0, n), _inner_dim(d1, n)
    if a is None or b is None:
        return NotImplemented
    return Comp(np.swapaxes(x.arr, a, b), s.B)


def _permute(s, target, x, dims):
    if not isinstance(x, Comp):
        return NotImplemented
    n = 1 + x.arr.ndim
    dims = [d % n for d in dims]
    if dims[0] != 0:
        return NotImplemented
    return Comp(np.transpose(x.arr, [d - 1 for d in dims[1:]]), s.B)


def _broadcast_tensors(s, target, tensors):
    if not all(isinstance(t, Comp) for t in tensors):
        return NotImplemented
    arrs = np.broadcast_arrays(*[t.arr for t in tensors])
    return [Comp(a.copy(), s.B) for a in arrs]


def _split_with_sizes(s, target, x, sizes, dim=0):
    if not isinstance(x, Comp):
        return NotImplemented
    d = _inner_dim(dim, 1 + x.arr.ndim)
    if d is None:
        return NotImplemented
    cuts = np.cumsum(sizes)[:-1]
    return [Comp(a, s.B) for a in np.split(x.arr, cuts, axis=d)]


def _split(s, target, x, size, dim=0):
    if not isinstance(x, Comp):
        return NotImplemented
    d = _inner_dim(dim, 1 + x.arr.ndim)
    if d is None:
        return NotImplemented
    n = x.arr.shape[d]
    return _split_with_sizes(s, target, x, [min(size, n - i) for i in range(0, n, size)], dim)


def _unbind(s, target, x, dim=0):
    if not isinstance(x, Comp):
        return NotImplemented
    d = _inner_dim(dim, 1 + x.arr.ndim)
    if d is None:
        return NotImplemented
    return [Comp(np.take(x.arr, i, axis=d) if x.arr.ndim > 1 else _obj([x.arr[i]], ()), s.B)
            for i in range(x.arr.shape[d])]


def _like(value):
    def rule(s, target, x, *args, dtype=None, **kwargs):
        if not isinstance(x, Comp):
            return NotImplemented
        v = value if value is not None else args[0]
        dt = dtype or x.arr.flat[0].dtype
        c = torch.full((), v, dtype=dt, device=x.arr.flat[0].device)
        out = np.empty(x.arr.shape, dtype=object)
        for idx in np.ndindex(*x.arr.shape):
            out[idx] = c
        return Comp(out, s.B)

    return rule


def _identity(s, target, x, *args, **kwargs):
    return x if isinstance(x, Comp) else NotImplemented


def _to(s, target, x, *args, **kwargs):
    if not isinstance(x, Comp):
        return NotImplemented
    out = np.empty(x.arr.shape, dtype=object)
    for idx in np.ndindex(*x.arr.shape):
        out[idx] = target(x.arr[idx], *args, **kwargs)
    return Comp(out, s.B)


# ---------------------------------------------------------------------- reductions and products
def _reduce(op, finish=None, widen=False):
    """The rule of a reduction that folds the reduced components with `op` and maps `finish` over the result.
    `widen`: torch's sum of bool or integer tensors is int64 (a fold of `torch.add` on bool components would
    be a logical or, and would keep narrow integer types): its components are cast to int64 first."""

    def rule(s, target, x, dim=None, keepdim=False, *, dtype=None, **kw):
        if not isinstance(x, Comp) or dim is None:
            return NotImplemented
        if widen and dtype is None and x.arr.size and not x.arr.flat[0].dtype.is_floating_point \
                and not x.arr.flat[0].dtype.is_complex:
            dtype = torch.int64
        dims = [dim] if isinstance(dim, int) else list(dim)
        if not dims:
            return NotImplemented
        n = 1 + x.arr.ndim
        inner = [_inner_dim(d, n) for d in dims]
        if any(d is None for d in inner):
            return NotImplemented
        arr = x.arr
        if dtype is not None:
            arr = np.vectorize(lambda t: t.to(dtype), otypes=[object])(arr)
        for d in sorted(inner, reverse=True):
            parts = [np.take(arr, i, axis=d) for i in range(arr.shape[d])]
            acc = parts[0]
            for p in parts[1:]:
                acc = _elementwise(op, acc, p)
            arr = acc if isinstance(acc, np.ndarray) else _obj([acc], ())
            if keepdim:
                arr = np.expand_dims(arr, d)
        if finish is not None:
            arr = np.vectorize(finish, otypes=[object])(arr) if arr.ndim else _obj([finish(arr.item())], ())
        return Comp(arr, s.B)

    return rule


def _elementwise(op, a, b):
    if isinstance(a, np.ndarray):
        out = np.empty(a.shape, dtype=object)
        for idx in np.ndindex(*a.shape):
            out[idx] = op(a[idx], b[idx])
        return out
    return op(a, b)


def _norm(s, target, x, ord=2, dim=None, keepdim=False, *, dtype=None):
    if ord != 2:
        return NotImplemented
    sq = Comp(np.vectorize(lambda t: t * t, otypes=[object])(x.arr) if x.arr.ndim else
              _obj([x.arr.item() * x.arr.item()], ()), s.B) if isinstance(x, Comp) else None
    if sq is None:
        return NotImplemented
    return _reduce(torch.add, torch.sqrt)(s, target, sq, dim, keepdim, dtype=dtype)


def _getitem(s, target, x, i):
    return NotImplemented if not isinstance(x, (list, tuple)) else x[i]


RULES = {
    aten.select.int: _select,
    aten.slice.Tensor: _slice,
    aten.unsqueeze.default: _unsqueeze,
    aten.view.default: _view,
    aten.reshape.default: _view,
    aten._unsafe_view.default: _view,
    aten.unflatten.int: _unflatten,
    aten.flatten.using_ints: _flatten,
    aten.expand.default: _expand,
    aten.stack.default: _stack,
    aten.cat.default: _cat,
    aten.transpose.int: _transpose,
    aten.permute.default: _permute,
    aten.broadcast_tensors.default: _broadcast_tensors,
    aten.split_with_sizes.default: _split_with_sizes,
    aten.split.Tensor: _split,
    aten.unbind.int: _unbind,
    aten.zeros_like.default: _like(0.0),
    aten.ones_like.default: _like(1.0),
    aten.full_like.default: _like(None),
    aten.detach_.default: _identity,
    aten.detach.default: _identity,
    aten.alias.default: _identity,
    aten.clone.default: _identity,
    aten.contiguous.default: _identity,
    aten.lift_fresh_copy.default: _identity,
    aten.to.dtype: _to,
    aten.to.device: _identity,
    aten._to_copy.default: _to,
    aten.sum.dim_IntList: _reduce(torch.add, widen=True),
    aten.amax.default: _reduce(torch.maximum),
    aten.amin.default: _reduce(torch.minimum),
    aten.all.dim: _reduce(torch.logical_and),
    aten.any.dim: _reduce(torch.logical_or),
    aten.linalg_vector_norm.default: _norm,
    operator.getitem: _getitem,
}


def _assert_meta(s, target, x, *args, **kwargs):
    return None if isinstance(x, Comp) else NotImplemented


RULES[aten._assert_tensor_metadata.default] = _assert_meta




def _mul(s, target, a, b):
    """x · 1 is x (exactly): the unit coefficients of the rotation's bilinear forms cost no multiply."""
    if isinstance(b, (int, float)) and not isinstance(b, bool) and b == 1 and isinstance(a, Comp):
        return a
    if isinstance(a, (int, float)) and not isinstance(a, bool) and a == 1 and isinstance(b, Comp):
        return b
    return pointwise(s, target, a, b)


RULES[aten.mul.Tensor] = _mul
