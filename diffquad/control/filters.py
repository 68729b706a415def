"""Discrete low-pass IIR filters for batched signals (used by INDI for every measured signal).

`ButterworthLowPass` is a true second-order Butterworth low-pass, discretised with the bilinear (Tustin)
transform and frequency pre-warping, so its −3 dB point is exactly at the requested cutoff f_c:

    H(s) = ω_a² / (s² + √2 ω_a s + ω_a²),   ω_a = (2/T) tan(π f_c T)        (pre-warped analogue cutoff)
    K = tan(π f_c T),  n = 1 + √2 K + K²
    b = (K², 2K², K²) / n,   a = (1, 2(K² − 1)/n, (1 − √2 K + K²)/n)
    y_k = b0 x_k + b1 x_{k−1} + b2 x_{k−2} − a1 y_{k−1} − a2 y_{k−2}

`FirstOrderLowPass` is the bilinear first-order low-pass H(s) = ω_a/(s + ω_a), same pre-warping:
b = (K, K)/(1 + K), a = (1, (K − 1)/(K + 1)).

Both run in transposed direct form II on a batched state [B, ..., order] (any trailing signal shape, any
device/dtype). Every operation is an out-of-place torch op, so the output is differentiable with respect to
the inputs (and to the initial value given to `reset`) and nothing syncs with the host. A fresh filter, or
envs reset without a value, start at steady state on their next input (no start-up transient).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from diffquad.core.batch import env_mask
from diffquad.core.checks import check_dt


def butterworth2_coefficients(cutoff_hz: float, dt: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(b0, b1, b2), (1, a1, a2) of the pre-warped bilinear 2nd-order Butterworth low-pass."""
    _check(cutoff_hz, dt)
    K = math.tan(math.pi * cutoff_hz * dt)
    r2 = math.sqrt(2.0)
    n = 1.0 + r2 * K + K * K
    b0 = K * K / n
    return (b0, 2.0 * b0, b0), (1.0, 2.0 * (K * K - 1.0) / n, (1.0 - r2 * K + K * K) / n)


