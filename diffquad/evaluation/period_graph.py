"""One control period of the closed loop as a pure function of tensors, traced with `torch.export`.

The period is what `fly` does between two trajectory samples: sensors (`observe`), controller, allocation and
the simulator's step (`QuadSim.traced_steps`: its substeps, disturbances, latency ring buffer and divergence
masking). Its inputs are every tensor the flight's objects hold (`diffquad.evaluation.slots`: simulator,
controller, allocator, reference, sensor noise) and the period's random draws; its outputs the rotor speed
command and the tensors the period replaced. The draws are the `torch.randn` and `torch.rand` calls of an
eager period
(sensor noise, motor noise, turbulence), recorded once (`record_draws`) and made eagerly before each call of
the graph from the same generators in the same order, so the graph sees the eager flight's noise.

`trace` exports the period (non-strict `torch.export`) and returns it with its `Layout`, which says where
each output goes; `Runner` flies periods through any callable of that signature (the exported program, or
an AOTInductor package loaded from disk: `diffquad.evaluation.artifact`). What cannot be captured this way
(a host sync in the controller, Python state that changes from period to period, another random op) raises `NotCapturable`.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from diffquad.control.allocation import Allocator
from diffquad.control.sensors import observe
from diffquad.core.checks import first_line
from diffquad.evaluation import slots as sl

_STEPS = ("sim", ("a", "steps"))  # the simulator's Python step counter: the one value a period may change
_RANDOM_OPS = ("rand", "randn", "randint", "normal", "bernoulli", "uniform", "exponential", "multinomial",
               "poisson", "native_dropout", "randperm")


class NotCapturable(RuntimeError):
    """The period cannot be one graph of its tensors (the message says why)."""


@dataclass
class Layout:
    """How the graph's tensors map to the flight's objects (JSON-serialisable, saved with an artifact).
    inputs: the number of unique tensor inputs (then one input per draw); draws: (function name, generator
    path or None, size, dtype) per `torch.randn` / `torch.rand` call; outputs[k]: the unique input that output k + 1 replaces (output 0 is
    the command); aliases: (unique input, source input) for a tensor replaced by another input's value;
    ref: the unique inputs of the reference, in `walk` order; arrangement: the inputs' memory layout
    ("row" or "batch": `arrange`)."""

    inputs: int
    draws: list
    outputs: list
    aliases: list
    ref: list
    arrangement: str = "row"

    def to_json(self) -> dict:
        return asdict(self)


def batch_major(t: Tensor, batch: int) -> Tensor:
    """`t` stored with its first dimension of size `batch` fastest (the others in their order): a [B,3] field
    as three contiguous rows of B values, the layout the component-wise graph (`scalarize`) reads and writes
    with contiguous vector loads. A copy unless `t` is laid out so already; a tensor without a batch
    dimension is made contiguous."""
    if t.dim() < 2 or batch not in t.shape:
        return t.contiguous()
    d = t.shape.index(batch)
    order = [i for i in range(t.dim()) if i != d] + [d]
    moved = t.permute(order)
    if moved.is_contiguous():
        return t
    return moved.contiguous().permute([order.index(i) for i in range(t.dim())])


def arrange(t: Tensor, batch: int, arrangement: str) -> Tensor:
    """`t` in the graph's input layout: "batch" (`batch_major`) or "row" (contiguous)."""
    return batch_major(t, batch) if arrangement == "batch" else t.contiguous()


def roots_of(sim, controller, alloc: Allocator, ref, noise, generator) -> dict:
    return {"sim": sim, "ctrl": controller, "alloc": alloc, "ref": ref, "noise": noise, "gen": generator}


def one_period(roots: dict) -> Tensor:
    """The closed loop's period on the objects of `roots`: observe, control, allocate, step."""
    sim, ctrl = roots["sim"], roots["ctrl"]
    obs = observe(sim, roots["noise"], roots["gen"])
    cmd = roots["alloc"].rotor_speeds(ctrl(obs, roots["ref"]), ctrl.output_level)
    sim.step(cmd)
    return cmd


