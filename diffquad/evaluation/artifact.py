"""The closed loop's period as an AOTInductor artifact, built on first use and cached on disk.

`fly(..., compile="aoti")` flies its first period eagerly, then asks `period_runner` for a `Runner` of the
rest: the period (`diffquad.evaluation.period_graph`) exported with `torch.export` and compiled ahead of time
by AOTInductor (`torch._inductor.aoti_compile_and_package`) into one shared library, saved in the cache and
loaded (`aoti_load_package`) without tracing in every later process whose flight has the same key. Where the
first period left the flight's objects as the graph takes them (`remember_first`), a small record keyed by
the objects before it says so, and later flights fly their first period through the artifact too
(`first_period`).

The key is a hash of everything the graph depends on: torch's and Python's versions and the machine, the
source of every package whose objects the flight holds (diffquad itself, read as it is imported; the
controllers' package, at its first build), the objects' structure (classes, flags, floats such as dt and
noise levels, which path holds which tensor) and every tensor's shape, strides, dtype and device (so the
controller set, batch size, vehicle model, term set and latency buffer), and the period's random draws. A flight whose key differs builds a new artifact; a
stale one is never loaded. A batch above `scalarize.MIN_BATCH` envs is compiled from the period rewritten on
per-env components (`diffquad.core.fuse.scalarize`: loops vectorised along the batch), with batch-major
inputs; `DIFFQUAD_AOTI_SCALARIZE=0` keeps the graph as exported. The cache is `$DIFFQUAD_CACHE/aoti`
(default `~/.cache/diffquad/aoti`); each artifact is `<key>.pt2` with `<key>.json` (its layout and the key's
parts); each first-period record `<key before the first period>.first.json` (the artifact's key, the graph's
input of each tensor path).
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import torch

from diffquad.core.checks import first_line
from diffquad.evaluation import period_graph as pg
from diffquad.evaluation import slots as sl

_loaded: dict[str, object] = {}  # package path → its run function (one load per process)
_failed: set[str] = set()  # what could not be built (warned once each)
_code_hashes: dict[str, str] = {}


#: inductor's `max_fusion_size` (the most nodes fused into one loop; its own default is 64) for the artifact
#: of one controller's flight (`inductor_configs`)
FUSED = 100000


def inductor_configs(stacked: bool) -> dict:
    """What the build passes to AOTInductor (part of the key). Dynamic threads: the kernels' loops split over
    however many threads torch has when the artifact runs. Fusion: one controller's flight is built with
    `max_fusion_size` = `FUSED` (geo's period on components is then 2 loops whose intermediates stay in
    registers instead of inductor's default 24 loops joined by ≈ 410 intermediate [B] buffers: ≈ 2.8× less
    time per period at 16384 envs; geo's flight without disturbance records the same floats as with the
    default, its wind runs agree with the eager loop to float32 round-off); a stack of controllers (the
    harness's side-by-side flights) keeps inductor's default: fused that way, the wind command's stack of
    four falls back in part to scalar loops, whose `std::sin` rounds differently from the vectorised one
    (summary.json's means move at 5 × 10⁻⁸ relative). `$DIFFQUAD_AOTI_MAX_FUSION` (an integer ≥ 1) sets
    `max_fusion_size` for every flight (64: inductor's default everywhere)."""
    out: dict = {"cpp.dynamic_threads": True}
    raw = os.environ.get("DIFFQUAD_AOTI_MAX_FUSION")
    if raw:
        if not raw.isdigit() or int(raw) < 1:
            raise ValueError(f"DIFFQUAD_AOTI_MAX_FUSION must be an integer >= 1 (inductor's max_fusion_size), "
                             f"got {raw!r}")
        out["max_fusion_size"] = int(raw)
    elif not stacked:
        out["max_fusion_size"] = FUSED
    return out


def _stacked(roots: dict) -> bool:
    """Whether the flight's controller is a stack of controllers (`stacking.StackedController`)."""
    return getattr(roots["ctrl"], "controllers", None) is not None


def cache_dir() -> Path:
    """`$DIFFQUAD_CACHE/aoti`, or `~/.cache/diffquad/aoti`."""
    root = os.environ.get("DIFFQUAD_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "diffquad")
    return Path(root) / "aoti"


def _package_hash(name: str) -> str:
    """Hash of the .py files of the top-level package (or module) `name` (cached per process)."""
    if name not in _code_hashes:
        mod = sys.modules.get(name)
        h = hashlib.sha256()
        f = getattr(mod, "__file__", None)
        if f:
            base = Path(f).parent if Path(f).name == "__init__.py" else Path(f)
            files = sorted(base.rglob("*.py")) if base.is_dir() else [base]
            for p in files:
                h.update(str(p.relative_to(base.parent)).encode())
                h.update(p.read_bytes())
        _code_hashes[name] = h.hexdigest()
    return _code_hashes[name]


# diffquad's own sources are hashed as the package is imported (≈ 7 ms), not at the first build: a file edited
# while a long run goes on must not give the artifact of the code this process runs the edited code's key
_package_hash("diffquad")


def _packages(walked: sl.Slots) -> list[str]:
    """The top-level packages of the classes and functions in the flight's objects (diffquad always)."""
    names = {"diffquad"}
    for _, d in walked.structure:
        kind, _, what = d.partition(":")
        if kind in ("type", "fn", "method") and what:
            names.add(what.split(".")[0])
    return sorted(n for n in names if n not in ("builtins", "torch", "typing", "") and n in sys.modules)


def key_parts(roots: dict, specs: list) -> dict:
    """What the artifact of these objects depends on (see the module docstring)."""
    walked = sl.walk(roots)
    batch = roots["sim"].batch_size
    comp = scalarizes(batch)
    how = "batch" if comp else "row"
    sig = [x for x in walked.signature(lambda t: pg.arrange(t, batch, how)) if x[0] != sl._show(pg._STEPS)]
    return {"torch": torch.__version__, "python": sys.version.split()[0], "machine": platform.machine(),
            "code": {n: _package_hash(n) for n in _packages(walked)},
            "objects": sig, "draws": [[f, _json_path(p), list(s), d] for f, p, s, d in specs],
            "scalarized": comp, "inductor": inductor_configs(_stacked(roots))}


def scalarizes(batch: int) -> bool:
    """Whether the artifact of a batch of `batch` envs is built on per-env components
    (`diffquad.core.fuse.scalarize`): above `MIN_BATCH` envs, unless $DIFFQUAD_AOTI_SCALARIZE is "0"."""
    from diffquad.core.fuse.scalarize import MIN_BATCH

    return batch > MIN_BATCH and os.environ.get("DIFFQUAD_AOTI_SCALARIZE", "1") != "0"


def key_of(parts: dict) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:32]


def _json_path(path) -> list | None:
    return None if path is None else [path[0]] + [list(x) for x in path[1:]]


def _layout_from(d: dict) -> pg.Layout:
    lay = pg.Layout(**d)
    lay.draws = [(f, None if p is None else (p[0], *map(tuple, p[1:])), tuple(s), dt) for f, p, s, dt in lay.draws]
    return lay


def _build(roots: dict, specs: list, key: str, parts: dict) -> tuple[pg.Layout, object]:
    """Export and compile the period, save it under `key`, return (layout, loaded package)."""
    import torch._inductor  # only a build needs inductor (and dynamo, which it imports)

    t0 = time.perf_counter()
    ep, layout, _ = pg.trace(roots, specs, scalarize=parts["scalarized"])
    t1 = time.perf_counter()
    d = cache_dir()
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / f".{key}.{os.getpid()}.pt2"
    # dynamic threads (`inductor_configs`): by default inductor builds for the thread count of the build, and
    # one thread builds serial code. A copy: AOTInductor adds its own entries to the dict it is given, which
    # would change the saved key
    torch._inductor.aoti_compile_and_package(ep, package_path=str(tmp), inductor_configs=dict(parts["inductor"]))
    meta = layout.to_json()
    meta["draws"] = [[f, _json_path(p), list(s), dt] for f, p, s, dt in layout.draws]
    info = {"layout": meta, "key": parts, "export_s": t1 - t0, "compile_s": time.perf_counter() - t1}
    (d / f".{key}.{os.getpid()}.json").write_text(json.dumps(info, default=str))
    os.replace(tmp, d / f"{key}.pt2")  # the package first: a json without its package is never read
    os.replace(d / f".{key}.{os.getpid()}.json", d / f"{key}.json")
    return layout, _open(d / f"{key}.pt2")


def _load(key: str, parts: dict) -> tuple[pg.Layout, object] | None:
    """The cached artifact of `key` (None: none, or its record is not this key's)."""
    d = cache_dir()
    pkg, meta = d / f"{key}.pt2", d / f"{key}.json"
    if not (pkg.is_file() and meta.is_file()):
        return None
    try:
        info = json.loads(meta.read_text())
    except (OSError, ValueError):
        return None
    if json.loads(json.dumps(parts, default=str)) != info.get("key"):
        return None
    return _layout_from(info["layout"]), _open(pkg)


def _open(pkg: Path):
    """The loaded package's run function (inputs as a list → outputs), loaded once per process. Through the
    loader itself: `torch._inductor.aoti_load_package` would import inductor and dynamo (≈ 2 s)."""
    if str(pkg) not in _loaded:
        _loaded[str(pkg)] = torch._C._aoti.AOTIModelPackageLoader(str(pkg), "model", False, 1, -1).boxed_run
    return _loaded[str(pkg)]


class ArtifactRunner(pg.Runner):
    """`period_graph.Runner` with its per-period bookkeeping worked out once: the reference's tensors read by
    their paths (no walk of the reference per period), a tensor re-laid out only where its strides are not
    the graph's, and each replaced tensor written straight into the object that holds it (found once; a
    tuple on the way is rebuilt by `slots.put` as before). The same inputs, outputs and objects as
    `Runner.period` (tests/test_period_artifact.py); the flight's objects must not be replaced between
    periods (their tensors may: those are the Runner's)."""

    def __init__(self, roots: dict, layout: pg.Layout, fn, index: list[int] | None = None,
                 key: str | None = None) -> None:
        super().__init__(roots, layout, fn, index)
        self.key = key
        walked = sl.walk(roots)
        self.ref_paths = [p for p in walked.paths if p[0] == "ref"]
        if len(self.ref_paths) != len(layout.ref):
            raise pg.NotCapturable(f"the reference holds {len(self.ref_paths)} tensors, the graph takes "
                                   f"{len(layout.ref)}")
        self.strides = [t.stride() for t in self.cur]
        self.setters = {u: [_setter(roots, p) for p in self.paths_of[u]] for u in self.changed}

    def period(self, ref) -> torch.Tensor:
        lay, cur, fit = self.layout, self.cur, self._fit
        where = {"ref": ref}
        for u, p in zip(lay.ref, self.ref_paths):
            cur[u] = fit(u, sl.get(where, p))
        outs = self.fn([*cur, *map(self._arranged, pg.draw(self.roots, lay.draws, self.device))])
        new = list(cur)
        for u, src in lay.aliases:
            new[u] = cur[src]
        for u, t in zip(lay.outputs, outs[1:]):
            new[u] = fit(u, t)
        self.cur = new
        for u, setters in self.setters.items():
            for put in setters:
                put(new[u])
        self.roots["sim"].steps += 1
        return outs[0]

    def _fit(self, u: int, t: torch.Tensor) -> torch.Tensor:
        return t if t.stride() == self.strides[u] else self._arranged(t)


def _setter(roots: dict, path: sl.Path):
    """A function that puts a value at `path`: straight into its parent object where the parent is an object
    or a list or dict outside the reference, else through `slots.put` (a tuple is rebuilt)."""
    parent = sl.get(roots, path[:-1]) if len(path) > 1 and path[0] != "ref" else None
    if parent is None or isinstance(parent, tuple):
        return lambda v: sl.put(roots, path, v)
    kind, key = path[-1]
    if kind == "a":
        return lambda v: object.__setattr__(parent, key, v)
    return lambda v: parent.__setitem__(key, v)


def period_runner(roots: dict, specs: list, kind: str) -> pg.Runner | None:
    """A `Runner` of the flight's later periods through its cached artifact (built now if missing), or None
    where the period cannot be captured or compiled (a warning, once per `kind` and process: the flight
    goes on eagerly). Call inside `sim.traced_steps()`, after one eager period that recorded `specs`."""
    if kind in _failed:
        return None
    try:
        parts = key_parts(roots, specs)
        key = key_of(parts)
        hit = _load(key, parts)
        layout, fn = hit if hit is not None else _build(roots, specs, key, parts)
        return ArtifactRunner(roots, layout, fn, key=key)
    except Exception as e:  # noqa: BLE001 - not capturable, no compiler, ...: the eager loop is the fallback
        warnings.warn(f"the compiled period artifact of {kind} is not available ({first_line(e)}); "
                      "flying it eagerly", RuntimeWarning, stacklevel=3)
        _failed.add(kind)
        return None


# ---------------------------------------------------------------------- the first period
def first_period(roots: dict, kind: str) -> tuple[ArtifactRunner | None, dict | None]:
    """At instant 0 of a flight, before its first period: (a `Runner` of every period from this one on, None)
    where an earlier flight of the same objects recorded that its artifact serves their first period too
    (`remember_first`), else (None, what `remember_first` needs after the eager first period). The record is
    keyed by the objects as they are now (the key's parts at instant 0, no draws: those are the artifact's);
    its artifact is the one `period_runner` would load after the first period."""
    if kind in _failed:
        return None, None
    try:
        first = {"key": key_of(dict(key_parts(roots, []), first=True)), "walked": sl.walk(roots)}
    except Exception:  # noqa: BLE001 - what cannot be keyed now is met (and warned) after the first period
        return None, None
    try:
        hit = _load_first(first["key"])
        if hit is None:
            return None, first
        layout, fn, index, key = hit
        sim = roots["sim"]
        sim.state = copy.copy(sim.state)  # the runner writes into the state it holds, not into reset's
        return ArtifactRunner(roots, layout, fn, index=index, key=key), None
    except Exception:  # noqa: BLE001 - a record or package that does not serve: the first period flies eagerly
        return None, first


def remember_first(first: dict | None, roots: dict, runner) -> None:
    """After the eager first period (`first` from `first_period`), with `runner` from `period_runner`: record
    that the runner's artifact serves the first period of flights whose objects are as `first` saw them,
    where the first period left their structure, every tensor path's shape, dtype and device and every path
    shared by two of them as they were (only the Python step counter and tensors that were one object may
    differ: the eager first period then runs the code the graph was traced from). Nothing is recorded
    otherwise, or without a cached artifact."""
    key = getattr(runner, "key", None)
    if first is None or key is None:
        return
    post = sl.walk(roots)
    if not _fits_first(first["walked"], post):
        return
    d = cache_dir()
    tmp = d / f".{first['key']}.{os.getpid()}.first.json"
    tmp.write_text(json.dumps({"artifact": key, "index": post.index}))
    os.replace(tmp, d / f"{first['key']}.first.json")


def _fits_first(pre: sl.Slots, post: sl.Slots) -> bool:
    if pre.paths != post.paths:
        return False
    if [x for x in pre.structure if x[0] != pg._STEPS] != [x for x in post.structure if x[0] != pg._STEPS]:
        return False
    meta = [(tuple(t.shape), t.dtype, t.device, t.requires_grad) for t in pre.tensors_per_path()]
    if meta != [(tuple(t.shape), t.dtype, t.device, t.requires_grad) for t in post.tensors_per_path()]:
        return False
    held: dict[int, int] = {}  # post's input → pre's tensor: one each
    return all(held.setdefault(u, v) == v for u, v in zip(post.index, pre.index))


def _load_first(first_key: str) -> tuple | None:
    """(layout, loaded package, index, artifact key) of the record `first_key`, or None: no record, or its
    artifact missing or not the one its name says."""
    d = cache_dir()
    try:
        rec = json.loads((d / f"{first_key}.first.json").read_text())
        key = rec["artifact"]
        info = json.loads((d / f"{key}.json").read_text())
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if key_of(info.get("key")) != key or not (d / f"{key}.pt2").is_file():
        return None
    return _layout_from(info["layout"]), _open(d / f"{key}.pt2"), rec["index"], key