def first_order_coefficients(cutoff_hz: float, dt: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """(b0, b1), (1, a1) of the pre-warped bilinear first-order low-pass."""
    _check(cutoff_hz, dt)
    K = math.tan(math.pi * cutoff_hz * dt)
    return (K / (1.0 + K), K / (1.0 + K)), (1.0, (K - 1.0) / (K + 1.0))


def _check(cutoff_hz: float, dt: float) -> None:
    check_dt(dt)
    if not (isinstance(cutoff_hz, (int, float)) and 0 < cutoff_hz < 0.5 / dt):
        raise ValueError(f"cutoff_hz must be in (0, Nyquist = {0.5 / dt:g} Hz), got {cutoff_hz!r}")


class IIRLowPass:
    """A batched IIR filter with unit DC gain in transposed direct form II.

    b, a: numerator and denominator coefficients (a[0] = 1) of equal length order + 1.
    Call `f(x)` once per sample with x [B, ...]; it returns the filtered sample (same shape) and advances
    the state. `reset(env_ids, value)` puts the given envs (index tensor / bool mask; None: all) at steady
    state at `value` (a tensor of those envs [n, ...] or of the whole batch [B, ...], or a number); without
    a value they start at steady state on their next input.
    """

    def __init__(self, b, a, device=None, dtype=None) -> None:
        if len(b) != len(a) or len(a) < 2 or a[0] != 1.0:
            raise ValueError("IIR coefficients: need len(b) == len(a) ≥ 2 and a[0] == 1")
        self.b = tuple(float(v) for v in b)
        self.a = tuple(float(v) for v in a)
        self.order = len(a) - 1
        self.device, self.dtype = device, dtype
        # steady state at value v: z_i = c_i v with c_i = Σ_{j>i} (b_j − a_j) (transposed DF-II)
        self._ss = tuple(sum(self.b[j] - self.a[j] for j in range(i + 1, self.order + 1)) for i in range(self.order))
        self.state: Tensor | None = None  # [B, ..., order]
        self._fresh: Tensor | None = None  # [B] bool: initialise at steady state on the next input

    @property
    def dc_gain(self) -> float:
        return sum(self.b) / sum(self.a)

    def steady_state(self, value: Tensor) -> Tensor:
        """Internal state [..., order] that makes the filter output `value` [...] forever for a constant input."""
        c = torch.tensor(self._ss, dtype=value.dtype, device=value.device)
        return value.unsqueeze(-1) * c

    def reset(self, env_ids: Tensor | None = None, value: Tensor | float | None = None) -> None:
        if env_ids is None:
            if value is None:
                self.state, self._fresh = None, None
                return
            v = torch.as_tensor(value, device=self.device, dtype=self.dtype)
            if v.dim() == 0:
                if self.state is None:
                    raise ValueError("reset(value=<number>) needs the signal shape: pass a tensor [B, ...]")
                v = v.to(self.state.dtype).expand(self.state.shape[:-1])
            self.state = self.steady_state(v)
            self._fresh = torch.zeros(v.shape[0], dtype=torch.bool, device=v.device)
            return
        if self.state is None:
            if value is None:
                return  # not started yet: every env initialises on its first input anyway
            raise ValueError("reset(env_ids, value) before the first sample: reset all envs with a [B, ...] value")
        B = self.state.shape[0]
        mask = env_mask(env_ids, B, self.state.device)
        mb = mask.reshape(B, *([1] * (self.state.dim() - 1)))
        if value is None:
            self._fresh = self._fresh | mask
            return
        v = torch.as_tensor(value, device=self.state.device, dtype=self.state.dtype)
        sig = self.state.shape[:-1]
        if v.dim() == 0 or (v.dim() == len(sig) and v.shape[0] == B):
            full = v.expand(sig)
        else:  # values of the selected envs only
            full = torch.zeros(sig, dtype=v.dtype, device=v.device).index_copy(0, _indices(env_ids, mask), v.expand(-1, *sig[1:]))
        self.state = torch.where(mb, self.steady_state(full), self.state)
        self._fresh = self._fresh & ~mask

    def __call__(self, x: Tensor) -> Tensor:
        if self.state is None:
            self.state = self.steady_state(x)
            self._fresh = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        else:
            mb = self._fresh.reshape(-1, *([1] * (x.dim())))
            self.state = torch.where(mb, self.steady_state(x), self.state)
            self._fresh = torch.zeros_like(self._fresh)
        z = self.state
        y = self.b[0] * x + z[..., 0]
        new = []
        for i in range(1, self.order + 1):
            zi = self.b[i] * x - self.a[i] * y
            if i < self.order:
                zi = zi + z[..., i]
            new.append(zi)
        self.state = torch.stack(new, -1)
        return y

    def detach_(self) -> IIRLowPass:
        """Cut the autograd history of the state (for truncated back-propagation through time)."""
        if self.state is not None:
            self.state = self.state.detach()
        return self


class ButterworthLowPass(IIRLowPass):
    """Second-order Butterworth low-pass at `cutoff_hz` for samples every `dt` s (pre-warped bilinear)."""

    def __init__(self, cutoff_hz: float, dt: float, device=None, dtype=None) -> None:
        b, a = butterworth2_coefficients(cutoff_hz, dt)
        super().__init__(b, a, device, dtype)
        self.cutoff_hz, self.dt = float(cutoff_hz), float(dt)


class FirstOrderLowPass(IIRLowPass):
    """First-order low-pass at `cutoff_hz` for samples every `dt` s (pre-warped bilinear)."""

    def __init__(self, cutoff_hz: float, dt: float, device=None, dtype=None) -> None:
        b, a = first_order_coefficients(cutoff_hz, dt)
        super().__init__(b, a, device, dtype)
        self.cutoff_hz, self.dt = float(cutoff_hz), float(dt)


def _indices(env_ids, mask: Tensor) -> Tensor:
    ids = torch.as_tensor(env_ids, device=mask.device)
    if ids.dtype == torch.bool:
        return mask.nonzero().squeeze(-1)  # a bool mask with per-env values needs its indices (syncs)
    return ids.long().reshape(-1)
