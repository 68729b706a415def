"""Records of an optimisation run: loss curves (PNG), TensorBoard scalars, atomic JSON files."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any


def write_json(path: str | os.PathLike, obj: Any, overwrite: bool = False) -> Path:
    """Write `obj` as JSON atomically (temporary file + `os.replace`); `FileExistsError` unless `overwrite`."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; not overwriting it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, allow_nan=False, default=_plain) + "\n")
    os.replace(tmp, path)
    return path


def _plain(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if hasattr(x, "tolist"):
        return x.tolist()
    return str(x)


def clean_rows(history: Sequence[Mapping[str, Any]]) -> list[dict]:
    """History rows with non-finite floats replaced by None (strict JSON)."""
    return [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()}
            for r in history]


def plot_history(histories: Mapping[str, Sequence[Mapping[str, Any]]], path: str | os.PathLike,
                 title: str = "", comparison: Mapping[str, Any] | None = None) -> Path:
    """Training loss (lines) and held-out loss (markers) of every run in `histories` (label → history rows)
    against the charged simulated env-seconds; log-scaled loss axis. `comparison` (a
    `diffquad.optim.compare.compare_gains` report): three panels below (RMSE, heading error per experiment,
    delay margins). Written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if comparison is None:
        fig, ax = plt.subplots(figsize=(7.0, 4.2))
    else:
        from diffquad.optim.compare import draw_comparison

        fig = plt.figure(figsize=(13.0, 8.0))
        grid = fig.add_gridspec(2, 3, height_ratios=(1.0, 1.0))
        ax = fig.add_subplot(grid[0, :])
        draw_comparison([fig.add_subplot(grid[1, i]) for i in range(3)], comparison)
    for i, (label, rows) in enumerate(histories.items()):
        color = f"C{i}"
        tr = [(r["env_seconds"], r["train_loss"]) for r in rows if _finite(r.get("train_loss"))]
        ho = [(r["env_seconds"], r["heldout_loss"]) for r in rows if _finite(r.get("heldout_loss"))]
        if tr:
            ax.plot(*zip(*tr), color=color, alpha=0.45, lw=1.0, label=f"{label}: training")
        if ho:
            ax.plot(*zip(*ho), color=color, marker="o", ms=4, lw=1.6, label=f"{label}: held-out")
    ax.set_yscale("log")
    ax.set_xlabel("simulated env-seconds charged (backward counted as its forward-equivalent cost)")
    ax.set_ylabel("loss (m²: squared position error + weighted terms)")
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class TensorBoardLog:
    """`log(row)`: every numeric entry of a history row as a TensorBoard scalar at step = iteration, and the
    losses again under `by_env_seconds/` at step = charged env-seconds (rounded)."""

    def __init__(self, logdir: str | os.PathLike) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(logdir))

    def log(self, row: Mapping[str, Any]) -> None:
        it = int(row["iteration"])
        for k, v in row.items():
            if k != "iteration" and _finite(v):
                self.writer.add_scalar(k, float(v), it)
        for k in ("train_loss", "heldout_loss", "heldout_rmse"):
            if _finite(row.get(k)):
                self.writer.add_scalar(f"by_env_seconds/{k}", float(row[k]), round(row["env_seconds"]))

    def close(self) -> None:
        self.writer.flush()
        self.writer.close()


__all__ = ["TensorBoardLog", "clean_rows", "plot_history", "write_json"]
