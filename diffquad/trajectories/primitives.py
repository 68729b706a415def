"""Randomised min-jerk motion primitives (world frame, SI units), batched: env i has its own trajectory.

* `RandomPrimitives` ("random"): a chain of short min-jerk segments, continuous in pos/vel/acc (C²; jerk and
  snap jump at the junctions), starting at rest at the origin. See `RandomPrimitiveConfig` for the sampling.
* `Primitive` ("primitive"): one min-jerk segment over the whole duration from rest at the origin to a random
  end position, velocity and acceleration (each component U(−2, 2)).

All randomness comes from the caller's `torch.Generator` (sampled on the generator's device in float64, then
cast), so the same seed gives the same trajectories on every device. With `max_accel` (max mass-normalised
collective thrust, m/s²) and/or `max_rate` (body-rate limit, rad/s) set, envs whose trajectory violates a
limit on a dense grid (see `check_feasibility`) are resampled, only those envs, up to `max_resample` times;
then a RuntimeError is raised.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from diffquad.core.constants import GRAVITY
from diffquad.trajectories.base import FlatRef, Trajectory, check_feasibility
from diffquad.trajectories.min_jerk import min_jerk_coeffs, min_jerk_eval

_F64 = torch.float64


# Column layout of SegmentChain.coef [B,K,24]: one gather per evaluation fetches a whole segment.
_COLS = {"starts": (0, 1), "T": (1, 2), "p0": (2, 5), "v0": (5, 8), "a0": (8, 11), "alpha": (11, 14),
         "beta": (14, 17), "gamma": (17, 20), "y0": (20, 21), "y_alpha": (21, 22), "y_beta": (22, 23),
         "y_gamma": (23, 24)}


class SegmentChain(Trajectory):
    """Piecewise min-jerk trajectory. Env b uses segments 0..n_seg[b]−1 of K padded slots.

    `coef` [B,K,24] packs per segment: start time and duration T (s), start state p0, v0, a0 and Mueller
    coefficients alpha, beta, gamma (each 3, world frame), and a rest-to-rest min-jerk yaw move: y0 (rad),
    y_alpha, y_beta, y_gamma. Each is also readable as a property: `traj.p0` [B,K,3]; the 1-wide ones
    (starts, T, y0, ...) as [B,K]. `n_seg` [B] long.
    """

    _batched = ("coef", "n_seg")

    def _eval(self, t: Tensor) -> FlatRef:
        idx = (t.unsqueeze(-1) >= self.starts).sum(-1) - 1  # [...,B]
        idx = torch.minimum(idx.clamp(min=0), self.n_seg - 1)
        b = torch.arange(self.batch_size, device=t.device).expand_as(idx)
        c = self.coef[b, idx]  # [...,B,24]
        tau = t - c[..., 0]
        pos, vel, acc, jerk, snap = min_jerk_eval(
            c[..., 2:5], c[..., 5:8], c[..., 8:11], c[..., 11:14], c[..., 14:17], c[..., 17:20], tau
        )
        y0 = c[..., 20:21]
        zero = torch.zeros_like(y0)
        yaw, yaw_rate, yaw_acc, _, _ = min_jerk_eval(
            y0, zero, zero, c[..., 21:22], c[..., 22:23], c[..., 23:24], tau
        )
        return FlatRef(pos, vel, acc, jerk, snap, yaw.squeeze(-1), yaw_rate.squeeze(-1), yaw_acc.squeeze(-1))

    def at_grid(self, t: Tensor) -> FlatRef:
        """The chain at the times t [M,B] → FlatRef [M,B,…]: the floats of `self(t[i])` row by row (the same
        segment index and elementwise ops as `_eval`), each [M,B,3] field stored with the batch fastest
        ([M,3,B] in memory). Each instant's segment coefficients are gathered (`index_select`) from a
        component-major copy of `coef`, so the arithmetic runs on contiguous rows of B values instead of
        strided [..., 3] slices of one [M,B,24] gather (≈ 10× less time for 16384 envs, M of a few)."""
        t = torch.as_tensor(t, dtype=self.dtype, device=self.device)
        if t.dim() != 2 or t.shape[1] != self.batch_size:
            return super().at_grid(t)
        tc = t.clamp(0.0, self.duration)
        cols, starts = self._component_major()
        idx = (tc.unsqueeze(1) >= starts).sum(1) - 1  # [M,B]: (t >= starts).sum(-1) - 1 as in _eval
        idx = torch.minimum(idx.clamp(min=0), self.n_seg - 1)
        M, (B, K, C) = tc.shape[0], self.coef.shape
        flat = idx + torch.arange(B, device=idx.device) * K  # row of env b's segment in cols' [B*K] columns
        c = torch.empty((M, C, B), dtype=cols.dtype, device=cols.device)
        for m in range(M):
            torch.index_select(cols, 1, flat[m], out=c[m])  # [M,24,B]: column j of an instant is one row

        def f(lo: int, hi: int) -> Tensor:  # columns lo:hi as [M,B,hi-lo] (batch fastest)
            return c[:, lo:hi].transpose(1, 2)

        tau = tc - c[:, 0]
        pos, vel, acc, jerk, snap = min_jerk_eval(f(2, 5), f(5, 8), f(8, 11), f(11, 14), f(14, 17), f(17, 20),
                                                  tau)
        y0 = f(20, 21)
        zero = torch.zeros_like(y0)
        yaw, yaw_rate, yaw_acc, _, _ = min_jerk_eval(y0, zero, zero, f(21, 22), f(22, 23), f(23, 24), tau)
        yaw, yaw_rate, yaw_acc = yaw.squeeze(-1), yaw_rate.squeeze(-1), yaw_acc.squeeze(-1)
        held = t > self.duration  # FlatRef.hold, in place on the fresh tensors
        for x in (vel, acc, jerk, snap):
            x.masked_fill_(held.unsqueeze(-1), 0.0)
        for x in (yaw_rate, yaw_acc):
            x.masked_fill_(held, 0.0)
        return FlatRef(pos, vel, acc, jerk, snap, yaw, yaw_rate, yaw_acc)

    def _component_major(self) -> tuple[Tensor, Tensor]:
        """(coef as [24, B·K], contiguous; the segments' start times [1,K,B]) for `at_grid`, kept
        until `coef` is replaced or changed in place."""
        memo = self.__dict__.get("_cm")
        if memo is None or memo[0] is not self.coef or memo[1] != self.coef._version:
            B, K, C = self.coef.shape
            cols = self.coef.permute(2, 0, 1).reshape(C, B * K).contiguous()
            starts = self.coef[..., 0].T.contiguous().unsqueeze(0)  # [1,K,B]
            memo = self._cm = (self.coef, self.coef._version, cols, starts)
        return memo[2], memo[3]

    def _check_grid(self, dt: float, chunk: int = 16):
        """Per-segment local grids with step ≤ dt that include both segment ends, so both sides of every
        junction (where the jerk jumps) are checked; slots beyond n_seg are marked invalid."""
        K = int(self.n_seg.max())
        c = self.coef[:, :K].transpose(0, 1)  # [K,B,24]
        n = max(math.ceil(float(c[..., 1].max()) / dt), 1) + 1
        u = torch.linspace(0.0, 1.0, n, dtype=self.dtype, device=self.device)
        valid = (torch.arange(K, device=self.device)[:, None] < self.n_seg).expand(min(chunk, n), K, -1)
        a0, alpha, beta, gamma = c[..., 8:11], c[..., 11:14], c[..., 14:17], c[..., 17:20]
        ya, yb, yg = c[..., 21], c[..., 22], c[..., 23]
        for i in range(0, n, chunk):
            tau = u[i : i + chunk, None, None] * c[..., 1]  # [m,K,B]
            t = tau.unsqueeze(-1)
            jerk = (0.5 * alpha * t + beta) * t + gamma
            acc = ((alpha / 6.0 * t + 0.5 * beta) * t + gamma) * t + a0
            yaw_rate = ((ya / 24.0 * tau + yb / 6.0) * tau + 0.5 * yg) * tau * tau
            m = tau.shape[0]
            yield (acc.reshape(m * K, -1, 3), jerk.reshape(m * K, -1, 3), yaw_rate.reshape(m * K, -1),
                   valid[:m].reshape(m * K, -1))


def _col_property(name: str) -> property:
    lo, hi = _COLS[name]
    if hi - lo == 1:
        return property(lambda self: self.coef[..., lo], doc=f"{name} [B,K]")
    return property(lambda self: self.coef[..., lo:hi], doc=f"{name} [B,K,{hi - lo}]")


for _name in _COLS:
    setattr(SegmentChain, _name, _col_property(_name))


def _chain_fields(d: Tensor, n_seg: Tensor, P: Tensor, V: Tensor, A: Tensor, Y: Tensor) -> dict[str, Tensor]:
    """`coef`/`n_seg` from durations d [n,K] and segment end states P, V, A [n,K,3], end yaw Y [n,K]
    (the chain starts at rest at the origin with yaw 0)."""

    def prev(x: Tensor) -> Tensor:
        return torch.cat((torch.zeros_like(x[:, :1]), x[:, :-1]), 1)

    p0, v0, a0 = prev(P), prev(V), prev(A)
    alpha, beta, gamma = min_jerk_coeffs(p0, v0, a0, P, V, A, d)
    Y = Y.unsqueeze(-1)
    y0, zero = prev(Y), torch.zeros_like(Y)
    y_alpha, y_beta, y_gamma = min_jerk_coeffs(y0, zero, zero, Y, zero, zero, d)
    starts = (d.cumsum(-1) - d).unsqueeze(-1)
    coef = torch.cat(
        (starts, d.unsqueeze(-1), p0, v0, a0, alpha, beta, gamma, y0, y_alpha, y_beta, y_gamma), -1
    )
    return {"coef": coef, "n_seg": n_seg}


def _fmt(lim: Tensor | None) -> str:
    if lim is None:
        return "None"
    lo, hi = float(lim.min()), float(lim.max())
    return f"{lo:g}" if lo == hi else f"[{lo:g}..{hi:g}]"


def _limit(x, batch: int, device) -> Tensor | None:
    if x is None:
        return None
    return torch.as_tensor(x, dtype=_F64).to(device).reshape(-1).expand(batch).clone()


class _SampledChain(SegmentChain):
    """Segment chain drawn by `_sample(n, generator, device) -> fields` with feasibility resampling."""

    def _sample(self, n: int, generator, device) -> dict[str, Tensor]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _build(self, batch, generator, device, dtype, duration, max_accel, max_rate, check_dt, max_resample,
               max_tilt=None):
        if duration <= 0:
            raise ValueError(f"duration must be > 0, got {duration}")
        sdev = generator.device if generator is not None else torch.device("cpu")
        Trajectory.__init__(self, batch, duration, sdev, _F64)
        for k, v in self._sample(batch, generator, sdev).items():
            setattr(self, k, v)
        lim_a, lim_w = _limit(max_accel, batch, sdev), _limit(max_rate, batch, sdev)
        if lim_a is not None and bool((lim_a <= GRAVITY).any()):
            raise ValueError(f"max_accel must exceed g = {GRAVITY} m/s^2 (else no hover), got {_fmt(lim_a)}")
        if lim_a is not None or lim_w is not None or max_tilt is not None:
            todo = torch.arange(batch, device=sdev)
            for attempt in range(max_resample + 1):
                ok = check_feasibility(
                    self[todo],
                    None if lim_a is None else lim_a[todo],
                    None if lim_w is None else lim_w[todo],
                    check_dt,
                    max_tilt,
                )
                todo = todo[~ok]
                if todo.numel() == 0:
                    break
                if attempt == max_resample:
                    raise RuntimeError(
                        f"{type(self).__name__}: {todo.numel()} of {batch} envs still infeasible after "
                        f"{max_resample} resamplings (max_accel={_fmt(lim_a)} m/s^2, "
                        f"max_rate={_fmt(lim_w)} rad/s, max_tilt={max_tilt} rad); relax the limits or the "
                        "sampling bounds"
                    )
                for k, v in self._sample(int(todo.numel()), generator, sdev).items():
                    getattr(self, k)[todo] = v
        self.__dict__.update(self.to(device, dtype).__dict__)


@dataclass(frozen=True)
class RandomPrimitiveConfig:
    """Sampling bounds of `RandomPrimitives` (all uniform, per component where a vector).

    Segment k: nominal duration U(seg_duration) s; end position = start + U(−max_displacement, +) m per axis;
    end velocity U(−max_vel, +) m/s and end acceleration U(−max_acc, +) m/s² per component. The number of
    segments n is the one whose cumulative nominal duration is closest to the total duration; all durations
    are then scaled by a common factor so the n segments cover it exactly (≈ ±15 % for 5 s). With
    `end_at_rest` the last segment ends with zero velocity and acceleration (smooth hold after the end).
    With `random_yaw` each segment is a rest-to-rest min-jerk yaw move of U(−1, 1)·(8/15)·max_yaw_rate·T rad,
    so |yaw rate| ≤ max_yaw_rate; otherwise yaw ≡ 0. Feasibility is checked every `check_dt` s; every sampled
    chain must keep its thrust axis within `max_tilt_deg` of vertical (None: no tilt check).

    Defaults: segments of 1.2–2 s, ≤ 1 m displacement, ≤ 1.5 m/s and ≤ 1.5 m/s² at the junctions, ≤ 45° tilt.
    (Wider bounds — 0.8–1.6 s, 1.5 m, 2 m/s, 2 m/s² — gave chains where 44 % demanded inverted flight and
    91 % more than 60° of tilt: a test of aerobatics, not of disturbance rejection.) The peak demands of the
    defaults have medians of ≈ 13 m/s² thrust and ≈ 3 rad/s body rate.
    """

    seg_duration: tuple[float, float] = (1.2, 2.0)
    max_displacement: float = 1.0
    max_vel: float = 1.5
    max_acc: float = 1.5
    max_tilt_deg: float | None = 45.0
    end_at_rest: bool = True
    random_yaw: bool = False
    max_yaw_rate: float = 1.0
    check_dt: float = 0.02
    max_resample: int = 50


class RandomPrimitives(_SampledChain):
    """The paper's randomised motion primitives: a C² chain of min-jerk segments from rest at the origin.

    `config` (default `RandomPrimitiveConfig()`), with any of its fields overridden by keyword.
    """

    def __init__(self, batch: int, *, generator: torch.Generator | None = None, device="cpu",
                 dtype=torch.float32, duration: float = 5.0, max_accel=None, max_rate=None,
                 config: RandomPrimitiveConfig | None = None, **overrides):
        cfg = dataclasses.replace(config or RandomPrimitiveConfig(), **overrides)
        lo, hi = cfg.seg_duration
        if not 0 < lo <= hi:
            raise ValueError(f"seg_duration must satisfy 0 < lo <= hi, got {cfg.seg_duration}")
        self.config = cfg
        tilt = None if cfg.max_tilt_deg is None else math.radians(cfg.max_tilt_deg)
        self._build(batch, generator, device, dtype, duration, max_accel, max_rate, cfg.check_dt,
                    cfg.max_resample, tilt)

    def _sample(self, n, generator, device):
        cfg, D = self.config, self.duration
        lo, hi = cfg.seg_duration
        K = math.floor(D / lo) + 2  # ≥ any segment count the rule below can pick

        def u(*shape):
            return torch.rand(*shape, generator=generator, device=device, dtype=_F64)

        d = lo + (hi - lo) * u(n, K)
        c = d.cumsum(-1)
        n_seg = (c - D).abs().argmin(-1) + 1
        d = d * (D / c.gather(-1, (n_seg - 1).unsqueeze(-1)))
        P = ((2 * u(n, K, 3) - 1) * cfg.max_displacement).cumsum(1)
        V = (2 * u(n, K, 3) - 1) * cfg.max_vel
        A = (2 * u(n, K, 3) - 1) * cfg.max_acc
        r = 2 * u(n, K) - 1  # drawn always, so positions don't depend on random_yaw
        if cfg.end_at_rest:
            last = (torch.arange(K, device=device) >= (n_seg - 1).unsqueeze(-1)).unsqueeze(-1)
            V, A = V.masked_fill(last, 0.0), A.masked_fill(last, 0.0)
        dpsi = r * (cfg.max_yaw_rate * 8.0 / 15.0) * d if cfg.random_yaw else torch.zeros_like(d)
        return _chain_fields(d, n_seg, P, V, A, dpsi.cumsum(-1))


class Primitive(_SampledChain):
    """One min-jerk primitive over `duration` s from rest at the origin to an end position (m), velocity (m/s)
    and acceleration (m/s²) each U(−max_pos|vel|acc, +) per component (defaults 2, as in the paper's code).
    Yaw ≡ 0. Beyond `duration` the end position is held (velocity/acceleration drop to zero)."""

    def __init__(self, batch: int, *, generator: torch.Generator | None = None, device="cpu",
                 dtype=torch.float32, duration: float = 5.0, max_accel=None, max_rate=None,
                 max_pos: float = 2.0, max_vel: float = 2.0, max_acc: float = 2.0,
                 check_dt: float = 0.02, max_resample: int = 50):
        self.bounds = (float(max_pos), float(max_vel), float(max_acc))
        self._build(batch, generator, device, dtype, duration, max_accel, max_rate, check_dt, max_resample)

    def _sample(self, n, generator, device):
        def u(*shape):
            return torch.rand(*shape, generator=generator, device=device, dtype=_F64)

        mp, mv, ma = self.bounds
        P, V, A = ((2 * u(n, 1, 3) - 1) * m for m in (mp, mv, ma))
        d = torch.full((n, 1), self.duration, dtype=_F64, device=device)
        n_seg = torch.ones(n, dtype=torch.long, device=device)
        return _chain_fields(d, n_seg, P, V, A, torch.zeros_like(d))
