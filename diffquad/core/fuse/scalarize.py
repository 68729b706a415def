"""The exported period rewritten on per-env component vectors: every [B, 3], [B, 4], [B, 3, 3] field as 3, 4
or 9 tensors of shape [B].

Inductor's CPU backend vectorises a loop along its innermost contiguous dimension: for the period's [B, 3]
and [B, 4] fields that is a dimension of 3 or 4, so each AVX2 vector of 8 lanes is a third to a half full
and its loads go through a masked scalar copy, and the hundreds of small buffers between the fused loops
each sweep memory. Written on [B] components, the whole period is one iteration space: inductor fuses it
into few loops along the batch, 8 envs per vector, with contiguous loads.

`scalarized(gm, batch)` returns a function of the same flat inputs as the exported module `gm` (`torch.
export`'s `ExportedProgram.module()`) with the same outputs, that runs `gm`'s graph node by node on
components (`Comp`: an object array of [B] tensors over the non-batch dimensions of a tensor whose first
dimension is the batch): selects, slices, views, stacks and concatenations rearrange the array, pointwise
ops and reductions over non-batch dimensions act component by component, small matrix products become
explicit sums. Any other op (one that mixes envs, a gather along the batch, a tensor whose batch dimension
is not the first) gets its inputs stacked back into tensors and runs as it is; its result is split again.
The values are those of the graph up to float32 round-off (sums of 3 or 4 terms in a fixed order). Tracing
the returned function with `torch.export` gives the graph that `diffquad.evaluation.artifact` compiles.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from diffquad.core.fuse.component_linalg import LINALG_RULES
from diffquad.core.fuse.components import RULES as _RULES
from diffquad.core.fuse.components import Comp, is_pointwise, leaves, pointwise, split

RULES = {**_RULES, **LINALG_RULES}

#: a field with more components per env stays a tensor
MAX_COMPONENTS = 64
#: the smallest batch rewritten (+1): a batch dimension is told from the others by its size, so it must not
#: equal any other dimension of the period's tensors (state 17, rotors 4, ...)
MIN_BATCH = 64
#: ops whose operands may be Comps of different batches (their rules check)
_MIXED_BATCHES = (torch.ops.aten.cat.default,)


def batch_sizes(gm: torch.fx.GraphModule, batch: int) -> frozenset:
    """The batch and its sub-batches among the graph's inputs: leading dims above `MIN_BATCH` that divide
    `batch` (the slices of a stack of controllers, each with its own tensors)."""
    out = {batch}
    for n in gm.graph.nodes:
        v = n.meta.get("val") if n.op == "placeholder" else None
        if isinstance(v, Tensor) and v.dim() >= 1 and MIN_BATCH < v.shape[0] < batch and batch % v.shape[0] == 0:
            out.add(int(v.shape[0]))
    return frozenset(out)


class _Scalarizer:
    """The rewrite's state: `batches`, the batch sizes of the graph (the whole batch and the sub-batches a
    stack of controllers slices it into); `B`, the batch of the op being rewritten (its components')."""

    def __init__(self, batch: int, batches: frozenset = frozenset()) -> None:
        self.B = batch
        self.batches = frozenset(batches) | {batch}

    # ------------------------------------------------------------------ classification
    def is_batch(self, n) -> bool:
        """Whether a size is one of the batches (a symbolic size, e.g. data-dependent, counts as one: what
        has it stays a tensor)."""
        return not isinstance(n, int) or n in self.batches

    def is_batched(self, t: Tensor) -> bool:
        return any(self.is_batch(n) for n in tuple(t.shape))

    def wrap(self, v):
        """A computed value as a Comp where it is a batch-first field small enough."""
        if isinstance(v, Tensor) and v.dim() >= 1 and all(isinstance(n, int) for n in v.shape) \
                and v.shape[0] in self.batches and not any(n in self.batches for n in v.shape[1:]) \
                and v.numel() // v.shape[0] <= MAX_COMPONENTS:
            return split(v, v.shape[0])
        if isinstance(v, (list, tuple)):
            return type(v)(self.wrap(x) for x in v)
        return v

    @staticmethod
    def unwrap(v):
        if isinstance(v, Comp):
            return v.tensor()
        if isinstance(v, (list, tuple)):
            return type(v)(_Scalarizer.unwrap(x) for x in v)
        return v

    # ------------------------------------------------------------------ dispatch
    def call(self, target, args, kwargs):
        sizes = {a.batch for a in leaves(args, kwargs) if isinstance(a, Comp)}
        if len(sizes) == 1 or (sizes and target in _MIXED_BATCHES):
            self.B = max(sizes)  # the rules build their results' Comps of this batch
            fn = RULES.get(target)
            if fn is None and is_pointwise(target):
                fn = pointwise
            if fn is not None:
                out = fn(self, target, *args, **kwargs)
                if out is not NotImplemented:
                    return out
        return self.wrap(target(*self.unwrap(args), **self.unwrap(kwargs)))


def _cast(x: Comp, dtype: torch.dtype) -> Comp:
    if all(t.dtype == dtype for t in x.arr.reshape(-1)):
        return x
    out = np.empty(x.arr.shape, dtype=object)
    for idx in np.ndindex(*x.arr.shape):
        out[idx] = x.arr[idx].to(dtype)
    return Comp(out, x.batch)


def scalarized(gm: torch.fx.GraphModule, batch: int):
    """`gm`'s flat function run on components (module docstring): flat inputs → the same outputs."""

    class Run(torch.fx.Interpreter):
        def __init__(self):
            super().__init__(gm)
            self.s = _Scalarizer(batch, batch_sizes(gm, batch))

        def run_node(self, n):
            out = super().run_node(n)
            val = n.meta.get("val")
            if isinstance(out, Comp) and isinstance(val, Tensor):  # the graph's dtype (a 0-d constant
                out = _cast(out, val.dtype)  # component does not promote a [B] one as a [3] tensor does)
            return out

        def placeholder(self, target, args, kwargs):
            return self.s.wrap(super().placeholder(target, args, kwargs))

        def get_attr(self, target, args, kwargs):
            return self.s.wrap(super().get_attr(target, args, kwargs))

        def call_function(self, target, args, kwargs):
            return self.s.call(target, args, kwargs)

        def call_module(self, target, args, kwargs):
            if target == "_guards_fn":  # export's input guards: checked by the tracer itself
                return None
            return self.s.wrap(super().call_module(target, *_Scalarizer.unwrap((args, kwargs))))

        def call_method(self, target, args, kwargs):
            return self.s.wrap(super().call_method(target, *_Scalarizer.unwrap((args, kwargs))))

        def output(self, target, args, kwargs):
            return _Scalarizer.unwrap(super().output(target, args, kwargs))

    def fn(*flat):
        return Run().run(*flat)

    return fn
