"""The closed loop's whole period as one inductor graph with autograd: the compiled path of flights
whose gradients are wanted (opt-in: `diffquad.optim.rollout.fly_flight(..., compile="graph")`,
`train/tune_gains.py --compile graph`).

`fly(..., compile="graph")` flies its first period eagerly, then asks `period_runner` for a `Runner` of the
rest: the period of `diffquad.evaluation.period_graph` (sensors, controller, allocation and the simulator's
step with its substeps, disturbances and latency ring) exported with `torch.export` on detached copies of
the flight's tensors, rewritten on per-env components for batches of `MIN_BATCH` envs or more
(`diffquad.core.fuse.scalarize`: loops vectorised along the batch), and compiled by inductor with AOT
autograd, which differentiates the exported ATen graph: each period is one forward call of a few fused loops
and one such backward call, and the gains (or any tensor of the flight that requires grad) get their
gradients through the chain of periods. The draws are made eagerly from the flight's generators as in the
eager loop (`period_graph.draw`).

One compile per process for each key (`artifact.key_parts`: the objects' structure, every tensor's shape,
strides, dtype and whether it requires grad, the draws, the grad mode); later flights with the same key reuse
it. The exported period is saved pickled under `$DIFFQUAD_CACHE/graph/<key>.gm` (with `<key>.json`: its
layout and key), so a later process skips the export; it is compiled by inductor's `compile_fx` directly
(no dynamo trace) inside a tracing context with a shape environment, so inductor's FX graph cache and AOT
autograd's cache give a later process the generated forward and backward without compiling. What cannot be
captured or compiled warns once per controller kind and process and flies eagerly. An export or a compile
still running after `NOTICE_AFTER_S` seconds (a cold build: minutes) is announced on stderr (`NOTICE`), with
its time when it ends.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import threading
import time
import warnings
from pathlib import Path

import torch

from diffquad.core.checks import first_line
from diffquad.evaluation import artifact
from diffquad.evaluation import period_graph as pg

#: the smallest batch whose period is rewritten on components (smaller batches: the graph as exported; a
#: batch dimension is told from the others by its size, so it must not equal any other dimension: state
#: 17, rotors 4, latency ring, schedules)
MIN_BATCH = 64

#: what compiles the period's flat module (a `torch.compile` backend's signature: (gm, example inputs) →
#: callable); None: inductor (`torch._inductor.compile_fx.compile_fx`)
COMPILER = None
_compiled: dict[str, tuple[pg.Layout, object]] = {}  # key → (layout, compiled period)
_failed: set[str] = set()  # controller kinds whose period could not be compiled (warned once each)

#: seconds an export or compile may run before it is announced (a cache hit takes a few)
NOTICE_AFTER_S = 10.0


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


#: where the announcements go (a function of one line; None: nowhere)
NOTICE = _stderr


@contextlib.contextmanager
def announced(what: str):
    """Run the block; if it is still running after `NOTICE_AFTER_S` s, `NOTICE` says "<what>..." then, and
    how long it took at its end."""
    said, t0 = [], time.perf_counter()

    def say() -> None:
        if NOTICE is not None:
            said.append(True)
            NOTICE(f"{what}...")

    timer = threading.Timer(NOTICE_AFTER_S, say)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
        if said and NOTICE is not None:
            NOTICE(f"{what}: done in {time.perf_counter() - t0:.0f} s")


def scalarizes(batch: int) -> bool:
    return batch >= MIN_BATCH


def graph_dir() -> Path:
    """`$DIFFQUAD_CACHE/graph` (default `~/.cache/diffquad/graph`): the exported periods."""
    return artifact.cache_dir().parent / "graph"


def period_module(roots: dict, specs: list, key: str, parts: dict, label: str = "the flight"
                  ) -> tuple[torch.fx.GraphModule, pg.Layout]:
    """(flat module, Layout) of the flight's period: loaded from `graph_dir()` where an earlier process saved
    this key's, else traced (`period_graph.trace`, on components where `parts` says so), saved and loaded
    back (so every process compiles the same module, and inductor's caches find it). The module is saved
    pickled (its code and constants): `torch.export.load` of a period's program takes about a minute."""
    d = graph_dir()
    pkg, meta = d / f"{key}.gm", d / f"{key}.json"
    want = json.loads(json.dumps(parts, default=str))
    if not (pkg.is_file() and meta.is_file() and _meta_key(meta) == want):
        with announced(f"exporting the period of {label} (first run only, then loaded from {d})"):
            ep, layout, _ = pg.trace(roots, specs, scalarize=parts["scalarized"], grad=True)
        d.mkdir(parents=True, exist_ok=True)
        tmp = d / f".{key}.{os.getpid()}"
        torch.save(flat_module(ep), str(tmp) + ".gm")
        lay = layout.to_json()
        lay["draws"] = [[f, artifact._json_path(p), list(s), dt] for f, p, s, dt in layout.draws]
        Path(str(tmp) + ".json").write_text(json.dumps({"layout": lay, "key": parts}, default=str))
        os.replace(str(tmp) + ".gm", pkg)  # the module first: a json without its module is never read
        os.replace(str(tmp) + ".json", meta)
    info = json.loads(meta.read_text())
    return torch.load(str(pkg), weights_only=False), artifact._layout_from(info["layout"])


def _meta_key(meta: Path):
    try:
        return json.loads(meta.read_text()).get("key")
    except (OSError, ValueError):
        return None


def flat_module(ep) -> torch.fx.GraphModule:
    """The exported program as a GraphModule of its flat inputs returning the tuple of its flat outputs (the
    form inductor's `compile_fx` takes), export's input guards dropped (the key fixes the inputs)."""
    gm = ep.module()
    for n in list(gm.graph.nodes):
        if n.op == "call_module" and n.target == "_guards_fn":
            gm.graph.erase_node(n)
    gm.graph._codegen = torch.fx.graph.CodeGen()
    out = next(n for n in gm.graph.nodes if n.op == "output")
    vals = out.args[0]
    out.args = (tuple(vals) if isinstance(vals, (list, tuple)) else (vals,),)
    gm.graph.eliminate_dead_code()
    gm.graph._tracer_cls, gm.graph._tracer_extras = None, {}  # export's tracer: not rebuilt by unpickling
    return torch.fx.GraphModule(gm, gm.graph)  # only the attributes the graph reads (picklable: a cache key)


class _Compiled:
    """The flat module compiled by inductor (with AOT autograd) on its first call's inputs, whose
    requires_grad decide which gradients the backward computes; later calls must match them."""

    def __init__(self, gm: torch.fx.GraphModule, label: str = "the flight") -> None:
        self.gm, self.fn, self.grads, self.label = gm, None, None, label

    def __call__(self, inputs: list):
        grads = tuple(t.requires_grad for t in inputs)
        if self.fn is None or grads != self.grads:
            with announced(f"building the compiled period of {self.label} (first run only, then cached)"):
                self.fn = _compile(self.gm, list(inputs))
            self.grads = grads
        return self.fn(*inputs)


def _compile(gm: torch.fx.GraphModule, inputs: list):
    """`COMPILER(gm, inputs)` inside a tracing context with a shape environment, as dynamo calls its backend
    (without one inductor's FX graph cache and AOT autograd's cache are bypassed: every process would compile
    the graph again). The backward is compiled here too, not at the first backward call: a tuning step's
    backward time is charged to its budget (`diffquad.optim.methods`), the first flight's is not."""
    from torch._functorch import config as functorch_config
    from torch._guards import TracingContext, tracing
    from torch._subclasses.fake_tensor import FakeTensorMode
    from torch.fx.experimental.symbolic_shapes import ShapeEnv

    mode = FakeTensorMode(shape_env=ShapeEnv(), allow_non_fake_inputs=True)  # the graph's small constants
    fake = [mode.from_tensor(t, static_shapes=True) for t in inputs]
    with tracing(TracingContext(mode)), functorch_config.patch(force_non_lazy_backward_lowering=True):
        return (COMPILER or _inductor())(gm, fake)


def _inductor():
    from torch._inductor.compile_fx import compile_fx

    return compile_fx


def compiled_period(roots: dict, specs: list, kind: str = "") -> tuple[pg.Layout, object]:
    """(layout, compiled period: a function of the list of inputs) of the flight `roots` (after one eager
    period recorded `specs`; `kind`: the controller's, for the announcements), from this process's cache
    where an earlier flight had the same key."""
    parts = artifact.key_parts(roots, specs)
    parts["scalarized"] = scalarizes(roots["sim"].batch_size)
    parts["autograd"] = True
    parts["grad_mode"] = torch.is_grad_enabled()
    key = artifact.key_of(parts)
    if key not in _compiled:
        label = f"{kind or 'the flight'} for {roots['sim'].batch_size} envs"
        gm, layout = period_module(roots, specs, key, parts, label)
        _compiled[key] = (layout, _Compiled(gm, label))
    return _compiled[key]


def period_runner(roots: dict, specs: list, kind: str) -> pg.Runner | None:
    """A `Runner` of the flight's later periods through the compiled period, or None where the period
    cannot be captured (a warning, once per `kind` and process)."""
    if kind in _failed:
        return None
    try:
        layout, fn = compiled_period(roots, specs, kind)
        return pg.Runner(roots, layout, fn)
    except Exception as e:  # noqa: BLE001 - not capturable, ...: the caller flies eagerly
        warnings.warn(f"the compiled period of {kind} is not available ({first_line(e)}); "
                      "flying it eagerly", RuntimeWarning, stacklevel=3)
        _failed.add(kind)
        return None
