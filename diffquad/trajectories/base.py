"""Reference trajectories: the batched flat-output container and the trajectory base class.

Frames and units: world frame, z up, SI (m, s, rad). Gravity is (0, 0, −GRAVITY). Env i of a batch has its
own trajectory; every evaluation is one set of batched torch ops (no loops over envs, no host syncs).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from diffquad.core.batch import Batched
from diffquad.core.constants import GRAVITY


@dataclass
class FlatRef(Batched):
    """Flat outputs at one time instant, batched (leading dims [..., B])."""

    pos: Tensor  # [B,3] m, world
    vel: Tensor  # [B,3] m/s
    acc: Tensor  # [B,3] m/s^2
    jerk: Tensor  # [B,3] m/s^3
    snap: Tensor  # [B,3] m/s^4
    yaw: Tensor  # [B] rad (continuous, not wrapped)
    yaw_rate: Tensor  # [B] rad/s
    yaw_acc: Tensor  # [B] rad/s^2

    def hold(self, mask: Tensor) -> FlatRef:
        """Copy with all derivatives zeroed where `mask` [..., B] is true (position and yaw kept)."""
        m3 = mask.unsqueeze(-1)
        return FlatRef(
            self.pos, *(x.masked_fill(m3, 0.0) for x in (self.vel, self.acc, self.jerk, self.snap)),
            self.yaw, self.yaw_rate.masked_fill(mask, 0.0), self.yaw_acc.masked_fill(mask, 0.0),
        )


class Trajectory:
    """Base class. Subclasses implement `_eval(t)` for t [..., B] in [0, duration] and list in `_batched` the
    names of their tensor attributes whose dim 0 is the env dim (used by `to` and `__getitem__`).

    `traj(t)`: t is a python float or a Tensor [B] (per-env time) in s. t is clamped to [0, duration]; beyond
    `duration` the final position/yaw is held with zero derivatives.
    """

    _batched: tuple[str, ...] = ()

    def __init__(self, batch_size: int, duration: float, device=None, dtype=torch.float32):
        self.batch_size = int(batch_size)
        self.duration = float(duration)
        self.device = torch.device(device if device is not None else "cpu")
        self.dtype = dtype

    def _eval(self, t: Tensor) -> FlatRef:  # pragma: no cover - abstract
        raise NotImplementedError

    def _time(self, t) -> Tensor:
        t = torch.as_tensor(t, dtype=self.dtype, device=self.device)
        return t.expand(self.batch_size) if t.dim() == 0 else t

    def _check_grid(self, dt: float, chunk: int = 64):
        """Yield (acc [M,B,3], jerk [M,B,3], yaw_rate [M,B], valid [M,B] or None) on a uniform grid on
        [0, duration] with step ≤ dt (both ends included), M ≤ `chunk` instants at a time (feasibility
        check)."""
        n = max(math.ceil(self.duration / dt), 1) + 1
        grid = torch.linspace(0.0, self.duration, n, dtype=self.dtype, device=self.device)
        for i in range(0, n, chunk):
            ref = self._eval(grid[i : i + chunk, None].expand(-1, self.batch_size))
            yield ref.acc, ref.jerk, ref.yaw_rate, None

    def __call__(self, t) -> FlatRef:
        t = self._time(t)
        return self._eval(t.clamp(0.0, self.duration)).hold(t > self.duration)

    def at_grid(self, t: Tensor) -> FlatRef:
        """The trajectory at the times t [M,B] (M instants of every env) → FlatRef [M,B,…]: one call, the
        values of M calls `self(t[i])`."""
        return self(t)

    def to(self, device=None, dtype=None) -> Trajectory:
        """Copy on another device and/or floating dtype (integer tensors keep their dtype)."""
        out = copy.copy(self)
        out.device = torch.device(device) if device is not None else self.device
        out.dtype = dtype if dtype is not None else self.dtype
        for name in self._batched:
            x = getattr(self, name)
            setattr(out, name, x.to(out.device, out.dtype) if x.is_floating_point() else x.to(out.device))
        return out

    def __getitem__(self, env_ids) -> Trajectory:
        """Subset of envs (int, slice, index list/tensor or bool mask); the result is still batched."""
        if isinstance(env_ids, Tensor):
            env_ids = env_ids.to("cpu")
        idx = torch.arange(self.batch_size)[env_ids].reshape(-1)
        out = copy.copy(self)
        out.batch_size = int(idx.numel())
        for name in self._batched:
            x = getattr(self, name)
            setattr(out, name, x[idx.to(x.device)])
        return out

    def __len__(self) -> int:
        return self.batch_size

    def __repr__(self) -> str:
        return f"{type(self).__name__}(batch_size={self.batch_size}, duration={self.duration})"


def thrust_and_body_rate(acc: Tensor, jerk: Tensor, yaw_rate: Tensor) -> tuple[Tensor, Tensor]:
    """Mass-normalised collective thrust ‖a − g‖ (m/s²) and body-rate estimate (rad/s) from the reference
    acceleration [...,3], jerk [...,3] and yaw rate [...] (e.g. the fields of a FlatRef).

    The rate is the exact differential-flatness result for the tilt part, ‖j_⊥‖/‖a − g‖ with j_⊥ the jerk
    perpendicular to the thrust axis z_b = (a − g)/‖a − g‖, combined with the yaw part ψ̇·(z_w·z_b).
    """
    f = acc + torch.tensor((0.0, 0.0, GRAVITY), dtype=acc.dtype, device=acc.device)
    thrust = torch.linalg.vector_norm(f, dim=-1)
    zb = f / thrust.unsqueeze(-1)
    j_perp = jerk - (jerk * zb).sum(-1, keepdim=True) * zb
    tilt_rate = torch.linalg.vector_norm(j_perp, dim=-1) / thrust
    yaw_part = yaw_rate * zb[..., 2]
    return thrust, torch.sqrt(tilt_rate**2 + yaw_part**2)


def peak_demands(traj: Trajectory, dt: float = 0.02) -> tuple[Tensor, Tensor, Tensor]:
    """Maxima [B] over a time grid of spacing ≤ dt s covering [0, duration] (see `Trajectory._check_grid`)
    of the thrust and body rate of `thrust_and_body_rate`, and of the tilt (rad): the angle between the thrust
    axis a − g and world z (> π/2 means flying inverted). NaN anywhere gives NaN."""
    f_max = torch.full((traj.batch_size,), -math.inf, dtype=traj.dtype, device=traj.device)
    w_max, tilt_max = f_max.clone(), f_max.clone()
    for acc, jerk, yaw_rate, valid in traj._check_grid(dt):
        f, w = thrust_and_body_rate(acc, jerk, yaw_rate)
        tilt = torch.acos(((acc[..., 2] + GRAVITY) / f).clamp(-1.0, 1.0))
        if valid is not None:
            f, w, tilt = (x.masked_fill(~valid, -math.inf) for x in (f, w, tilt))
        f_max = torch.maximum(f_max, f.amax(0))
        w_max = torch.maximum(w_max, w.amax(0))
        tilt_max = torch.maximum(tilt_max, tilt.amax(0))
    return f_max, w_max, tilt_max


def peak_thrust_and_rate(traj: Trajectory, dt: float = 0.02) -> tuple[Tensor, Tensor]:
    """Maxima [B] of `thrust_and_body_rate` over the check grid (see `peak_demands`)."""
    f_max, w_max, _ = peak_demands(traj, dt)
    return f_max, w_max


def check_feasibility(traj: Trajectory, max_accel=None, max_rate=None, dt: float = 0.02, max_tilt=None) -> Tensor:
    """Bool [B]: thrust ≤ max_accel (m/s²), body rate ≤ max_rate (rad/s) and tilt ≤ max_tilt (rad) on the
    whole grid. Limits are floats or [B] tensors; None skips that check. Non-finite values count as
    infeasible.
    """
    ok = torch.ones(traj.batch_size, dtype=torch.bool, device=traj.device)
    if max_accel is None and max_rate is None and max_tilt is None:
        return ok
    f_max, w_max, tilt_max = peak_demands(traj, dt)
    for peak, lim in ((f_max, max_accel), (w_max, max_rate), (tilt_max, max_tilt)):
        if lim is not None:
            ok &= peak <= torch.as_tensor(lim, dtype=traj.dtype, device=traj.device)
    return ok
