"""The rsl-rl runner's checkpoint files of a phase-1 folder (`model_<it>.pt`): listing, loading the newest
readable one, and saving whole or not at all."""

from __future__ import annotations

import glob
import os
import re
from pathlib import Path

from diffquad.evaluation import run_guard


def runner_checkpoints(folder: str | os.PathLike) -> list[Path]:
    """The `model_<it>.pt` files in `folder`, largest it first."""
    found = []
    for f in glob.glob(os.path.join(str(folder), "model_*.pt")):
        m = re.search(r"model_(\d+)\.pt$", f)
        if m:
            found.append((int(m.group(1)), Path(f)))
    return [f for _, f in sorted(found, reverse=True)]


def latest_runner_checkpoint(folder: str | os.PathLike) -> Path | None:
    """The `model_<it>.pt` with the largest it in `folder` (None if there is none)."""
    found = runner_checkpoints(folder)
    return found[0] if found else None


def load_latest(runner, folder: str | os.PathLike, log=print) -> Path | None:
    """Load the newest readable `model_<it>.pt` of `folder` into `runner`; one that cannot be read (truncated,
    empty, not a runner checkpoint) is named in a warning and the previous one is tried. None if the folder
    has none; `ValueError` naming the files if none can be read."""
    found = runner_checkpoints(folder)
    for f in found:
        try:
            runner.load(str(f))
            return f
        except Exception as e:  # noqa: BLE001 - any unreadable file: fall back to the previous one
            log(f"warning: cannot read {f} ({type(e).__name__}: {(str(e).splitlines() or [''])[0][:120]}); "
                "using the previous checkpoint")
    if found:
        raise ValueError(f"no readable phase-1 checkpoint in {str(folder)!r} (tried {', '.join(f.name for f in found)})")
    return None


def atomic_runner_save(runner):
    """`runner.save` writing its file whole or not at all (rsl-rl's own save writes in place)."""
    def save(path: str, infos: dict | None = None) -> None:
        saved = runner.alg.save()
        saved["iter"] = runner.current_learning_iteration
        saved["infos"] = infos
        run_guard.atomic_torch_save(saved, path)
        runner.logger.save_model(path, runner.current_learning_iteration)

    return save


__all__ = ["atomic_runner_save", "latest_runner_checkpoint", "load_latest", "runner_checkpoints"]
