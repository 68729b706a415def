"""Code generation and caching of the compiled MPC solver.

The NLP's functions (objective, constraints and their derivatives) are generated as C once, compiled with gcc
into a shared library and cached in ``$DIFFQUAD_CACHE`` (else ``$XDG_CACHE_HOME/diffquad/mpc``, else
``~/.cache/diffquad/mpc``), named by a hash of the structural config (`MPCConfig`: intervals, RK4 steps, solver,
Hessian, compiler and flags), the sources of the modules that define the NLP (`NLP_MODULES`) and the CasADi
version. Builds go to a temporary file first and are moved into place with ``os.replace`` so concurrent builds
never leave a corrupt library. `build_counter()` counts the compilations of this process (cache misses).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import uuid
from pathlib import Path

import casadi as ca

from classical.mpc.config import MPCConfig

__all__ = ["NLP_MODULES", "build_counter", "cache_key", "compile_library", "default_cache_dir", "library_path"]

_CACHE_VERSION = "mpc-v1"
# Modules (files next to this one) whose source defines the generated code: any edit invalidates the cache.
NLP_MODULES = ("model.py", "config.py", "solver.py", "codegen.py")

# Number of C compilations performed in this process (tests use it to check cache hits).
_BUILD_COUNT = 0


def build_counter() -> int:
    """How many times this process has compiled a solver library (cache misses)."""
    return _BUILD_COUNT


def default_cache_dir() -> Path:
    """Cache folder for compiled solvers: $DIFFQUAD_CACHE, else $XDG_CACHE_HOME/diffquad/mpc, else ~/.cache/…"""
    env = os.environ.get("DIFFQUAD_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "diffquad" / "mpc"


def _sources_hash() -> str:
    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for name in NLP_MODULES:
        h.update(name.encode())
        h.update((here / name).read_bytes())
    return h.hexdigest()


def cache_key(cfg: MPCConfig) -> str:
    """16 hex digits naming the library of `cfg`: only structural fields (and the NLP sources) enter it."""
    parts = [
        _CACHE_VERSION,
        ca.__version__,
        str(cfg.intervals),
        str(cfg.rk4_steps_per_interval),
        cfg.solver,
        cfg.hessian,
        cfg.compiler,
        " ".join(cfg.compiler_flags),
        _sources_hash(),
    ]
    return hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]


def library_path(cfg: MPCConfig) -> Path:
    """Where the compiled library of `cfg` lives (``cfg.cache_dir``, else `default_cache_dir()`)."""
    cache = Path(cfg.cache_dir).expanduser() if cfg.cache_dir else default_cache_dir()
    return cache / f"mpc_{cfg.solver}_N{cfg.intervals}_rk{cfg.rk4_steps_per_interval}_{cache_key(cfg)}.so"


def compile_library(functions: list[ca.Function], lib: Path, compiler: str, flags: tuple[str, ...]) -> None:
    """Generate one C file with `functions` (``nlpsol(name, solver, "lib.so", opts)`` looks them up by name),
    compile it with `compiler` `flags` and install it atomically at `lib`. Raises RuntimeError on failure."""
    global _BUILD_COUNT
    if shutil.which(compiler) is None:
        raise RuntimeError(f"compiler {compiler!r} not found")
    lib.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="diffquad_mpc_") as tmp:
        cg = ca.CodeGenerator("mpc_nlp.c", {"with_header": False})
        for fun in functions:
            cg.add(fun)
        cg.generate(tmp + os.sep)
        tmp_lib = lib.parent / f".{lib.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp"
        try:
            subprocess.run(
                [compiler, *flags, str(Path(tmp) / "mpc_nlp.c"), "-o", str(tmp_lib), "-lm"],
                check=True,
                capture_output=True,
                text=True,
            )
            os.replace(tmp_lib, lib)
        except subprocess.CalledProcessError as exc:
            raise RuntimeError(f"{compiler} failed: {exc.stderr[-2000:]}") from exc
        finally:
            if tmp_lib.exists():
                tmp_lib.unlink()
    _BUILD_COUNT += 1
