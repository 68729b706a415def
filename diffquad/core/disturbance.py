"""What `QuadSim` applies at run time: the per-env disturbance inputs and their on/off schedules.

Scenario classes (`diffquad.scenarios`) sample these; the simulator only consumes them, so no scenario is
coded twice (docs/architecture.md). Frames: force in world axes at the COM (N), torque in body axes (N m), wind
velocity in world axes (m/s), payload offset in body axes from the body-frame origin (m).

Time-varying inputs: `KnotProfile` is a vector [B,3] linearly interpolated between knots [B,G,3] spaced
`knot_dt` s apart (held at the last knot after the grid ends). As `Disturbances.force_profile` /
`torque_profile` it is added to the constant force / torque (unswitched); `ProfileWind` turns one into a
`WindModel`. Each is differentiable in its knots (the adversarial search of `diffquad.optim.adversary`
moves them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from diffquad.core.batch import Batched


def schedule_active(switch_times: Tensor, t: Tensor) -> Tensor:
    """On/off state [B] of schedules that start off and toggle at each of `switch_times` [B,K] (s, +inf =
    unused slot), evaluated at per-env time t [B]."""
    n = (switch_times <= t[:, None]).sum(-1)
    return (n % 2) == 1


class WindModel(Protocol):
    """A batched wind field. `step(dt)` advances it by one control period and returns the wind velocity
    [B,3] (m/s, world) held over that period; `reset(env_ids)` restarts the given envs (None: all);
    `batch_size` is B."""

    batch_size: int

    def reset(self, env_ids: Tensor | None = None) -> None: ...

    def step(self, dt: float) -> Tensor: ...


class KnotProfile:
    """A vector profile v(t) [B,3] linear between `knots` [B,G,3] at t = 0, knot_dt, …, (G−1)·knot_dt s and
    constant at the last knot after that (also for t < 0: the first). Units and frame are the caller's (force
    N world, torque N m body, wind m/s world). If every knot satisfies ‖v‖ ≤ r so does every interpolated
    value (the ball is convex). Differentiable in `knots`."""

    def __init__(self, knots: Tensor, knot_dt: float) -> None:
        if not isinstance(knots, Tensor) or knots.dim() != 3 or knots.shape[-1] != 3 or knots.shape[1] < 1:
            got = tuple(knots.shape) if isinstance(knots, Tensor) else type(knots).__name__
            raise ValueError(f"KnotProfile knots must be a tensor [B, G ≥ 1, 3], got {got}")
        if not (float(knot_dt) > 0 and float(knot_dt) < float("inf")):
            raise ValueError(f"KnotProfile knot_dt must be a finite number > 0 s, got {knot_dt!r}")
        self.knots, self.knot_dt = knots, float(knot_dt)
        self.batch_size = knots.shape[0]

    def __call__(self, t: Tensor) -> Tensor:
        """v at per-env times t [B] (s) → [B,3]."""
        G = self.knots.shape[1]
        u = (t.to(self.knots.dtype) / self.knot_dt).clamp(0.0, float(G - 1))
        i0 = u.floor().long().clamp(max=max(G - 2, 0))
        w = (u - i0.to(u.dtype))[:, None]
        i1 = (i0 + 1).clamp(max=G - 1)
        a = self.knots.gather(1, i0[:, None, None].expand(-1, 1, 3)).squeeze(1)
        b = self.knots.gather(1, i1[:, None, None].expand(-1, 1, 3)).squeeze(1)
        return a + w * (b - a)

    def repeat(self, copies: int) -> "KnotProfile":
        """The profile of `copies` tiled copies of the batch (env j·B + i follows env i)."""
        return KnotProfile(self.knots.repeat(copies, 1, 1), self.knot_dt)


class ProfileWind:
    """`WindModel` whose wind (m/s, world) follows a `KnotProfile` of each env's time since its reset: the
    wind held over the period [t, t + dt) is the profile at t."""

    def __init__(self, profile: KnotProfile) -> None:
        self.profile = profile
        self.batch_size = profile.batch_size
        self._k = torch.zeros(self.batch_size, dtype=torch.long, device=profile.knots.device)
        self._dt = None

    def reset(self, env_ids: Tensor | None = None) -> None:
        if env_ids is None:
            self._k = torch.zeros_like(self._k)
            return
        ids = torch.as_tensor(env_ids, device=self._k.device)
        mask = ids if ids.dtype == torch.bool else torch.zeros_like(self._k, dtype=torch.bool).index_fill(
            0, ids.long().reshape(-1), True)
        self._k = torch.where(mask, torch.zeros_like(self._k), self._k)

    def step(self, dt: float) -> Tensor:
        w = self.profile(self._k.to(self.profile.knots.dtype) * float(dt))
        self._k = self._k + 1
        return w

    def repeat(self, copies: int) -> "ProfileWind":
        return ProfileWind(self.profile.repeat(copies))


class TiledWind:
    """`WindModel` of `copies` tiled copies of a batch of `batch` envs: every copy sees the inner model's gusts
    (env j·batch + i gets the wind of env i)."""

    def __init__(self, inner: WindModel, copies: int, batch: int) -> None:
        self.inner, self.copies, self.batch = inner, copies, batch
        self.batch_size = copies * batch

    def reset(self, env_ids: Tensor | None = None) -> None:
        if env_ids is None:
            self.inner.reset(None)
        else:
            ids = torch.as_tensor(env_ids)
            ids = ids.nonzero().reshape(-1) if ids.dtype == torch.bool else ids.long().reshape(-1)
            self.inner.reset(torch.unique(ids % self.batch))

    def step(self, dt: float) -> Tensor:
        return self.inner.step(dt).repeat(self.copies, 1)


@dataclass
class Disturbances(Batched):
    """Per-env disturbance inputs for a batch of B envs; every part is optional.

    force [B,3] N (world) active per `force_switch` [B,K] (None: always on); torque [B,3] N m (body) per
    `torque_switch`; payload point mass `payload_mass` [B] kg at `payload_offset` [B,3] m (body, from the
    origin), attached per `payload_switch` (None: attached from the start); `wind` a `WindModel`;
    `latency_steps` [B] integer control periods of actuation delay (sensors undelayed);
    `motor_noise_std` rad/s of Gaussian noise added to the rotor speeds every control period;
    `force_profile` / `torque_profile`: a `KnotProfile` (any callable t [B] s → [B,3] with `batch_size` and
    `repeat(k)`) added to the force (N, world) / torque (N m, body) at every instant, never switched; like the
    wind model it is batch-wide (a reset keeps the installed one).
    """

    force: Tensor | None = None
    force_switch: Tensor | None = None
    torque: Tensor | None = None
    torque_switch: Tensor | None = None
    payload_mass: Tensor | None = None
    payload_offset: Tensor | None = None
    payload_switch: Tensor | None = None
    wind: WindModel | None = None
    latency_steps: Tensor | None = None
    motor_noise_std: float = 0.0
    motor_noise_clip: bool = False  # clip the noisy rotor speeds to [omega_min, omega_max]
    force_profile: KnotProfile | None = None
    torque_profile: KnotProfile | None = None

    def _map_other(self, name: str, value, fn_name: str, *args):
        if name == "wind" and value is not None and fn_name == "repeat":
            return TiledWind(value, args[0], value.batch_size)
        if name in ("force_profile", "torque_profile") and value is not None and fn_name == "repeat":
            return value.repeat(args[0])
        return value

    def validate(self, batch: int) -> "Disturbances":
        """Check shapes and values at the API boundary; raise `ValueError` naming the field."""
        shapes = {
            "force": (batch, 3), "torque": (batch, 3), "payload_mass": (batch,), "payload_offset": (batch, 3),
            "latency_steps": (batch,),
        }
        for name, shape in shapes.items():
            v = getattr(self, name)
            if v is None:
                continue
            if not isinstance(v, Tensor) or tuple(v.shape) != shape:
                got = tuple(v.shape) if isinstance(v, Tensor) else type(v).__name__
                raise ValueError(f"Disturbances.{name} must be a tensor of shape {shape}, got {got}")
            if v.is_floating_point() and not bool(torch.isfinite(v).all()):
                raise ValueError(f"Disturbances.{name} has non-finite values")
        for name in ("force_switch", "torque_switch", "payload_switch"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, Tensor) or v.dim() != 2 or v.shape[0] != batch):
                raise ValueError(f"Disturbances.{name} must be a tensor of shape ({batch}, K)")
        for name in ("force_profile", "torque_profile"):
            v = getattr(self, name)
            if v is not None and (not callable(v) or getattr(v, "batch_size", None) != batch):
                raise ValueError(f"Disturbances.{name} must be a profile (t [B] → [B,3]) of batch {batch}")
        if (self.payload_mass is None) != (self.payload_offset is None):
            raise ValueError("Disturbances.payload_mass and payload_offset must be given together")
        if self.payload_mass is not None and not bool((self.payload_mass >= 0).all()):
            raise ValueError("Disturbances.payload_mass must be ≥ 0")
        if self.latency_steps is not None:
            if self.latency_steps.is_floating_point() or not bool((self.latency_steps >= 0).all()):
                raise ValueError("Disturbances.latency_steps must be non-negative integers")
        if not (self.motor_noise_std >= 0 and self.motor_noise_std < float("inf")):
            raise ValueError(f"Disturbances.motor_noise_std must be finite and ≥ 0, got {self.motor_noise_std}")
        return self
