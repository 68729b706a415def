"""The xadap checkpoint file (`xadap.pt`): the deployable policy with its normaliser, and how it was made.

Format: a `torch.save` dict {"format": "diffquad-xadap", "version": 2, "architecture": {history, head_hidden,
state_hidden, channels, obs_dim}, "outer_loop": the `TiltPrioritizedLoop` fields (gains, integral action, drag
compensation), "dt": control period (s), "latent_every": the adaptation latent's refresh period (control
periods), "command_every": the outer loop's command hold (periods), "accel_cutoff_hz": the observation's
specific-force low-pass (Hz), "rate_change": whether ΔΩ is among the inputs (absent: True), "state_dict": the `XAdapPolicy` weights, "meta": how it was made (train/xadap.py:
the command, the commit, torch's version, wall times, the `TrainConfig`)}. Every deployment setting is the
training's: `XAdapController` flies the file's outer loop, hold and refresh and offers no override.
`load_policy` refuses anything else with a ValueError naming the file and what is wrong (missing file, a
folder, not a torch file, the TorchScript export, another format or version — version 1 files have 12
observations and deployment-only terms, weights that do not fit the architecture, non-finite weights).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import torch

from policies.xadap.interface import ACCEL_CUTOFF_HZ, COMMAND_EVERY, OBS_DIM
from policies.xadap.network import XAdapPolicy
from policies.xadap.outer_loop import TiltPrioritizedLoop

FORMAT = "diffquad-xadap"
VERSION = 2
#: the shipped, trained policy
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "xadap.pt"


def save_policy(path: str | os.PathLike, policy: XAdapPolicy, outer: TiltPrioritizedLoop, dt: float,
                meta: dict[str, Any] | None = None, latent_every: int = 1, command_every: int = COMMAND_EVERY,
                accel_cutoff_hz: float = ACCEL_CUTOFF_HZ, rate_change: bool = True) -> Path:
    """Write `policy` (weights on the CPU) to `path` (parent folders are created; the file appears whole)."""
    if not isinstance(outer, TiltPrioritizedLoop):
        raise ValueError(f"outer must be a TiltPrioritizedLoop, got {type(outer).__name__}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    head = tuple(m.out_features for m in policy.head if isinstance(m, torch.nn.Linear))[:-1]
    state = tuple(m.out_features for m in policy.state_encoder if isinstance(m, torch.nn.Linear))[:-1]
    blob = {
        "format": FORMAT, "version": VERSION,
        "architecture": {"history": policy.history, "head_hidden": list(head), "state_hidden": list(state),
                         "channels": policy.channels, "obs_dim": OBS_DIM},
        "outer_loop": dataclasses.asdict(outer), "dt": float(dt), "latent_every": int(latent_every),
        "command_every": int(command_every), "accel_cutoff_hz": float(accel_cutoff_hz),
        "rate_change": bool(rate_change),
        "state_dict": {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()},
        "meta": dict(meta or {}),
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)
    return path


def provenance(command: str | None) -> dict:
    """What DIR/xadap.pt's meta records of how it was made: the command, the commit (with "+dirty" when the
    tree had changes; None outside a git checkout) and torch's version."""
    import subprocess

    root = Path(__file__).resolve().parent.parent.parent
    commit = None
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10,
                             check=False)
        if rev.returncode == 0:
            dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                   capture_output=True, text=True, timeout=10, check=False).stdout.strip()
            commit = rev.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return {"command": command, "commit": commit, "torch": str(torch.__version__)}


def deployment_settings(blob: dict[str, Any]) -> dict[str, Any]:
    """The deployment settings of a loaded file, as `save_policy` keywords: latent_every, command_every,
    accel_cutoff_hz, rate_change (absent: True)."""
    return {"latent_every": int(blob["latent_every"]), "command_every": int(blob["command_every"]),
            "accel_cutoff_hz": float(blob["accel_cutoff_hz"]), "rate_change": bool(blob.get("rate_change", True))}


def _is_torchscript(path: Path) -> bool:
    """Is `path` a TorchScript archive (a zip with a code/ folder or constants.pkl)?"""
    import zipfile

    if not zipfile.is_zipfile(path):
        return False
    try:
        with zipfile.ZipFile(path) as z:
            return any(n.split("/", 1)[-1].startswith(("code/", "constants.pkl")) for n in z.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def load_policy(path: str | os.PathLike | None = None) -> tuple[XAdapPolicy, TiltPrioritizedLoop, dict[str, Any]]:
    """(policy in eval mode on the CPU, its outer loop, the whole file dict) from `path` (None: the shipped one)."""
    path = Path(DEFAULT_CHECKPOINT if path is None else path)
    if path.is_dir():
        raise ValueError(f"xadap checkpoint {str(path)!r} is a folder; give its xadap.pt file")
    if not path.is_file():
        raise ValueError(f"xadap checkpoint {str(path)!r} does not exist")
    if _is_torchscript(path):
        raise ValueError(f"xadap checkpoint {str(path)!r} is a TorchScript export (for deployment outside this "
                         "project); give the xadap.pt it was exported from")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        raise ValueError(f"xadap checkpoint {str(path)!r} is not a readable torch file ({type(e).__name__}; "
                         "give an xadap.pt written by train/xadap.py)") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        what = blob.get("format", "no 'format' key") if isinstance(blob, dict) else type(blob).__name__
        hint = " (an rsl-rl runner checkpoint? export it with train/xadap.py)" if isinstance(blob, dict) and \
            "actor_state_dict" in blob else ""
        raise ValueError(f"xadap checkpoint {str(path)!r} is not a {FORMAT!r} file (got {what!r}){hint}")
    if blob.get("version") != VERSION:
        old = " (a version-1 file: 12 observations and deployment-only outer-loop terms; retrain it with " \
              "train/xadap.py)" if blob.get("version") == 1 else ""
        raise ValueError(f"xadap checkpoint {str(path)!r} has version {blob.get('version')!r}; this code reads "
                         f"{VERSION}{old}")
    try:
        arch = blob["architecture"]
        if int(arch["obs_dim"]) != OBS_DIM:
            raise ValueError(f"it has {arch['obs_dim']} observations, this code {OBS_DIM}")
        policy = XAdapPolicy(history=int(arch["history"]), head_hidden=tuple(arch["head_hidden"]),
                             state_hidden=tuple(arch["state_hidden"]), channels=int(arch["channels"]))
        policy.load_state_dict(blob["state_dict"])
        outer = TiltPrioritizedLoop(**{k: tuple(v) if isinstance(v, list) else v for k, v in blob["outer_loop"].items()})
        float(blob["dt"])
        deployment_settings(blob)
    except (KeyError, TypeError, RuntimeError, ValueError) as e:
        raise ValueError(f"xadap checkpoint {str(path)!r} does not match the xadap architecture: {e}") from None
    bad = [k for k, v in policy.state_dict().items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise ValueError(f"xadap checkpoint {str(path)!r} has non-finite (NaN/inf) weights in {', '.join(bad[:3])}"
                         + (f" and {len(bad) - 3} more" if len(bad) > 3 else "") + ": the training diverged")
    policy.eval()
    return policy, outer, blob


__all__ = ["DEFAULT_CHECKPOINT", "FORMAT", "VERSION", "deployment_settings", "load_policy", "provenance", "save_policy"]
