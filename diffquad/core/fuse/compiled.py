"""A function of the simulator (an RK4 substep with its masking) compiled on per-env components.

`components_compiled(fn)` returns a function with `fn`'s signature whose calls go through, per batch size,
static arguments and tensor shapes, one graph built on first use: `fn` exported with `torch.export` (the
tensors of its arguments as inputs; floats, flags and the `Terms` static), rewritten on per-env [B] vectors
(`diffquad.core.fuse.scalarize`: every [B,3], [B,4], [B,3,3] field as 3, 4, 9 tensors of shape [B]), traced
once more into a flat ATen graph (`make_fx`) and compiled by `torch.compile` (inductor's C++ loops along the
batch, 8 envs per AVX2 vector; autograd through AOT autograd). The outputs are stored batch-major (each
component a contiguous row of B values: `Comp.tensor`); an input so stored is read with contiguous loads.

A batch of `MIN_BATCH` envs or fewer (where the batch cannot be told from the other dimensions by its size)
goes through `torch.compile` of `fn` as it is (`diffquad.core.sim.compiled_or_eager`). Where the export, the
rewrite or the compile fails, the first failure warns once, naming it, and every later call runs `fn`
eagerly (as `compiled_or_eager` does).
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor
from torch.utils import _pytree as pytree

from diffquad.core.checks import first_line
from diffquad.core.fuse.scalarize import MIN_BATCH, scalarized

#: inductor's CPU loops are vectorised along the batch even where some inputs are read with a stride (a row-major
#: [B,3] field, the command [B,4]): by default inductor keeps a loop scalar from 35 strided accesses on
INDUCTOR_OPTIONS = {"cpp.enable_tiling_heuristics": False, "max_fusion_size": 100000}


class _Flat(torch.nn.Module):
    """`fn` as a module of its flat tensors (what `torch.export` takes)."""

    def __init__(self, fn) -> None:
        super().__init__()
        self.fn = fn

    def forward(self, *tensors):
        return self.fn(*tensors)


def _graph(fn, leaves: list, spec, where: list[int], batch: int):
    """The flat ATen graph of `fn` on components, of the tensors at the leaf positions `where`."""
    from torch.fx.experimental.proxy_tensor import make_fx

    def flat(*tensors):
        ls = list(leaves)
        for i, t in zip(where, tensors):
            ls[i] = t
        return fn(*pytree.tree_unflatten(ls, spec))

    # distinct copies: export takes the same tensor passed twice (x0 and x of a 1-substep period) as one input
    example = tuple(leaves[i].detach().clone() for i in where)
    with torch.no_grad():
        ep = torch.export.export(_Flat(flat), example, strict=False)
        return make_fx(scalarized(ep.module(), batch))(*example)


def batch_major(x: Tensor) -> Tensor:
    """A tensor [B, ...] stored batch-major (the batch fastest: each component a contiguous row of B values,
    what the graphs of `components_compiled` write, so a state fed back is read with contiguous loads); `x`
    itself where it is so already, broadcast along the batch (stride 0: read as one value), or has
    `MIN_BATCH` rows or fewer (those batches are not rewritten)."""
    if x.dim() < 2 or x.shape[0] <= MIN_BATCH or x.stride(0) in (0, 1):
        return x
    order = [*range(1, x.dim()), 0]
    return x.permute(order).contiguous().permute([x.dim() - 1, *range(x.dim() - 1)])


def model_arranger():
    """A function that returns a `VehicleModel` (a NamedTuple of tensors [B, ...]) with every field
    `batch_major`, the last one's copy reused while the same model object comes back with its tensors
    unchanged (version counters) and none requires grad (then every call copies, so gradients reach it)."""
    last: list = [None, None, None]  # model, its fields' versions, its arranged copy

    def arrange(m):
        if any(t.requires_grad for t in m):
            return type(m)(*(batch_major(t) for t in m))
        versions = tuple(t._version for t in m)
        if last[0] is not m or last[1] != versions:
            last[:] = [m, versions, type(m)(*(batch_major(t) for t in m))]
        return last[2]

    return arrange


def components_compiled(fn, small=None):
    """`fn` (a function of tensors, NamedTuples of tensors and static Python values, returning a tensor or a
    tuple of tensors) through graphs compiled on per-env components (module docstring). `small`: what runs a
    batch of `MIN_BATCH` envs or fewer (default: `fn` through `compiled_or_eager`)."""
    from diffquad.core.sim import compiled_or_eager  # sim imports this module at first use only

    small = compiled_or_eager(fn) if small is None else small
    graphs: dict = {}  # key → compiled flat graph
    layouts: list = []  # (spec, tensor leaf positions, static leaf positions) of each argument structure seen
    failed: list = []

    def layout(spec, leaves) -> tuple[int, list[int], list[int]]:
        """(number of the argument structure `spec`, its tensor and its static leaf positions), found by
        comparing the trees (no string or hash of the spec per call)."""
        for n, (s, where, static) in enumerate(layouts):
            if s == spec:
                return n, where, static
        where = [i for i, v in enumerate(leaves) if isinstance(v, Tensor)]
        seen = set(where)
        layouts.append((spec, where, [i for i in range(len(leaves)) if i not in seen]))
        return len(layouts) - 1, where, layouts[-1][2]

    def call(*args):
        leaves, spec = pytree.tree_flatten(args)
        n, where, static = layout(spec, leaves)
        tensors = [leaves[i] for i in where]
        batch = tensors[0].shape[0] if tensors and tensors[0].dim() else 0
        if failed or batch <= MIN_BATCH:
            return (fn if failed else small)(*args)
        key = (n, tuple([leaves[i] for i in static]), tuple([(t.shape, t.dtype, t.device) for t in tensors]))
        try:
            g = graphs.get(key)
            if g is None:
                g = torch.compile(_graph(fn, leaves, spec, where, batch), fullgraph=True, dynamic=False,
                                  options=INDUCTOR_OPTIONS)
                out = g(*tensors)
                graphs[key] = g
                return out
        except Exception as e:  # noqa: BLE001 - export, rewrite or backend failure: eager is the fallback
            warnings.warn(f"the simulator compiled on components failed ({first_line(e, 200)}); running it "
                          "eagerly", RuntimeWarning, stacklevel=3)
            failed.append(e)
            return fn(*args)
        return g(*tensors)

    return call