# ---------------------------------------------------------------------- random draws
_REPLAYED = ("randn", "rand")  # the torch functions whose draws are made outside the graph


@contextmanager
def _random_as(make):
    """`torch.randn` and `torch.rand` replaced by `make(name, real function)` inside."""
    saved = {n: getattr(torch, n) for n in _REPLAYED}
    for n, f in saved.items():
        setattr(torch, n, make(n, f))
    try:
        yield
    finally:
        for n, f in saved.items():
            setattr(torch, n, f)


def _size(args) -> tuple:
    size = args[0] if len(args) == 1 and isinstance(args[0], (tuple, list, torch.Size)) else args
    return tuple(int(n) for n in size)


@contextmanager
def record_draws(generator_paths: dict[int, sl.Path], specs: list):
    """Append to `specs` the (function, generator path, size, dtype) of each `torch.randn` / `torch.rand`
    call inside (drawn for real); a generator not among `generator_paths` (id → path) cannot be replayed."""

    def make(name, real):
        def fn(*args, generator=None, dtype=None, **kw):
            if generator is not None and id(generator) not in generator_paths:
                raise NotCapturable(f"torch.{name} with a generator outside the flight's objects")
            specs.append((name, None if generator is None else generator_paths[id(generator)], _size(args),
                          str(dtype or torch.get_default_dtype())))
            return real(*args, generator=generator, dtype=dtype, **kw)

        return fn

    with _random_as(make):
        yield


def _dtype(name: str) -> torch.dtype:
    return getattr(torch, name.split(".")[-1])


def draw(roots: dict, specs: list, device) -> list[Tensor]:
    """The draws of `specs`, made now (eagerly) from the flight's generators."""
    out = []
    for name, path, size, dtype in specs:
        g = None if path is None else sl.get(roots, path)
        out.append(getattr(torch, name)(size, generator=g, dtype=_dtype(dtype), device=device))
    return out


def generator_paths(roots: dict, walked: sl.Slots) -> dict[int, sl.Path]:
    return {id(sl.get(roots, p)): p for p, d in walked.structure if d == "generator"}


# ---------------------------------------------------------------------- tracing
def _layout_of(before: sl.Slots, after: sl.Slots, placeholders: list, ref_inputs: list, specs,
               arrangement: str) -> tuple:
    """(Layout, new output tensors) from the slots before and after a traced period."""
    pos = {id(t): u for u, t in enumerate(placeholders)}
    new_of: dict[int, object] = {}
    for j, t in enumerate(_values(after)):
        u = before.index[j]
        prev = new_of.setdefault(u, t)
        if prev is not t:
            raise NotCapturable(f"two paths to one tensor diverge in a period ({sl._show(before.paths[j])})")
    outputs, aliases, tensors = [], [], []
    for u, t in sorted(new_of.items()):
        if t is placeholders[u]:
            continue
        if id(t) in pos:
            aliases.append([u, pos[id(t)]])
        else:
            outputs.append(u)
            tensors.append(t)
    return Layout(len(placeholders), [list(s) for s in specs], outputs, aliases, ref_inputs, arrangement), tensors


def _values(s: sl.Slots) -> list:
    return [s.tensors[u] for u in s.index]


def _check_same_structure(before: sl.Slots, after: sl.Slots) -> None:
    if before.paths != after.paths:
        raise NotCapturable("the period adds or removes tensors of the flight's objects")
    a = [x for x in before.structure if x[0] != _STEPS]
    b = [x for x in after.structure if x[0] != _STEPS]
    for x, y in zip(a, b):
        if x != y:
            raise NotCapturable(f"the period changes {sl._show(x[0])} ({x[1]} → {y[1]}): Python state that "
                                "a graph would freeze")
    if len(a) != len(b):
        raise NotCapturable("the period changes the structure of the flight's objects")


