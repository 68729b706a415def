"""Evaluation metrics (paper §V): tracking error, heading error, failure, summary statistics, delay margin;
the largest tilt (what a delay-margin flight at its margin looks like).

Time series have a leading time dim: positions [T,B,3] (m, world), yaw [T,B] (rad). The optional `mask`
[T,B] (bool) marks the valid instants (e.g. before an env's episode ended); None means all valid. Per-env
results are [B] tensors.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
from torch import Tensor

from diffquad.core.rotation import quat_to_rotmat, wrap_angle

#: a trial fails when the position error exceeds this (m) at any instant (the paper's rule)
E_MAX = 5.0
#: the keys of `summarize` (and of every summary.json controller entry), in file order
SUMMARY_KEYS = ("pos_rmse_mean", "pos_rmse_std", "heading_err_mean_deg", "heading_err_std_deg", "success_rate",
                "n_trials", "n_failed")
#: the keys of one when2fail curve point after "intensity", in file order
CURVE_KEYS = ("success_rate", "pos_rmse_mean", "heading_err_mean_deg", "pos_rmse_std", "heading_err_std_deg",
              "n_trials", "n_failed")


def _masked_mean(x: Tensor, mask: Tensor | None) -> Tensor:
    """Mean over dim 0 of x [T,B] restricted to mask (NaN where an env has no valid instant)."""
    if mask is None:
        return x.mean(0)
    m = mask.to(torch.bool)
    return torch.where(m, x, torch.zeros_like(x)).sum(0) / m.sum(0).to(x.dtype)


def position_error(pos: Tensor, pos_des: Tensor) -> Tensor:
    """‖pos − pos_des‖ [T,B] (m)."""
    return torch.linalg.vector_norm(pos - pos_des, dim=-1)


def position_rmse(pos: Tensor, pos_des: Tensor, mask: Tensor | None = None) -> Tensor:
    """sqrt(mean_t ‖pos − pos_des‖²) [B] (m); NaN propagates."""
    return torch.sqrt(_masked_mean(((pos - pos_des) ** 2).sum(-1), mask))


def heading_error_deg(yaw: Tensor, yaw_des: Tensor, mask: Tensor | None = None) -> Tensor:
    """mean_t |wrap(yaw − yaw_des)| [B] in degrees (wrapped to [−180°, 180°), so 179° vs −179° is 2°)."""
    return torch.rad2deg(_masked_mean(wrap_angle(yaw - yaw_des).abs(), mask))


def max_position_error(pos: Tensor, pos_des: Tensor, mask: Tensor | None = None) -> Tensor:
    """max_t ‖pos − pos_des‖ [B] (m); NaN propagates; 0 for an env without valid instants."""
    err = position_error(pos, pos_des)
    if mask is not None:
        err = torch.where(mask.to(torch.bool), err, torch.zeros_like(err))
    return err.amax(0)


def max_tilt_deg(quat: Tensor, mask: Tensor | None = None) -> Tensor:
    """Largest tilt [B] (deg) over the valid instants: the angle between the body z axis and the world z axis,
    acos(R₃₃) of the attitude R (body → world) of the unit quaternions `quat` (w, x, y, z) [T,B,4]; 0 upright,
    180 upside down. Where no instant is valid: 0."""
    r33 = quat_to_rotmat(quat)[..., 2, 2]
    tilt = torch.rad2deg(torch.acos(r33.clamp(-1.0, 1.0)))
    if mask is not None:
        tilt = torch.where(mask.to(torch.bool), tilt, torch.zeros_like(tilt))
    return tilt.amax(dim=0)


def failed(pos: Tensor, pos_des: Tensor, finite: Tensor | None = None, e_max: float = E_MAX,
           *, mask: Tensor | None = None) -> Tensor:
    """Bool [B]: the paper's failure rule — ‖pos_des − pos‖ > e_max (m) at any valid instant, or the state was
    non-finite at any valid instant. `finite` [T,B] (bool, e.g. all state entries finite) is optional; a
    non-finite position error always counts as failure."""
    err = position_error(pos, pos_des)
    bad = (err > e_max) | ~torch.isfinite(err)
    if finite is not None:
        bad = bad | ~finite.to(torch.bool)
    if mask is not None:
        bad = bad & mask.to(torch.bool)
    return bad.any(0)


def summarize(rmse, heading, failed) -> dict:
    """Summary over trials. Means and population stds (ddof = 0) of the position RMSE (m) and heading error
    (deg) use successful trials only and are None when there is none; success_rate = successes / trials in
    [0, 1] (None for zero trials). Returns python floats/ints:
    pos_rmse_mean, pos_rmse_std, heading_err_mean_deg, heading_err_std_deg, success_rate, n_trials, n_failed.
    """
    rmse = torch.as_tensor(rmse, dtype=torch.float64).reshape(-1).cpu()
    heading = torch.as_tensor(heading, dtype=torch.float64).reshape(-1).cpu()
    fail = torch.as_tensor(failed, dtype=torch.bool).reshape(-1).cpu()
    if not rmse.numel() == heading.numel() == fail.numel():
        raise ValueError(
            f"length mismatch: rmse {rmse.numel()}, heading {heading.numel()}, failed {fail.numel()}"
        )
    n, n_failed = fail.numel(), int(fail.sum())
    ok = ~fail

    def stats(x: Tensor) -> tuple[float | None, float | None]:
        if not bool(ok.any()):
            return None, None
        x = x[ok]
        return float(x.mean()), float(x.std(correction=0))

    r_mean, r_std = stats(rmse)
    h_mean, h_std = stats(heading)
    values = (r_mean, r_std, h_mean, h_std, (n - n_failed) / n if n else None, n, n_failed)
    return dict(zip(SUMMARY_KEYS, values))


def delay_failed(max_err: float, e_th: float, tilt: float | None = None, max_tilt: float | None = None) -> bool:
    """Whether one delay-margin flight fails: its largest position error `max_err` (m) exceeds `e_th` or is
    non-finite (the paper's rule), or, with a tilt criterion `max_tilt` (deg), its largest tilt `tilt` exceeds
    it (a missing tilt fails then)."""
    if not math.isfinite(max_err) or max_err > e_th:
        return True
    return max_tilt is not None and (tilt is None or not tilt <= max_tilt)


def delay_margin(max_errors: Sequence[float], delays: Sequence[float], e_th: float) -> float:
    """Largest delay (s) before the first run whose max error exceeds e_th (or is non-finite).

    `max_errors[i]` belongs to `delays[i]`, ascending. Returns 0.0 if the first run already exceeds, the
    largest delay if none does.
    """
    errs = [float(e) for e in max_errors]
    ds = [float(d) for d in delays]
    if len(errs) != len(ds) or not ds:
        raise ValueError(f"need equally long, non-empty sequences (got {len(errs)} errors, {len(ds)} delays)")
    if any(b < a for a, b in itertools.pairwise(ds)):
        raise ValueError(f"delays must be ascending, got {ds}")
    margin = 0.0
    for e, d in zip(errs, ds):
        if delay_failed(e, e_th):
            return margin
        margin = d
    return margin
