"""Vehicle parameters: the `QuadParams` dataclass of batched tensors and its derived quantities (the preset
tables live in `diffquad.core.vehicles`).

Every field carries a leading batch dimension B so that each env can fly its own vehicle.
Units are SI; vectors are in body axes (x forward, y left, z up). Rotors are in X configuration: rotor 1
front-left (+x,+y), 2 front-right (+x,−y), 3 back-right (−x,−y), 4 back-left (−x,+y), each at distance
`arm_length` from the body origin and angle `beta` from the body x axis; yaw reaction signs (+, −, +, −).

Derived quantities (allocation matrix G and its inverse, rotor hub positions, hover rotor speeds, thrust limits)
are computed here and nowhere else.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

import torch
from torch import Tensor

from diffquad.core.constants import GRAVITY
from diffquad.core.vehicles import PRESETS

#: per-field trailing shape (after the batch dimension)
FIELD_SHAPES: dict[str, tuple[int, ...]] = {
    "mass": (),
    "inertia": (3, 3),
    "arm_length": (),
    "beta": (),
    "k_thrust": (),
    "k_torque": (),
    "tau_motor": (),
    "omega_min": (),
    "omega_max": (),
    "drag": (3,),
    "k_h": (),
    "rotor_drag": (3,),
    "k_flap": (),
    "drag_quad": (3,),
    "rotor_lift": (),
    "motor_eff": (4,),
    "com": (3,),
}

REQUIRED_FIELDS = ("mass", "inertia", "arm_length", "k_thrust", "k_torque", "tau_motor", "omega_max")

#: defaults of optional fields: drag terms absent from a vehicle are zero, rotors nominal, COM at the origin
DEFAULTS: dict[str, Any] = {
    "beta": math.pi / 4,
    "omega_min": 0.0,
    "drag": 0.0,
    "k_h": 0.0,
    "rotor_drag": 0.0,
    "k_flap": 0.0,
    "drag_quad": 0.0,
    "rotor_lift": 0.0,
    "motor_eff": 1.0,
    "com": 0.0,
}

#: yaw reaction torque sign of each rotor (+, −, +, −): rotors 1 and 3 spin clockwise seen from above
ROTOR_DIRECTIONS = (1.0, -1.0, 1.0, -1.0)
#: angle of each rotor arm from the body x axis in units of (β, π): rotor i sits at sign_β·β + k·π
_ARM_BETA_SIGN = (1.0, -1.0, 1.0, -1.0)
_ARM_PI_OFFSET = (0.0, 0.0, 1.0, 1.0)

# Fields that must be strictly positive / non-negative (checked at construction).
_POSITIVE = ("mass", "arm_length", "k_thrust", "tau_motor", "omega_max")
_NON_NEGATIVE = ("k_torque", "omega_min", "drag", "rotor_drag", "k_flap", "drag_quad", "motor_eff")


@dataclass(frozen=True, eq=False)
class QuadParams:
    """Batched physical parameters of B quadrotors (all tensors share device and dtype).

    Fields (shape after the batch dim B, unit):
      mass () kg · inertia (3,3) kg m² about the COM, body axes · arm_length () m · beta () rad ·
      k_thrust () N/(rad/s)² · k_torque () N m/(rad/s)² · tau_motor () s · omega_min, omega_max () rad/s ·
      drag (3,) kg/s, the paper's linear planar drag k_d,x/y/z · k_h () kg/m, the paper's body-level lift term ·
      rotor_drag (3,) kg/rad, RotorPy's (k_d, k_d, k_z) rotor drag at each hub · k_flap () kg m/rad, RotorPy's
      flapping moment · drag_quad (3,) kg/m, RotorPy's quadratic parasitic c_D · rotor_lift () kg/m, RotorPy's
      per-rotor translational lift k_h · motor_eff (4,) thrust effectiveness k_eff,i · com (3,) m, COM offset
      from the body-frame origin (zero without payload).
    """

    mass: Tensor
    inertia: Tensor
    arm_length: Tensor
    beta: Tensor
    k_thrust: Tensor
    k_torque: Tensor
    tau_motor: Tensor
    omega_min: Tensor
    omega_max: Tensor
    drag: Tensor
    k_h: Tensor
    rotor_drag: Tensor
    k_flap: Tensor
    drag_quad: Tensor
    rotor_lift: Tensor
    motor_eff: Tensor
    com: Tensor

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_dict(
        cls,
        values: Mapping[str, Any],
        batch: int | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> "QuadParams":
        """Build from a mapping of field → Python number, nested list, numpy array or tensor.

        Each value may be shared (trailing shape only, e.g. a float for `mass`, a 3-vector or 3×3 matrix for
        `inertia`) or per env (leading dim B). `inertia` also accepts a diagonal (3,) or (B,3). Missing
        optional fields take `DEFAULTS`. A tensor that requires grad keeps its graph. float32 unless `dtype`
        says otherwise (a floating tensor input does not change the dtype: it is cast). Raises `ValueError`
        naming the field for unknown or missing fields, wrong shapes, non-finite or out-of-range values.
        """
        unknown = set(values) - set(FIELD_SHAPES)
        if unknown:
            raise ValueError(f"unknown QuadParams field(s) {sorted(unknown)}; allowed: {sorted(FIELD_SHAPES)}")
        missing = [f for f in REQUIRED_FIELDS if f not in values]
        if missing:
            raise ValueError(f"missing required QuadParams field(s) {missing}")
        dtype = dtype or torch.float32
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating type, got {dtype}")
        device = torch.device(device) if device is not None else None
        tensors: dict[str, Tensor] = {}
        for name, tail in FIELD_SHAPES.items():
            raw = values.get(name, DEFAULTS.get(name))
            t = _as_tensor(name, raw, device, dtype)
            if name == "inertia" and t.shape[-1:] == (3,) and t.shape[-2:] != (3, 3):
                t = torch.diag_embed(t)  # diagonal given
            elif len(tail) == 1 and t.dim() == 0:
                t = t.expand(tail)  # one number for every component of a vector field
            tensors[name] = t
        if batch is None:
            batch = 1
            for name, t in tensors.items():
                extra = t.dim() - len(FIELD_SHAPES[name])
                if extra == 1:
                    batch = max(batch, t.shape[0])
        if batch < 1:
            raise ValueError(f"batch must be ≥ 1, got {batch}")
        out = {}
        for name, t in tensors.items():
            tail = FIELD_SHAPES[name]
            if t.dim() == len(tail) and tuple(t.shape) == tail:
                t = t.expand(batch, *tail)
            elif t.dim() == len(tail) + 1 and tuple(t.shape[1:]) == tail and t.shape[0] in (1, batch):
                t = t.expand(batch, *tail)
            else:
                raise ValueError(
                    f"QuadParams field {name!r} has shape {tuple(t.shape)}; expected {tail} (shared) or "
                    f"({batch}, {', '.join(map(str, tail))}) (per env)".replace(", )", ")")
                )
            out[name] = t
        params = cls(**out)
        params.validate()
        return params

    def validate(self) -> "QuadParams":
        """Check shapes, finiteness and physical ranges; raise `ValueError` naming the field. Returns self.

        This syncs with the device (it reads values): call it at API boundaries, never inside a step loop.
        """
        B = self.mass.shape[0] if self.mass.dim() >= 1 else -1
        dev, dt = self.mass.device, self.mass.dtype
        for f in fields(self):
            t = getattr(self, f.name)
            if not isinstance(t, Tensor):
                raise ValueError(f"QuadParams field {f.name!r} must be a tensor, got {type(t).__name__}")
            want = (B, *FIELD_SHAPES[f.name])
            if tuple(t.shape) != want:
                raise ValueError(f"QuadParams field {f.name!r} has shape {tuple(t.shape)}; expected {want}")
            if t.device != dev or t.dtype != dt:
                raise ValueError(f"QuadParams field {f.name!r} is {t.dtype} on {t.device}; expected {dt} on {dev}")
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"QuadParams field {f.name!r} has non-finite values: {_preview(t)}")
        for name in _POSITIVE:
            t = getattr(self, name)
            if not bool((t > 0).all()):
                raise ValueError(f"QuadParams field {name!r} must be > 0, got {_preview(t)}")
        for name in _NON_NEGATIVE:
            t = getattr(self, name)
            if not bool((t >= 0).all()):
                raise ValueError(f"QuadParams field {name!r} must be ≥ 0, got {_preview(t)}")
        if not bool((self.omega_min < self.omega_max).all()):
            raise ValueError(
                f"QuadParams field 'omega_min' must be < omega_max, got {_preview(self.omega_min)} vs "
                f"{_preview(self.omega_max)}"
            )
        J = self.inertia.detach()
        if not bool(torch.allclose(J, J.transpose(-1, -2), rtol=1e-5, atol=1e-12)):
            raise ValueError("QuadParams field 'inertia' must be symmetric")
        if not bool((torch.linalg.eigvalsh(J.double()) > 0).all()):
            raise ValueError(f"QuadParams field 'inertia' must be positive definite, got {_preview(J)}")
        return self

    # ------------------------------------------------------------------ presets
    @classmethod
    def large_quad(cls, batch: int = 1, device=None, dtype=None) -> "QuadParams":
        """The paper's 'large quadrotor' (Table I; from Zhang et al., T-RO 2025, 'A learning-based quadcopter
        controller with extreme adaptation'). Rotor drag and flapping are 0 on purpose: the identified planar
        drag already holds the vehicle's total linear drag, and RotorPy's rotor drag on top would count it twice
        (the terms stay available and tested)."""
        return cls.from_dict(PRESETS["large_quad"], batch=batch, device=device, dtype=dtype)

    @classmethod
    def crazyflie(cls, batch: int = 1, device=None, dtype=None) -> "QuadParams":
        """Bitcraze Crazyflie 2.x as parameterised by RotorPy 3.0.0 (`rotorpy/vehicles/crazyflie_params.py`;
        rotor terms after Förster 2015, 'System Identification of the Crazyflie 2.0 Nano Quadrocopter')."""
        return cls.from_dict(PRESETS["crazyflie"], batch=batch, device=device, dtype=dtype)

    @classmethod
    def hummingbird(cls, batch: int = 1, device=None, dtype=None) -> "QuadParams":
        """AscTec Hummingbird as parameterised by RotorPy 3.0.0 (`rotorpy/vehicles/hummingbird_params.py`)."""
        return cls.from_dict(PRESETS["hummingbird"], batch=batch, device=device, dtype=dtype)

    @classmethod
    def preset(cls, name: str, batch: int = 1, device=None, dtype=None) -> "QuadParams":
        """A preset by name (see `PRESETS`)."""
        if name not in PRESETS:
            raise ValueError(f"unknown vehicle {name!r}; allowed: {sorted(PRESETS)}")
        return cls.from_dict(PRESETS[name], batch=batch, device=device, dtype=dtype)

    # ------------------------------------------------------------------ tensor plumbing
    @property
    def batch_size(self) -> int:
        return self.mass.shape[0]

    @property
    def device(self) -> torch.device:
        return self.mass.device

    @property
    def dtype(self) -> torch.dtype:
        return self.mass.dtype

    def as_dict(self) -> dict[str, Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def replace(self, **changes: Tensor) -> "QuadParams":
        """A copy with some fields replaced (tensors of the same shape; no validation, no host sync)."""
        return dataclasses.replace(self, **changes)

    def map(self, fn) -> "QuadParams":
        return QuadParams(**{k: fn(v) for k, v in self.as_dict().items()})

    def expand(self, batch: int) -> "QuadParams":
        """Broadcast a batch-1 parameter set to `batch` envs (a view; values shared)."""
        if self.batch_size == batch:
            return self
        if self.batch_size != 1:
            raise ValueError(f"can only expand a batch of 1, this one has {self.batch_size}")
        return self.map(lambda t: t.expand(batch, *t.shape[1:]))

    def to(self, device=None, dtype=None) -> "QuadParams":
        return self.map(lambda t: t.to(device=device, dtype=dtype))

    def __getitem__(self, env_ids) -> "QuadParams":
        """Subset of envs (index tensor, bool mask, slice or list)."""
        def take(t: Tensor) -> Tensor:
            return t[env_ids] if not isinstance(env_ids, int) else t[env_ids : env_ids + 1]
        return self.map(take)

    @staticmethod
    def cat(items: "list[QuadParams]") -> "QuadParams":
        """Concatenate along the batch dimension."""
        names = [f.name for f in fields(QuadParams)]
        return QuadParams(**{n: torch.cat([getattr(p, n) for p in items], 0) for n in names})

    def repeat(self, n: int) -> "QuadParams":
        """Tile the batch n times: env j of copy k is env j of the original (index k·B + j)."""
        return self.map(lambda t: t.repeat(n, *([1] * (t.dim() - 1))))

    # ------------------------------------------------------------------ derived quantities
    def rotor_positions(self) -> Tensor:
        """Rotor hub positions [B,4,3] in body axes, relative to the body-frame origin (hubs in the z = 0 plane)."""
        return rotor_positions(self.arm_length, self.beta)

    def allocation_matrix(self) -> Tensor:
        """The paper's G [B,4,4] (eq. 6) mapping rotor thrusts u to (T, τx, τy, τz), with moment arms taken
        about the COM (a payload shifts them, §II-D)."""
        return allocation_matrix(self.rotor_positions() - self.com[:, None, :], self.k_torque / self.k_thrust)

    def allocation_matrix_inv(self) -> Tensor:
        """G⁻¹ [B,4,4]."""
        return torch.linalg.inv(self.allocation_matrix())

    def hover_thrusts(self) -> Tensor:
        """Rotor thrusts u [B,4] (N) that hold the vehicle still: G u = (m g, 0, 0, 0)."""
        wrench = torch.zeros(self.batch_size, 4, device=self.device, dtype=self.dtype)
        wrench = wrench + torch.nn.functional.pad((self.mass * GRAVITY)[:, None], (0, 3))
        return torch.linalg.solve(self.allocation_matrix(), wrench)

    def hover_rotor_speeds(self) -> Tensor:
        """Rotor speeds ω [B,4] (rad/s) at hover, accounting for motor effectiveness and COM offset."""
        u = self.hover_thrusts()
        return torch.sqrt(u.clamp_min(0) / (self.motor_eff * self.k_thrust[:, None]))

    def hover_omega(self) -> Tensor:
        """Nominal hover rotor speed [B] of a symmetric vehicle: sqrt(m g / (4 k_t))."""
        return torch.sqrt(self.mass * GRAVITY / (4 * self.k_thrust))

    def rotor_thrust_coefficients(self) -> Tensor:
        """Effective thrust coefficient of each rotor [B,4] (N/(rad/s)²): k_t · k_eff,i."""
        return self.k_thrust[:, None] * self.motor_eff

    def rotor_thrust_limits(self) -> tuple[Tensor, Tensor]:
        """Thrust range of each rotor, (u_min, u_max) [B,4] (N): k_t k_eff,i ω_min², k_t k_eff,i ω_max²."""
        kt = self.rotor_thrust_coefficients()
        return kt * self.omega_min[:, None] ** 2, kt * self.omega_max[:, None] ** 2

    def max_rotor_thrust(self) -> Tensor:
        """Max thrust of each rotor [B,4] (N): k_eff k_t ω_max²."""
        return self.rotor_thrust_limits()[1]

    def max_thrust(self) -> Tensor:
        """Max collective thrust [B] (N)."""
        return self.max_rotor_thrust().sum(-1)


def rotor_positions(arm_length: Tensor, beta: Tensor) -> Tensor:
    """Hub positions [B,4,3] for X configuration: rotor i at angle ±β (+π for the back pair) from body x."""
    sb = torch.tensor(_ARM_BETA_SIGN, dtype=beta.dtype, device=beta.device)
    po = torch.tensor(_ARM_PI_OFFSET, dtype=beta.dtype, device=beta.device) * math.pi
    ang = beta[:, None] * sb + po  # [B,4]
    l = arm_length[:, None]
    return torch.stack((l * torch.cos(ang), l * torch.sin(ang), torch.zeros_like(ang)), -1)


def allocation_matrix(hub_rel_com: Tensor, ktau_over_kt: Tensor) -> Tensor:
    """G [B,4,4] from hub positions relative to the COM [B,4,3]: τ = Σ r_i × (0, 0, u_i) + yaw reaction.

    Rows: T = Σ u_i; τx = Σ r_y,i u_i; τy = −Σ r_x,i u_i; τz = Σ s_i (k_τ/k_t) u_i with s = (+, −, +, −).
    For a centred COM this is exactly the paper's eq. (6).
    """
    s = torch.tensor(ROTOR_DIRECTIONS, dtype=hub_rel_com.dtype, device=hub_rel_com.device)
    ones = torch.ones_like(hub_rel_com[..., 0])
    return torch.stack(
        (ones, hub_rel_com[..., 1], -hub_rel_com[..., 0], ktau_over_kt[:, None] * s), -2
    )


def attach_point_mass(params: QuadParams, mass: Tensor, offset: Tensor) -> QuadParams:
    """The vehicle with a point mass `mass` [B] (kg) rigidly attached at `offset` [B,3] (m, body axes, from
    the body-frame origin): total mass, COM (mass-weighted mean) and inertia about the new COM (parallel-axis
    theorem: J' = J + m_v (‖d_v‖² I − d_v d_vᵀ) + m_p (‖d_p‖² I − d_p d_pᵀ), d = position − new COM).
    A zero mass returns identical values. Differentiable; no host sync."""
    m_v = params.mass
    m_tot = m_v + mass
    com_new = (m_v[:, None] * params.com + mass[:, None] * offset) / m_tot[:, None]
    eye = torch.eye(3, dtype=params.dtype, device=params.device)

    def steiner(m: Tensor, d: Tensor) -> Tensor:
        return m[:, None, None] * ((d * d).sum(-1)[:, None, None] * eye - d[:, :, None] * d[:, None, :])

    J = params.inertia + steiner(m_v, params.com - com_new) + steiner(mass, offset - com_new)
    return params.replace(mass=m_tot, com=com_new, inertia=J)


def _as_tensor(name: str, raw: Any, device, dtype) -> Tensor:
    if raw is None:
        raise ValueError(f"QuadParams field {name!r} is None")
    try:
        if isinstance(raw, Tensor):
            t = raw.to(device=device if device is not None else raw.device, dtype=dtype)
        else:
            t = torch.as_tensor(raw, dtype=dtype, device=device)
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"QuadParams field {name!r}: cannot convert {raw!r} to a tensor ({e})") from None
    return t


def _preview(t: Tensor) -> str:
    flat = t.detach().reshape(-1)
    bad = flat[~torch.isfinite(flat)] if not bool(torch.isfinite(flat).all()) else flat
    vals = bad[:4].tolist()
    return f"{vals}{' …' if bad.numel() > 4 else ''}"