class _Period(torch.nn.Module):
    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, *flat):
        return self.fn(*flat)


def trace(roots: dict, specs: list, scalarize: bool = False, grad: bool = False):
    """Export one period of `roots` (after an eager one has run: lazy set-up done, `specs` recorded) →
    (`torch.export.ExportedProgram`, `Layout`, example inputs). The objects are left as they were.
    grad: tensors of the flight may require grad (the graph is traced on detached copies; its ATen ops are
    differentiated where it runs, e.g. through `torch.compile`); otherwise such a tensor is refused.
    scalarize: export it once more as `diffquad.core.fuse.scalarize.scalarized` runs it, on per-env
    components (the form inductor's CPU loops vectorise along the batch; for batches above
    `scalarize.MIN_BATCH`, where no other dimension has the batch's size)."""
    sim = roots["sim"]
    before = sl.walk(roots)
    if not grad and any(t.requires_grad for t in before.tensors):
        raise NotCapturable("a tensor of the flight requires grad (the exported period has no autograd)")
    ref_inputs = [u for p, u in zip(before.paths, before.index) if p[0] == "ref"]
    got = {}

    def fn(*flat):
        placeholders, draws = list(flat[:len(before.tensors)]), list(flat[len(before.tensors):])
        for p, u in zip(before.paths, before.index):
            sl.put(roots, p, placeholders[u])
        it = iter(draws)
        with _random_as(lambda name, real: lambda *a, **k: next(it)):
            cmd = one_period(roots)
        after = sl.walk(roots)
        _check_same_structure(before, after)
        got["layout"], tensors = _layout_of(before, after, placeholders, ref_inputs, specs, how)
        return (cmd, *tensors)

    # the example draws are zeros: drawing them would advance the flight's generators
    how, B = ("batch" if scalarize else "row"), sim.batch_size
    example = [arrange(t.detach(), B, how) for t in before.tensors] + [
        arrange(torch.zeros(size, dtype=_dtype(dtype), device=sim.device), B, how) for _, _, size, dtype in specs]
    try:
        ep = torch.export.export(_Period(fn), tuple(example), strict=False)
    except NotCapturable:
        raise
    except Exception as e:  # export's many failure types: a host sync, an unsupported op
        raise NotCapturable(f"torch.export failed ({first_line(e)})") from e
    finally:
        _put_back(roots, before)
    _check_no_random_ops(ep)
    _check_constants(ep)
    if scalarize:
        ep = _rescalarized(ep, sim.batch_size, example)
    return ep, got["layout"], example


def _rescalarized(ep, batch: int, example: list):
    from diffquad.core.fuse.scalarize import scalarized

    try:
        return torch.export.export(_Period(scalarized(ep.module(), batch)), tuple(example), strict=False)
    except Exception as e:
        raise NotCapturable(f"the component-wise period failed to export ({first_line(e)})") from e


def _put_back(roots: dict, before: sl.Slots) -> None:
    """The objects' tensors and Python values as `before` found them (where the trace left their paths)."""
    for p, v in [*zip(before.paths, before.tensors_per_path()), *before.atoms]:
        try:
            sl.put(roots, p, v)
        except (AttributeError, KeyError, IndexError, TypeError):
            pass  # a path the failed trace removed: that object is not captured anyway


def _check_constants(ep) -> None:
    """The graph's constants are the small tensors the period makes from Python numbers (e.g. gravity); a
    larger one is a tensor it read from outside the flight's objects, whose values a graph would freeze."""
    for name, t in ep.constants.items():
        if isinstance(t, Tensor) and t.numel() > 16:
            raise NotCapturable(f"the period reads a tensor of shape {tuple(t.shape)} that is not among the "
                                f"flight's objects ({name})")


