"""The xadap checkpoint file (`xadap.pt`): the deployable policy with its normaliser, and how it was made.

Format: a `torch.save` dict {"format": "diffquad-xadap", "version": 1, "architecture": {history, head_hidden,
state_hidden, channels}, "outer_loop": TiltPrioritizedLoop fields, "dt": control period (s), "latent_every":
the adaptation latent's refresh period (control periods), "drag_compensation": whether the deployed outer loop
cancels the accelerometer's in-plane specific force (`XAdapController`), "integral_gain": the outer loop's
integral action (3 gains, 1/s³; absent: none), "rate_damping": the rate-damping term c of the policy's rate
command (control periods, `policies.xadap.network.damp_rate_command`; absent: 0), "state_dict": the
`XAdapPolicy` weights, "meta": free-form training facts}. `load_policy` refuses anything else with a
ValueError naming the file and what is wrong (missing file, a folder, not a torch file, the TorchScript
export, another format or version, weights that do not fit the architecture, non-finite weights).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import torch

from policies.xadap.network import XAdapPolicy, check_rate_damping
from policies.xadap.outer_loop import TiltPrioritizedLoop

FORMAT = "diffquad-xadap"
VERSION = 1
#: integral gain (1/s³, world x, y, z) of the deployed outer loop written into new checkpoints (files without
#: the key fly without integral action); Routh-Hurwitz with the loop's k_p, k_d: k_i < k_p k_d (20, 270)
DEFAULT_INTEGRAL_GAIN = (4.0, 4.0, 20.0)
#: rate damping c (control periods) written into new checkpoints (files without the key fly with 0): the policy
#: sees the roll/pitch rate command Ω_cmd − c (Ω_k − Ω_k−1). The best c belongs to the weights: the shipped file
#: carries 4 (measured on its weights); 2 is what every policy of the default command measured so far flies within
#: the no-disturbance heading bar with (at 4 one of them gave 2.29°; docs/xadap.md, "Rate damping")
DEFAULT_RATE_DAMPING = 2.0
#: the shipped, trained policy
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "xadap.pt"


def save_policy(path: str | os.PathLike, policy: XAdapPolicy, outer: TiltPrioritizedLoop, dt: float,
                meta: dict[str, Any] | None = None, latent_every: int = 1, drag_compensation: bool = True,
                integral_gain: tuple[float, float, float] = DEFAULT_INTEGRAL_GAIN,
                rate_damping: float = DEFAULT_RATE_DAMPING) -> Path:
    """Write `policy` (weights on the CPU) to `path` (parent folders are created; the file appears whole)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    head = tuple(m.out_features for m in policy.head if isinstance(m, torch.nn.Linear))[:-1]
    state = tuple(m.out_features for m in policy.state_encoder if isinstance(m, torch.nn.Linear))[:-1]
    blob = {
        "format": FORMAT, "version": VERSION,
        "architecture": {"history": policy.history, "head_hidden": list(head), "state_hidden": list(state),
                         "channels": policy.channels},
        "outer_loop": dataclasses.asdict(outer), "dt": float(dt), "latent_every": int(latent_every),
        "drag_compensation": bool(drag_compensation), "integral_gain": [float(v) for v in integral_gain],
        "rate_damping": check_rate_damping(rate_damping),
        "state_dict": {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()},
        "meta": dict(meta or {}),
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)
    return path


def deployment_settings(blob: dict[str, Any]) -> dict[str, Any]:
    """The deployment settings of a loaded file, as `save_policy` keywords: latent_every, drag_compensation,
    integral_gain, rate_damping (where an older file lacks a key: 1 period, off, no integral action, 0)."""
    return {"latent_every": int(blob.get("latent_every", 1)),
            "drag_compensation": bool(blob.get("drag_compensation", False)),
            "integral_gain": tuple(float(v) for v in blob.get("integral_gain", (0.0, 0.0, 0.0))),
            "rate_damping": float(blob.get("rate_damping", 0.0))}


def rewrite_deployment(checkpoint: str | os.PathLike, out: str | os.PathLike, note: str = "",
                       outer: TiltPrioritizedLoop | None = None, **settings: Any) -> Path:
    """A copy of `checkpoint` at `out` with the deployment settings in `settings` (`save_policy` keywords:
    latent_every, drag_compensation, integral_gain, rate_damping) replaced, and the outer loop by `outer`
    where given; the weights unchanged; `meta.deployment_rewrites` records each change with `note`."""
    allowed = list(deployment_settings({}))
    unknown = sorted(set(settings) - set(allowed))
    if unknown:
        raise ValueError(f"unknown deployment setting(s) {unknown}; allowed: {', '.join(allowed)}")
    policy, loop, blob = load_policy(checkpoint)
    old = deployment_settings(blob)
    new = {**old, **settings}
    change = {k: {"from": _jsonable(old[k]), "to": _jsonable(new[k])} for k in settings}
    if outer is not None and outer != loop:
        change["outer_loop"] = {"from": dataclasses.asdict(loop), "to": dataclasses.asdict(outer)}
    meta = dict(blob.get("meta", {}))
    meta["deployment_rewrites"] = [*meta.get("deployment_rewrites", []), {"change": change, "note": note}]
    return save_policy(out, policy, loop if outer is None else outer, float(blob["dt"]), meta, **new)


def _jsonable(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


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
        raise ValueError(f"xadap checkpoint {str(path)!r} has version {blob.get('version')!r}; this code reads {VERSION}")
    try:
        arch = blob["architecture"]
        policy = XAdapPolicy(history=int(arch["history"]), head_hidden=tuple(arch["head_hidden"]),
                             state_hidden=tuple(arch["state_hidden"]), channels=int(arch["channels"]))
        policy.load_state_dict(blob["state_dict"])
        outer = TiltPrioritizedLoop(**{k: tuple(v) if isinstance(v, list) else v for k, v in blob["outer_loop"].items()})
        float(blob["dt"])
    except (KeyError, TypeError, RuntimeError, ValueError) as e:
        raise ValueError(f"xadap checkpoint {str(path)!r} does not match the xadap architecture: {e}") from None
    bad = [k for k, v in policy.state_dict().items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise ValueError(f"xadap checkpoint {str(path)!r} has non-finite (NaN/inf) weights in {', '.join(bad[:3])}"
                         + (f" and {len(bad) - 3} more" if len(bad) > 3 else "") + ": the training diverged")
    policy.eval()
    return policy, outer, blob


__all__ = ["DEFAULT_CHECKPOINT", "DEFAULT_RATE_DAMPING", "FORMAT", "VERSION", "deployment_settings", "load_policy",
           "rewrite_deployment", "save_policy"]
