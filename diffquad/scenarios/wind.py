"""Wind: a constant horizontal mean wind plus stationary Dryden turbulence (MIL-F-8785C, low altitude).

Turbulence model (MIL-F-8785C §3.7; MIL-HDBK-1797 App. R), h = altitude in ft, lengths in ft:
  L_w = h,  L_u = L_v = h / (0.177 + 0.000823 h)^1.2,  σ_u/σ_w = σ_v/σ_w = 1 / (0.177 + 0.000823 h)^0.4,
  H_u(s) = σ_u sqrt(2 L_u/(π V)) / (1 + T_u s),                        T_u = L_u / V,
  H_v(s) = σ_v sqrt(L_v/(π V)) (1 + √3 T_v s) / (1 + T_v s)²,          T_v = L_v / V,  same for w.
These are the MIL-F-8785C forms for the MIL-F-8785C lengths; MIL-HDBK-1797 writes the same filters with
2 L_v and half lengths (L_v = L_u/2, L_w = h/2), which is identical. (Mixing the 1797 form with the 8785C
lengths would double T_v and T_w.) Here σ_u = σ_v = gust_std (m/s) and σ_w follows the ratio; the airspeed
is V = max(mean wind speed, min_airspeed), i.e. a hovering vehicle in a frozen field carried by the mean wind.

Discretisation is exact at the control period dt (the filters are driven by continuous white noise and
sampled; no approximation), so the stationary variance is exactly σ² for any dt, and each env starts in the
stationary distribution. In normalised states: u: z' = a z + sqrt(1 − a²) ξ, a = e^{−dt/T_u}, output σ_u z;
v, w: the companion-form state scaled to covariance I/4, Φ = e^{−r} [[1+r, r], [−r, 1−r]], r = dt/T,
process noise Q = (I − Φ Φᵀ)/4 (Q_11 via the regularised incomplete gamma P(3, 2r) for accuracy at small r),
output σ (z_1 + √3 z_2).

Frames: the turbulence (u, v, w) is in the mean-wind frame, u along the mean wind's horizontal direction
(azimuth ψ from world x), v horizontal and 90° to its left, w up; it is rotated into world axes and added
to the mean wind (m/s, world).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.scenarios.aqb_sampling import AQBWindSample, sample_aqb_wind
from diffquad.scenarios.base import Scenario, ScenarioSample, check_dt, expand_params, uniform
from diffquad.scenarios.ranges import Config, IntensitySpec, Range, check_number, check_range

#: `WindConfig.variant` choices
WIND_VARIANTS = ("stationary", "aqb")
FT = 0.3048  # m per ft
_SQRT3 = math.sqrt(3.0)


@dataclass(frozen=True)
class WindConfig(Config):
    """Mean wind + Dryden turbulence (MIL-F-8785C low altitude). mean_speed m/s (horizontal, azimuth uniform);
    gust_std m/s = σ_u = σ_v (σ_w from the spec's ratio at `altitude`); altitude m (converted to ft for the
    spec's formulas); min_airspeed m/s: V = max(mean speed, min_airspeed) sets the turbulence time scales;
    turbulence False = mean wind only. variant "stationary" (this model) or "aqb" (the paper code's wind:
    3-D mean direction and its Dryden filter from zero, `diffquad.scenarios.aqb_sampling`; there gust_std,
    altitude, min_airspeed and turbulence do not apply: σ ~ U(30, 60) per axis)."""

    mean_speed: Range = (0.0, 3.0)
    gust_std: Range = (0.25, 0.5)
    altitude: float = 2.0
    min_airspeed: float = 1.0
    turbulence: bool = True
    variant: str = "stationary"

    def _check(self) -> None:
        if self.variant not in WIND_VARIANTS:
            raise ValueError(f"WindConfig.variant must be one of {WIND_VARIANTS}, got {self.variant!r}")
        self._set("mean_speed", check_range("WindConfig", "mean_speed", self.mean_speed))
        self._set("gust_std", check_range("WindConfig", "gust_std", self.gust_std))
        self._set("altitude", check_number("WindConfig", "altitude", self.altitude, lo=1e-3))
        self._set("min_airspeed", check_number("WindConfig", "min_airspeed", self.min_airspeed, lo=1e-3))
        self._set("turbulence", bool(self.turbulence))


def dryden_low_altitude(altitude_m: float) -> tuple[float, float, float, float]:
    """MIL-F-8785C low-altitude scales at `altitude_m` (m): (L_u, L_v, L_w) in m and σ_w/σ_u."""
    h = altitude_m / FT
    k = 0.177 + 0.000823 * h
    L_uv = h / k**1.2 * FT
    return L_uv, L_uv, h * FT, k**0.4


def mean_wind_frame(azimuth: Tensor) -> Tensor:
    """[B,3,3] columns e_u, e_v, e_w of the mean-wind frame in world axes for azimuths [B] (rad, from world x):
    u along the mean wind, v horizontal 90° to its left, w up."""
    c, s = torch.cos(azimuth), torch.sin(azimuth)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack((torch.stack((c, s, zero), -1), torch.stack((-s, c, zero), -1),
                        torch.stack((zero, zero, one), -1)), -1)


def dryden_time_constants(mean_speed: Tensor, altitude: float, min_airspeed: float) -> Tensor:
    """[B,3] T_u, T_v, T_w (s) = L / V of the low-altitude scales at `altitude` (m), V = max(mean_speed [B]
    m/s, min_airspeed); in mean_speed's dtype (float64 for `dryden_coefficients`)."""
    L_u, L_v, L_w, _ = dryden_low_altitude(altitude)
    V = mean_speed.clamp_min(min_airspeed)
    return torch.stack((L_u / V, L_v / V, L_w / V), -1)


def dryden_sigma(gust_std: Tensor, altitude: float) -> Tensor:
    """[B,3] standard deviations (σ_u, σ_v, σ_w) m/s: σ_u = σ_v = gust_std [B], σ_w from the spec's ratio at
    `altitude` (m)."""
    ratio_w = dryden_low_altitude(altitude)[3]
    return torch.stack((gust_std, gust_std, gust_std * ratio_w), -1)


def dryden_coefficients(time_constants: Tensor, dt: float, dtype: torch.dtype) -> tuple[Tensor, ...]:
    """Exact discrete coefficients of the Dryden filters at period dt (s) for time constants [B,3] (T_u, T_v,
    T_w in s, float64): (a_u, b_u, Φ11, Φ12, Φ21, Φ22, L11, L21, L22) in `dtype`, the u ones [B], the
    second-order ones [B,2] for (v, w); L is the Cholesky factor of the process noise Q (module docstring)."""
    r_u = dt / time_constants[:, 0]
    a_u = torch.exp(-r_u)
    b_u = torch.sqrt(-torch.expm1(-2.0 * r_u))
    r = dt / time_constants[:, 1:]  # [B,2]
    e = torch.exp(-r)
    p11, p12, p21, p22 = e * (1 + r), e * r, -e * r, e * (1 - r)
    q11 = 0.25 * torch.special.gammainc(torch.full_like(r, 3.0), 2.0 * r)
    q12 = 0.5 * r * r * torch.exp(-2.0 * r)
    q22 = 0.25 * (1.0 - torch.exp(-2.0 * r) * (1.0 - 2.0 * r + 2.0 * r * r))
    l11 = torch.sqrt(q11)
    l21 = torch.where(l11 > 0, q12 / l11.clamp_min(1e-300), torch.zeros_like(l11))
    l22 = torch.sqrt((q22 - l21 * l21).clamp_min(0.0))
    return tuple(x.to(dtype) for x in (a_u, b_u, p11, p12, p21, p22, l11, l21, l22))


def dryden_output(zu: Tensor, z2: Tensor, sigma: Tensor) -> Tensor:
    """Turbulence (u, v, w) [B,3] m/s of the normalised filter states zu [B], z2 [B,2,2] ([env, (v, w),
    state]) with standard deviations sigma [B,3] m/s."""
    vw = z2[..., 0] + _SQRT3 * z2[..., 1]
    return sigma * torch.cat((zu[:, None], vw), -1)


def dryden_advance(zu: Tensor, z2: Tensor, coeffs: tuple[Tensor, ...], xi: Tensor) -> tuple[Tensor, Tensor]:
    """The filter states one period on: (zu [B], z2 [B,2,2]) driven by the unit normal draws xi [B,5]."""
    a_u, b_u, p11, p12, p21, p22, l11, l21, l22 = coeffs
    z1, z2_ = z2[..., 0], z2[..., 1]
    n1, n2 = xi[:, 1:3], xi[:, 3:5]
    zu = a_u * zu + b_u * xi[:, 0]
    z2 = torch.stack((p11 * z1 + p12 * z2_ + l11 * n1, p21 * z1 + p22 * z2_ + l21 * n1 + l22 * n2), -1)
    return zu, z2


class DrydenWind:
    """Batched mean wind + Dryden turbulence, a `WindModel` (`reset(env_ids)`, `step(dt) -> [B,3]`).

    mean_speed [B] m/s, azimuth [B] rad (direction the mean wind blows toward, from world x), gust_std [B]
    m/s (σ_u = σ_v); altitude m; min_airspeed m/s; seed seeds the model's own `torch.Generator`, so a rerun
    gives the same gusts; turbulence False: mean wind only. `step` returns the wind held over the coming
    period and then advances the filters (no host syncs; coefficients cached per dt).
    """

    def __init__(
        self,
        mean_speed: Tensor,
        azimuth: Tensor,
        gust_std: Tensor,
        *,
        altitude: float = 2.0,
        min_airspeed: float = 1.0,
        seed: int = 0,
        turbulence: bool = True,
        dt: float | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        device = torch.device(device) if device is not None else mean_speed.device
        dtype = dtype or mean_speed.dtype
        self.device, self.dtype, self.turbulence, self.seed = device, dtype, bool(turbulence), int(seed)
        f64 = {"device": device, "dtype": torch.float64}
        speed, psi, gust = (torch.as_tensor(x).to(**f64).reshape(-1) for x in (mean_speed, azimuth, gust_std))
        self.batch_size = B = speed.shape[0]
        if psi.shape[0] != B or gust.shape[0] != B:
            raise ValueError(f"mean_speed, azimuth and gust_std must all have shape ({B},)")
        L_u, L_v, L_w, _ = dryden_low_altitude(float(altitude))
        V = speed.clamp_min(float(min_airspeed))
        frame = mean_wind_frame(psi)  # float64
        self._frame = frame.to(dtype)
        self.mean = (speed[:, None] * frame[..., 0]).to(dtype)  # [B,3] m/s world
        self.airspeed = V.to(dtype)
        self.sigma = dryden_sigma(gust, float(altitude)).to(dtype)  # [B,3] m/s (u, v, w)
        self._T64 = dryden_time_constants(speed, float(altitude), float(min_airspeed))  # [B,3] s, float64
        self.time_constants = self._T64.to(dtype)
        self.length_scales = (L_u, L_v, L_w)
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(self.seed)
        self._cache: dict[float, tuple[Tensor, ...]] = {}
        if dt is not None:
            self._coeffs(check_dt(dt))
        self.reset()

    # ------------------------------------------------------------------ filters
    def _coeffs(self, dt: float) -> tuple[Tensor, ...]:
        """`dryden_coefficients` of this model's time constants at period dt, cached per dt."""
        hit = self._cache.get(dt)
        if hit is None:
            hit = self._cache[dt] = dryden_coefficients(self._T64, dt, self.dtype)
        return hit

    def reset(self, env_ids: Tensor | None = None) -> None:
        """Draw the filter states of the given envs (index tensor or bool mask; None: all) from the
        stationary distribution: z_u ~ N(0, 1), second-order states ~ N(0, I/4)."""
        g, B = self.generator, self.batch_size
        kw = {"generator": g, "device": self.device, "dtype": self.dtype}
        if env_ids is None:
            self._zu = torch.randn((B,), **kw)
            self._z2 = 0.5 * torch.randn((B, 2, 2), **kw)  # [env, (v, w), state]
            return
        ids = torch.as_tensor(env_ids, device=self.device)
        ids = ids.nonzero().reshape(-1) if ids.dtype == torch.bool else ids.long().reshape(-1)
        n = ids.numel()
        self._zu = self._zu.index_copy(0, ids, torch.randn((n,), **kw))
        self._z2 = self._z2.index_copy(0, ids, 0.5 * torch.randn((n, 2, 2), **kw))

    def gust(self) -> Tensor:
        """Current turbulence (u, v, w) [B,3] m/s in the mean-wind frame."""
        return dryden_output(self._zu, self._z2, self.sigma)

    def step(self, dt: float) -> Tensor:
        """Wind velocity [B,3] (m/s, world) for the coming period of length dt (s); advances the filters."""
        if not self.turbulence:
            return self.mean
        wind = self.mean + (self._frame @ self.gust()[:, :, None]).squeeze(-1)
        xi = torch.randn((self.batch_size, 5), generator=self.generator, device=self.device, dtype=self.dtype)
        self._zu, self._z2 = dryden_advance(self._zu, self._z2, self._coeffs(float(dt)), xi)
        return wind


@dataclass(eq=False)
class WindSample(ScenarioSample):
    """mean_speed [B] m/s, azimuth [B] rad (world, from x), gust_std [B] m/s (σ_u = σ_v), seed of the
    turbulence generator, config (altitude, min_airspeed, turbulence)."""

    mean_speed: Tensor
    azimuth: Tensor
    gust_std: Tensor
    seed: int
    config: WindConfig

    def wind_model(self, device=None, dtype=None, dt: float | None = None) -> DrydenWind:
        cfg = self.config
        return DrydenWind(self.mean_speed, self.azimuth, self.gust_std, altitude=cfg.altitude,
                          min_airspeed=cfg.min_airspeed, seed=self.seed, turbulence=cfg.turbulence, dt=dt,
                          device=device or self.mean_speed.device, dtype=dtype or self.mean_speed.dtype)

    def disturbances(self, nominal: QuadParams, dt: float) -> Disturbances:
        p = expand_params(nominal, self.batch)
        return Disturbances(wind=self.wind_model(p.device, p.dtype, check_dt(dt)))

    def describe(self) -> dict[str, Tensor]:
        _, _, _, ratio_w = dryden_low_altitude(self.config.altitude)
        c, s = torch.cos(self.azimuth), torch.sin(self.azimuth)
        mean = torch.stack((c, s, torch.zeros_like(c)), -1) * self.mean_speed[:, None]
        return {"wind_mean_speed": self.mean_speed, "wind_azimuth": self.azimuth, "wind_mean": mean,
                "gust_std": self.gust_std, "gust_std_w": self.gust_std * ratio_w,
                "airspeed": self.mean_speed.clamp_min(self.config.min_airspeed)}


class WindScenario(Scenario):
    """Mean wind U(config.mean_speed) m/s (when2fail: exactly I m/s), azimuth U(0, 2π), gust std
    U(config.gust_std) m/s, Dryden turbulence."""

    name = "wind"
    config_cls = WindConfig
    intensity_spec = IntensitySpec("mean wind speed = I m/s (gust std as in normal mode)")
    when2fail_default = (5.0, 1.0)

    def plot_panels(self, a, b, view) -> None:
        """Wind velocity (world) of the trial, and the mean rotor speed."""
        w = view.np(view.first.wind[:, view.trial])
        for i, c in enumerate("xyz"):
            a.plot(view.tc, w[:, i], lw=1.1, label=f"v_wind,{c}")
        a.plot(view.tc, np.linalg.norm(w, axis=-1), "k", lw=1.3, label="‖v_wind‖")
        view.finish(a, "t [s]", "[m/s]", "wind velocity (world)")
        view.rotor_mean(b)

    def _sample(self, batch, g, intensity, device, dtype) -> WindSample | AQBWindSample:
        cfg = self.config
        if intensity is None:
            speed = uniform(g, (batch,), *cfg.mean_speed)
        else:
            speed = torch.full((batch,), intensity, device=g.device, dtype=torch.float64)
        if cfg.variant == "aqb":
            return sample_aqb_wind(self.name, batch, intensity, g, speed, device, dtype)
        psi = uniform(g, (batch,), 0.0, 2.0 * math.pi)
        gust = uniform(g, (batch,), *cfg.gust_std)
        seed = int(torch.randint(0, 2**62, (1,), generator=g, device=g.device))
        cast = lambda x: x.to(device, dtype)
        return WindSample(self.name, batch, intensity, cast(speed), cast(psi), cast(gust), seed, cfg)
