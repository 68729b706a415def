"""The paper code's disturbance sampling (github valmik/AdaptiveQuadBench, aqb/config/randomization_config.py,
and its simulator fork Dz298/rotorpy, wind/dryden_utils.py), batched: the `paper` setting's scenario variants.

* Wind mean: speed s (given), direction v/‖v‖ with v ~ U(−1, 1)³ (not uniform on the sphere: the cube's
  diagonals are denser; it has a vertical component). `aqb_wind_mean(g, speed)`.
* Dryden gusts (`AQBDrydenWind`): per world axis i the original's "GustModelBase" with V = 1 m/s airspeed,
  length scales L = (15.41, 15.41, 2.0) m (altitude 2 m: L_z = 2 m, L_x = L_y = h_ft / (0.177 + 0.000823
  h_ft)^1.2 converted to m) and σ_i ~ U(30, 60) per axis: the continuous filter

      H(s) = α (1 + b s) / (1 + c s)²,   α = σ √(2L/(πV)), b = 2√3 L/V, c = 2L/V

  discretised with the bilinear (Tustin) transform at the control period dt and driven by white noise
  u_k ~ U(−1, 1) per step (not scaled by dt). With y, u the filter output and input:

      C1 y_k = C4 u_k + C5 u_{k−1} + C6 u_{k−2} − C2 y_{k−1} − C3 y_{k−2},
      C1 = 1 + 2δ/dt + 4γ/dt², C2 = 2 − 8γ/dt², C3 = 1 − 2δ/dt + 4γ/dt², δ = 2c, γ = c²,
      C4 = α + 2αb/dt, C5 = 2α, C6 = α − 2αb/dt.

  The filters start from zero (u, y = 0), so the gusts grow during a trial (c = 30.8 s horizontally: over
  5 s the filter acts as an integrator). Wind at step k (world, m/s) = mean + y_k; `step(dt)` advances the
  filters first and returns y_k, as the original's `update` is called before each vehicle step.
* Force / torque: each world (force) / body (torque) component U(0, max) (the positive octant); mean
  magnitude ≈ 0.96 max. `octant_vectors(g, batch, max)`.

All draws come from a `torch.Generator` (float64 on the generator's device), so a seed fixes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.scenarios.base import ScenarioSample, check_dt, expand_params

#: the original's Dryden length scales (m) at 2 m altitude: x, y (15.41 m) and z (2 m)
_H_FT = 3.281 * 2.0
AQB_LENGTHS = (_H_FT / (0.177 + 0.000823 * _H_FT) ** 1.2 / 3.281,) * 2 + (2.0,)
AQB_AIRSPEED = 1.0  # m/s, V of the original's gust filters
AQB_SIGMA_RANGE = (30.0, 60.0)  # σ per axis, scales U(−1, 1) white noise


def _u(g: torch.Generator, shape, lo: float, hi: float) -> Tensor:
    return lo + (hi - lo) * torch.rand(shape, generator=g, device=g.device, dtype=torch.float64)


def aqb_wind_direction(g: torch.Generator, batch: int) -> Tensor:
    """Unit vectors [batch,3] v/‖v‖ with v ~ U(−1, 1)³ (float64)."""
    v = _u(g, (batch, 3), -1.0, 1.0)
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def aqb_wind_mean(g: torch.Generator, speed: Tensor) -> Tensor:
    """Mean wind [B,3] m/s (world): `speed` [B] along `aqb_wind_direction`."""
    return speed.to(torch.float64)[:, None] * aqb_wind_direction(g, speed.shape[0])


def octant_vectors(g: torch.Generator, batch: int, maximum: float, minimum: float = 0.0) -> Tensor:
    """Vectors [batch,3] with every component U(minimum, maximum) (float64; the original: minimum 0)."""
    return _u(g, (batch, 3), float(minimum), float(maximum))


def aqb_gust_sigma(g: torch.Generator, batch: int) -> Tensor:
    """σ [batch,3] per axis, U(30, 60) (float64)."""
    return _u(g, (batch, 3), *AQB_SIGMA_RANGE)


def aqb_filter_coefficients(sigma: Tensor, dt: float) -> tuple[Tensor, ...]:
    """(C1..C6) [B,3] of the original's Tustin gust filter for σ [B,3] at period dt (float64)."""
    L = torch.tensor(AQB_LENGTHS, dtype=torch.float64, device=sigma.device)
    V = AQB_AIRSPEED
    alpha = sigma.to(torch.float64) * torch.sqrt(2.0 * L / (math.pi * V))
    beta = alpha * (2.0 * math.sqrt(3.0) * L / V)
    c = 2.0 * L / V
    delta, gamma = 2.0 * c, c * c
    one = torch.ones_like(alpha)
    C1 = one * (1.0 + 2.0 * delta / dt + 4.0 * gamma / dt**2)
    C2 = one * (2.0 - 8.0 * gamma / dt**2)
    C3 = one * (1.0 - 2.0 * delta / dt + 4.0 * gamma / dt**2)
    return C1, C2, C3, alpha + 2.0 * beta / dt, 2.0 * alpha, alpha - 2.0 * beta / dt