def _check_no_random_ops(ep) -> None:
    for node in ep.graph.nodes:
        name = str(node.target).split(".")
        if node.op == "call_function" and len(name) > 1 and name[-2] in _RANDOM_OPS:
            raise NotCapturable(f"the period draws random numbers with {node.target} (only torch.randn and "
                                "torch.rand are replayed)")


# ---------------------------------------------------------------------- running
def boxed(fn):
    """`fn(*inputs)` as a function of the list of inputs (the calling convention of `Runner`)."""
    return lambda inputs: fn(*inputs)


def unique_inputs(walked: sl.Slots, index: list[int], n: int) -> list[Tensor]:
    """The graph's `n` inputs from the objects' tensors when the graph numbers their paths by `index` (path j
    holds input index[j]), not by the tensors the objects hold now: every path of one input must hold one
    tensor (else `NotCapturable`); one tensor the objects hold at the paths of two inputs (the hover state's
    zeros at a reset, which the first step makes distinct) is each later input's own copy."""
    if len(index) != len(walked.paths):
        raise NotCapturable(f"the flight has {len(walked.paths)} tensor paths, the graph's index {len(index)}")
    out: list = [None] * n
    for j, (t, u) in enumerate(zip(walked.tensors_per_path(), index)):
        if out[u] is None:
            out[u] = t
        elif out[u] is not t:
            raise NotCapturable(f"{sl._show(walked.paths[j])} holds another tensor than the graph's input {u}")
    if any(t is None for t in out):
        raise NotCapturable("the graph's index leaves inputs without a path")
    seen: set[int] = set()
    for u, t in enumerate(out):
        if id(t) in seen:
            out[u] = t.clone()
        seen.add(id(t))
    return out


class Runner:
    """Flies periods of `roots` through `fn` (a callable of the list of the traced inputs → the outputs:
    a loaded AOTInductor package's run, or `boxed(exported program's module)`) laid out by `layout`; keeps the
    current inputs and writes every replaced tensor back into the objects after each period (the trajectory,
    the recording and the caller see the flight as an eager one leaves it). index: the graph's input of each
    of the objects' tensor paths (`unique_inputs`; default: the tensors the objects hold now, one input
    each)."""

    def __init__(self, roots: dict, layout: Layout, fn, index: list[int] | None = None) -> None:
        walked = sl.walk(roots)
        index = walked.index if index is None else list(index)
        tensors = walked.tensors if index is walked.index else unique_inputs(walked, index, layout.inputs)
        if len(tensors) != layout.inputs:
            raise NotCapturable(f"the flight holds {len(tensors)} tensors, the graph takes {layout.inputs}")
        self.roots, self.layout, self.fn = roots, layout, fn
        self.batch = roots["sim"].batch_size
        self.cur = [self._arranged(t) for t in tensors]
        self.paths_of: dict[int, list] = {}
        for p, u in zip(walked.paths, index):
            self.paths_of.setdefault(u, []).append(p)
        self.changed = sorted(set(layout.outputs) | {u for u, _ in layout.aliases})
        self.device = roots["sim"].device

    def period(self, ref) -> Tensor:
        """One period with the reference `ref` (a `FlatRef` like the traced one) → the command [B,4]."""
        lay, cur = self.layout, self.cur
        for u, v in zip(lay.ref, sl.walk({"ref": ref}).tensors_per_path()):
            cur[u] = self._arranged(v)
        outs = self.fn([*cur, *map(self._arranged, draw(self.roots, lay.draws, self.device))])
        new = list(cur)
        for u, src in lay.aliases:
            new[u] = cur[src]
        for u, t in zip(lay.outputs, outs[1:]):
            new[u] = self._arranged(t)
        self.cur = new
        for u in self.changed:
            for p in self.paths_of[u]:
                sl.put(self.roots, p, new[u])
        self.roots["sim"].steps += 1
        return outs[0]

    def _arranged(self, t: Tensor) -> Tensor:
        return arrange(t, self.batch, self.layout.arrangement)
