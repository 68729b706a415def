"""Domain randomisation for the RL task: a scaled vehicle family and the disturbances drawn on reset.

Every range lives here once (vehicle family) or in the scenario configs it reuses (`diffquad.scenarios`:
payload, rotor effectiveness, external force and torque are drawn by those scenario classes, with their own
ranges or overrides given here). All draws come from one `torch.Generator`, are float64 and batched over the
envs, and make no host sync, so they can run inside the step loop for the envs that finish.

Vehicle family (size scale s = (m / m_base)^(1/3), the "scaled uncertainty" laws of
`diffquad.scenarios.uncertainty`: arm ∝ s, inertia ∝ s⁵, linear drag ∝ s², κ = k_τ/k_t ∝ s^kappa_exponent),
with the thrust coefficient fixed by a sampled thrust-to-weight ratio instead of the exp(4.73 c) law (that law
gives T/W < 1 for small c, i.e. vehicles that cannot fly):
    m ~ logU(mass) kg,  arm = l_base s (1 + U(±arm_noise)),  J_ii = J_base,ii s⁵ (1 + U(±inertia_noise)),
    ω_max = ω_base s^omega_max_exponent (1 + U(±omega_max_noise)),  T/W ~ U(thrust_to_weight),
    k_t = T/W · m g / (4 ω_max²),  κ = κ_base s^kappa_exponent (1 + U(±kappa_noise)),  τ_m ~ logU(tau_motor),
    planar drag k_d = m · U(drag_per_mass) (per axis), rotor drag k_d,rotor = m · U(rotor_drag_rate) / (4 ω_hover),
    k_z,rotor = 1.5 k_d,rotor (RotorPy's Hummingbird ratio ≈ 2, Crazyflie ≈ 0.74).
With the defaults (base `large_quad`, 0.75 kg) this spans ≈ 0.025–1.2 kg, arms ≈ 0.05–0.2 m, ω_max ≈ 850–2900
rad/s; the paper's 0.83 kg vehicle with τ_m 0.005 s is inside. The Crazyflie (0.03 kg, arm 0.043 m, 2500 rad/s,
T/W 1.95, τ_m 0.072 s) has the family's mass but lies off its laws (arm 0.75 and inertia_xy 0.65 of the scaled
base, T/W below 2); `VehicleFamily(arm_noise=0.3, inertia_noise=0.4, thrust_to_weight=(1.8, 5))` takes it in
(trained and measured: it tracked worse, docs/xadap.md). `VehicleFamily.violations` lists what of a vehicle
lies outside; tests/test_envs.py checks the presets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import torch
from torch import Tensor

from diffquad.core.constants import GRAVITY, PAPER_MOTOR_NOISE
from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.core.vehicles import PRESETS
from diffquad.scenarios import make_scenario
from diffquad.scenarios.base import uniform
from diffquad.scenarios.wind import (
    dryden_advance,
    dryden_coefficients,
    dryden_output,
    dryden_sigma,
    dryden_time_constants,
    mean_wind_frame,
)

_F64 = torch.float64
Range = tuple[float, float]


def _log_uniform(g: torch.Generator, shape: tuple[int, ...], r: Range) -> Tensor:
    return torch.exp(uniform(g, shape, math.log(r[0]), math.log(r[1])))


def _noise(g: torch.Generator, shape: tuple[int, ...], half_width: float) -> Tensor:
    return 1.0 + uniform(g, shape, -half_width, half_width)


@lru_cache(maxsize=None)
def base_values(name: str) -> dict[str, float | tuple[float, ...]]:
    """Scalars of preset `name` the family scales from (read once: no host sync in the step loop)."""
    p = QuadParams.preset(name, dtype=_F64)
    return {"mass": float(p.mass), "arm_length": float(p.arm_length), "beta": float(p.beta),
            "inertia": tuple(p.inertia[0].diagonal().tolist()), "omega_max": float(p.omega_max),
            "kappa": float(p.k_torque / p.k_thrust)}


def _check_range(name: str, r: Range, positive: bool = False) -> None:
    lo, hi = r
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi and (lo > 0 if positive else lo >= 0)):
        raise ValueError(f"{name} must be a (low, high) pair with {'0 <' if positive else '0 ≤'} low ≤ high, got {r!r}")


@dataclass(frozen=True)
class VehicleFamily:
    """Ranges of the scaled vehicle family (see the module docstring; units SI, noises are half-widths)."""

    base: str = "large_quad"
    mass: Range = (0.025, 1.2)
    arm_noise: float = 0.1
    inertia_noise: float = 0.2
    omega_max_exponent: float = -0.85
    omega_max_noise: float = 0.2
    thrust_to_weight: Range = (2.0, 5.0)
    kappa_exponent: float = -0.8
    kappa_noise: float = 0.3
    tau_motor: Range = (0.005, 0.08)
    drag_per_mass: Range = (0.0, 1.2)
    rotor_drag_rate: Range = (0.0, 0.6)

    def __post_init__(self) -> None:
        if self.base not in PRESETS:
            raise ValueError(f"unknown base vehicle {self.base!r}; allowed: {sorted(PRESETS)}")
        for name in ("mass", "thrust_to_weight", "tau_motor"):
            _check_range(f"VehicleFamily.{name}", getattr(self, name), positive=True)
        for name in ("drag_per_mass", "rotor_drag_rate"):
            _check_range(f"VehicleFamily.{name}", getattr(self, name))
        if self.thrust_to_weight[0] <= 1.0:
            raise ValueError(f"VehicleFamily.thrust_to_weight must stay above 1, got {self.thrust_to_weight!r}")
        for name in ("arm_noise", "inertia_noise", "omega_max_noise", "kappa_noise"):
            v = getattr(self, name)
            if not 0 <= v < 1:
                raise ValueError(f"VehicleFamily.{name} must be in [0, 1), got {v!r}")

    def scaled_laws(self, m: Tensor) -> dict[str, Tensor]:
        """The noise-free law values at masses m [B] (kg, float64): arm [B] m, inertia diagonal [B,3] kg m²,
        omega_max [B] rad/s, kappa = k_τ/k_t [B] m — what `sample` multiplies by (1 ± noise)."""
        base = base_values(self.base)
        s = (m / base["mass"]) ** (1.0 / 3.0)
        J_base = torch.tensor(base["inertia"], dtype=_F64, device=m.device)
        return {"arm": base["arm_length"] * s, "inertia": J_base * (s**5)[:, None],
                "omega_max": base["omega_max"] * s**self.omega_max_exponent,
                "kappa": base["kappa"] * s**self.kappa_exponent}

    def violations(self, vehicle: QuadParams) -> list[str]:
        """Which quantities of each vehicle of `vehicle` lie outside this family (one line each, empty: the
        vehicle could have been drawn). Compares the same scaled laws `sample` draws from."""
        p = vehicle.to(dtype=_F64)
        m = p.mass
        law = self.scaled_laws(m)
        checks = [  # (name, value [B,...], low, high)
            ("mass (kg)", m, *self.mass),
            ("arm / scaled base arm", p.arm_length / law["arm"], 1 - self.arm_noise, 1 + self.arm_noise),
            ("inertia / scaled base inertia", p.inertia.diagonal(dim1=-2, dim2=-1) / law["inertia"],
             1 - self.inertia_noise, 1 + self.inertia_noise),
            ("omega_max / scaled base omega_max", p.omega_max / law["omega_max"],
             1 - self.omega_max_noise, 1 + self.omega_max_noise),
            ("thrust-to-weight", p.max_thrust() / (m * GRAVITY), *self.thrust_to_weight),
            ("kappa / scaled base kappa", p.k_torque / p.k_thrust / law["kappa"],
             1 - self.kappa_noise, 1 + self.kappa_noise),
            ("tau_motor (s)", p.tau_motor, *self.tau_motor),
            ("planar drag / mass (1/s)", p.drag / m[:, None], *self.drag_per_mass),
            ("rotor drag rate 4 k_d w_hover / m (1/s)", 4.0 * p.rotor_drag[:, 0] * p.hover_omega() / m,
             *self.rotor_drag_rate),
        ]
        out = []
        tol = 1e-9
        for name, v, lo, hi in checks:
            bad = (v < lo - tol) | (v > hi + tol)
            if bool(bad.any()):
                vals = [round(x, 4) for x in v[bad].reshape(-1).tolist()]
                out.append(f"{name} {vals} outside [{lo:g}, {hi:g}]")
        return out

    def sample(self, n: int, g: torch.Generator, device, dtype) -> QuadParams:
        """`n` vehicles (no validation, no host sync; valid by construction)."""
        base = base_values(self.base)
        m = _log_uniform(g, (n,), self.mass)
        law = self.scaled_laws(m)
        arm = law["arm"] * _noise(g, (n,), self.arm_noise)
        J = torch.diag_embed(law["inertia"] * _noise(g, (n, 3), self.inertia_noise))
        w_max = law["omega_max"] * _noise(g, (n,), self.omega_max_noise)
        tw = uniform(g, (n,), *self.thrust_to_weight)
        k_t = tw * m * GRAVITY / (4.0 * w_max**2)
        kappa = law["kappa"] * _noise(g, (n,), self.kappa_noise)
        tau = _log_uniform(g, (n,), self.tau_motor)
        drag = m[:, None] * uniform(g, (n, 3), *self.drag_per_mass)
        w_hover = torch.sqrt(m * GRAVITY / (4.0 * k_t))
        kd_rotor = m * uniform(g, (n,), *self.rotor_drag_rate) / (4.0 * w_hover)
        rotor_drag = torch.stack((kd_rotor, kd_rotor, 1.5 * kd_rotor), -1)
        zeros = torch.zeros(n, dtype=_F64, device=g.device)
        fields = {
            "mass": m, "inertia": J, "arm_length": arm, "beta": torch.full((n,), base["beta"], dtype=_F64, device=g.device), "k_thrust": k_t,
            "k_torque": kappa * k_t, "tau_motor": tau, "omega_min": zeros, "omega_max": w_max, "drag": drag,
            "k_h": zeros, "rotor_drag": rotor_drag, "k_flap": zeros, "drag_quad": torch.zeros(n, 3, dtype=_F64,
                                                                                               device=g.device),
            "rotor_lift": zeros, "motor_eff": torch.ones(n, 4, dtype=_F64, device=g.device),
            "com": torch.zeros(n, 3, dtype=_F64, device=g.device),
        }
        return QuadParams(**{k: v.to(device=device, dtype=dtype) for k, v in fields.items()})


class EpisodeWind:
    """`WindModel` for training: a horizontal mean wind per env, with Dryden gusts on request, re-drawn
    whenever the env is reset.

    A share `prob` of the envs gets wind of a speed drawn from `mean_speed` (m/s; the `wind` scenario's
    normal-mode range unless given) blowing toward a uniform azimuth; the others get none. With `gusts` the
    windy envs also get the wind scenario's Dryden turbulence (`diffquad.scenarios.wind`: gust std drawn from
    its `gust_std` range, its altitude and minimum airspeed; the filters' time constants follow each episode's
    mean speed, states start stationary) at the control period `dt`, driven by `gust_generator`. `step(dt)`
    returns the wind [B,3] (m/s, world) of the coming period; `velocity` [B,3] is the mean wind (what the
    privileged vector carries: the gusts cannot be known ahead). `reset(env_ids)` re-draws the given envs (an
    index tensor: only those rows are drawn; a bool mask: every row is drawn and merged with `torch.where`, no
    host sync; None: all). Without gusts no draw is made per step and the draws on reset are the same as before
    gusts existed."""

    def __init__(self, batch: int, prob: float, generator: torch.Generator, device, dtype,
                 mean_speed: Range | None = None, gusts: bool = False, dt: float | None = None,
                 gust_generator: torch.Generator | None = None) -> None:
        self.batch_size, self.prob, self.generator = int(batch), float(prob), generator
        wind_cfg = make_scenario("wind").config
        self.mean_speed = tuple(wind_cfg.mean_speed) if mean_speed is None else mean_speed
        _check_range("EpisodeWind.mean_speed", self.mean_speed)
        if not 0 <= self.prob <= 1:
            raise ValueError(f"EpisodeWind.prob must be in [0, 1], got {prob!r}")
        self.gusts = bool(gusts)
        if self.gusts and not (isinstance(dt, (int, float)) and 0 < dt < math.inf):
            raise ValueError(f"EpisodeWind with gusts needs the control period dt > 0 (s), got {dt!r}")
        self.dt = None if dt is None else float(dt)
        self.gust_std, self.altitude, self.min_airspeed = tuple(wind_cfg.gust_std), wind_cfg.altitude, \
            wind_cfg.min_airspeed
        self.device, self.dtype = torch.device(device), dtype
        self.gust_generator = gust_generator if gust_generator is not None else generator
        self.velocity = torch.zeros(self.batch_size, 3, device=self.device, dtype=dtype)
        self.reset(None)

    def _draw(self, n: int) -> dict[str, Tensor]:
        """Fresh draws for n envs: mean wind [n,3], and with gusts the Dryden parts (frame [n,3,3], sigma
        [n,3], coefficients, stationary states)."""
        g = self.generator
        speed = uniform(g, (n,), *self.mean_speed)
        speed = speed * (torch.rand((n,), generator=g, device=g.device, dtype=_F64) < self.prob)
        psi = uniform(g, (n,), 0.0, 2.0 * math.pi)
        frame = mean_wind_frame(psi)
        out = {"velocity": (speed[:, None] * frame[..., 0]).to(self.device, self.dtype)}
        if not self.gusts:
            return out
        gust = uniform(g, (n,), *self.gust_std) * (speed > 0)  # no mean wind, no gusts
        T = dryden_time_constants(speed, self.altitude, self.min_airspeed).to(self.device)
        coeffs = dryden_coefficients(T, self.dt, self.dtype)
        gg = self.gust_generator
        kw = {"generator": gg, "device": gg.device}
        out.update(frame=frame.to(self.device, self.dtype),
                   sigma=dryden_sigma(gust, self.altitude).to(self.device, self.dtype),
                   zu=torch.randn((n,), **kw).to(self.device, self.dtype),
                   z2=(0.5 * torch.randn((n, 2, 2), **kw)).to(self.device, self.dtype),
                   **{f"c{i}": v for i, v in enumerate(coeffs)})
        return out

    def reset(self, env_ids: Tensor | None = None) -> None:
        if env_ids is None:
            for k, v in self._draw(self.batch_size).items():
                setattr(self, "_" + k if k != "velocity" else k, v)
            return
        ids = torch.as_tensor(env_ids, device=self.device)
        if ids.dtype == torch.bool:
            new = self._draw(self.batch_size)
            put = lambda old, v: torch.where(ids.reshape(-1, *([1] * (v.dim() - 1))), v, old)
        else:
            ids = ids.long().reshape(-1)
            new = self._draw(ids.numel())
            put = lambda old, v: old.index_copy(0, ids, v)
        for k, v in new.items():
            name = "_" + k if k != "velocity" else k
            setattr(self, name, put(getattr(self, name), v))

    def step(self, dt: float) -> Tensor:
        if not self.gusts:
            return self.velocity
        if abs(float(dt) - self.dt) > 1e-12:
            raise ValueError(f"EpisodeWind was built for dt = {self.dt} s, stepped with {dt!r}")
        wind = self.velocity + (self._frame @ dryden_output(self._zu, self._z2, self._sigma)[:, :, None]).squeeze(-1)
        xi = torch.randn((self.batch_size, 5), generator=self.gust_generator, device=self.gust_generator.device)
        coeffs = tuple(getattr(self, f"_c{i}") for i in range(9))
        self._zu, self._z2 = dryden_advance(self._zu, self._z2, coeffs, xi.to(self.device, self.dtype))
        return wind


@dataclass(frozen=True)
class DisturbanceMix:
    """Which disturbances an episode gets, each drawn by its scenario class (`diffquad.scenarios`).

    payload_prob: share of envs carrying the payload scenario's point mass, attached for the whole episode
    (its mass ratio and offset ranges); rotoreff_delta: the rotor-effectiveness scenario's δ for every env;
    force_prob / torque_prob: share of envs with a constant external force / torque for the whole episode,
    magnitude drawn by the force / torque scenario with `force_per_weight` (N per N of weight) and
    `torque_per_weight_arm` (N m per N m of m·g·arm) as its magnitude range; latency_steps: inclusive integer
    range of actuation delay (control periods); wind_prob: share of envs with a horizontal mean wind
    (`EpisodeWind`, the wind scenario's mean-speed range, re-drawn per episode; installed by the task);
    wind_gusts: whether that wind carries the wind scenario's Dryden gusts; motor_noise_std: rad/s
    per period (50 and clipped to the motor range as in the paper's code); motor_noise_gain: range of a per-env
    multiplier of it, drawn uniformly per episode by the task (0.5–1.6: 25–80 rad/s, so that the policy meets
    the paper's 50 rad/s on vehicles whose hover speed is low or whose motors are slow with margin to spare;
    (1, 1): every env at motor_noise_std, and nothing drawn).
    """

    payload_prob: float = 0.3
    wind_prob: float = 0.0
    wind_gusts: bool = False
    rotoreff_delta: float = 0.3
    force_prob: float = 0.3
    force_per_weight: Range = (0.0, 0.15)
    torque_prob: float = 0.3
    torque_per_weight_arm: Range = (0.0, 0.05)
    latency_steps: tuple[int, int] = (0, 2)
    motor_noise_std: float = PAPER_MOTOR_NOISE
    motor_noise_clip: bool = True
    motor_noise_gain: Range = (0.5, 1.6)
    payload_overrides: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("payload_prob", "wind_prob", "force_prob", "torque_prob"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ValueError(f"DisturbanceMix.{name} must be in [0, 1], got {v!r}")
        lo, hi = self.latency_steps
        if not (isinstance(lo, int) and isinstance(hi, int) and 0 <= lo <= hi):
            raise ValueError(f"DisturbanceMix.latency_steps must be integers 0 ≤ low ≤ high, got {self.latency_steps!r}")
        if not (0 <= self.motor_noise_std < math.inf):
            raise ValueError(f"DisturbanceMix.motor_noise_std must be finite and ≥ 0, got {self.motor_noise_std!r}")
        lo, hi = self.motor_noise_gain
        if not (0 <= lo <= hi < math.inf):
            raise ValueError(f"DisturbanceMix.motor_noise_gain must be a range 0 ≤ low ≤ high, got {self.motor_noise_gain!r}")
        # building the scenarios validates their overrides once
        self.scenarios()

    def scenarios(self) -> dict:
        return {
            "payload": make_scenario("payload", **self.payload_overrides),
            "rotoreff": make_scenario("rotoreff", delta=self.rotoreff_delta),
            "force": make_scenario("force", magnitude=self.force_per_weight),
            "torque": make_scenario("torque", magnitude=self.torque_per_weight_arm),
        }

    def sample(self, vehicles: QuadParams, g: torch.Generator, dt: float) -> tuple[QuadParams, Disturbances]:
        """The true vehicles with rotor effectiveness applied, and their `Disturbances` (no host sync)."""
        n, dev, dtype = vehicles.batch_size, vehicles.device, vehicles.dtype
        sc = self.scenarios()
        kw = {"device": dev, "dtype": dtype}
        true = sc["rotoreff"].sample(n, g, **kw).true_params(vehicles)
        pay = sc["payload"].sample(n, g, **kw).disturbances(true, dt)
        on = lambda p: (torch.rand((n,), generator=g, device=g.device, dtype=_F64) < p).to(dev, dtype)
        weight = true.mass * GRAVITY
        force = sc["force"].sample(n, g, **kw).disturbances(true, dt).force * (weight * on(self.force_prob))[:, None]
        torque = sc["torque"].sample(n, g, **kw).disturbances(true, dt).torque
        torque = torque * (weight * true.arm_length * on(self.torque_prob))[:, None]
        lo, hi = self.latency_steps
        latency = torch.randint(lo, hi + 1, (n,), generator=g, device=g.device).to(dev)
        d = Disturbances(
            force=force, torque=torque, payload_mass=pay.payload_mass * on(self.payload_prob),
            payload_offset=pay.payload_offset, latency_steps=latency, motor_noise_std=float(self.motor_noise_std),
            motor_noise_clip=bool(self.motor_noise_clip),
        )
        return true, d


__all__ = ["DisturbanceMix", "EpisodeWind", "VehicleFamily"]
