"""Loading the repository's CLI scripts (`eval/run.py`, `train/*.py`, not packages) in process, and running them
to their exit status."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def load_script(name: str, relpath: str):
    """The script at `ROOT / relpath` imported as module `name` (its `main(argv)` then runs in process)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / relpath)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def exit_code(mod, argv, capsys) -> tuple[int, str]:
    """Run `mod.main(argv)` expecting `SystemExit`; its code and what it printed to stderr."""
    with pytest.raises(SystemExit) as e:
        mod.main(argv)
    return e.value.code, capsys.readouterr().err