class AQBDrydenWind:
    """Batched `WindModel`: mean [B,3] m/s (world) plus the original's gust filters with σ [B,3].

    seed seeds the model's own generator (the white noise); `reset(env_ids)` puts the filters of those envs
    back at zero; `step(dt)` advances them one period and returns the wind [B,3] (no host syncs).
    """

    def __init__(self, mean: Tensor, sigma: Tensor, *, seed: int = 0, device=None, dtype=None) -> None:
        device = torch.device(device) if device is not None else mean.device
        self.device, self.dtype = device, dtype or mean.dtype
        self.mean = mean.to(device, self.dtype).reshape(-1, 3)
        self.sigma = sigma.to(device, torch.float64).reshape(-1, 3)
        self.batch_size = self.mean.shape[0]
        if self.sigma.shape[0] != self.batch_size:
            raise ValueError(f"mean and sigma must both have shape ({self.batch_size}, 3)")
        self.seed = int(seed)
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(self.seed)
        self._cache: dict[float, tuple[Tensor, ...]] = {}
        self.reset()

    def _coeffs(self, dt: float) -> tuple[Tensor, ...]:
        hit = self._cache.get(dt)
        if hit is None:
            hit = self._cache[dt] = tuple(c.to(self.dtype) for c in aqb_filter_coefficients(self.sigma, dt))
        return hit

    def reset(self, env_ids: Tensor | None = None) -> None:
        z = torch.zeros(self.batch_size, 3, device=self.device, dtype=self.dtype)
        if env_ids is None:
            self._u1, self._u2, self._y1, self._y2 = z, z.clone(), z.clone(), z.clone()
            return
        ids = torch.as_tensor(env_ids, device=self.device)
        mask = ids if ids.dtype == torch.bool else torch.zeros(self.batch_size, dtype=torch.bool,
                                                               device=self.device).index_fill(0, ids.long(), True)
        keep = ~mask[:, None]
        self._u1, self._u2, self._y1, self._y2 = (torch.where(keep, x, z) for x in
                                                  (self._u1, self._u2, self._y1, self._y2))

    def gust(self) -> Tensor:
        """Current gust y_k [B,3] m/s (world)."""
        return self._y1

    def step(self, dt: float) -> Tensor:
        C1, C2, C3, C4, C5, C6 = self._coeffs(float(dt))
        u = 2.0 * torch.rand((self.batch_size, 3), generator=self.generator, device=self.device,
                             dtype=self.dtype) - 1.0
        y = (C4 * u + C5 * self._u1 + C6 * self._u2 - C2 * self._y1 - C3 * self._y2) / C1
        self._u2, self._u1, self._y2, self._y1 = self._u1, u, self._y1, y
        return self.mean + y


@dataclass(eq=False)
class AQBWindSample(ScenarioSample):
    """The paper code's wind draw: mean [B,3] m/s (world), sigma [B,3] (per axis), seed of the white noise."""

    mean: Tensor
    sigma: Tensor
    seed: int

    def wind_model(self, device=None, dtype=None) -> AQBDrydenWind:
        return AQBDrydenWind(self.mean, self.sigma, seed=self.seed, device=device or self.mean.device,
                             dtype=dtype or self.mean.dtype)

    def disturbances(self, nominal: QuadParams, dt: float) -> Disturbances:
        p = expand_params(nominal, self.batch)
        check_dt(dt)
        return Disturbances(wind=self.wind_model(p.device, p.dtype))

    def describe(self) -> dict[str, Tensor]:
        return {"wind_mean_speed": self.mean.norm(dim=-1), "wind_mean": self.mean, "gust_sigma": self.sigma}


def sample_aqb_wind(name: str, batch: int, intensity: float | None, g: torch.Generator, speed: Tensor,
                    device, dtype) -> AQBWindSample:
    """Draw the paper code's wind for `batch` envs with mean speeds `speed` [B] (m/s): direction, σ, seed."""
    mean = aqb_wind_mean(g, speed)
    sigma = aqb_gust_sigma(g, batch)
    seed = int(torch.randint(0, 2**62, (1,), generator=g, device=g.device))
    return AQBWindSample(name, batch, intensity, mean.to(device, dtype), sigma.to(device, dtype), seed)


__all__ = ["AQBWindSample", "sample_aqb_wind", "AQBDrydenWind", "AQB_LENGTHS", "aqb_filter_coefficients", "aqb_gust_sigma", "aqb_wind_direction",
           "aqb_wind_mean", "octant_vectors"]
