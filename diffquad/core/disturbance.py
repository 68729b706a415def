"""What `QuadSim` applies at run time: the per-env disturbance inputs and their on/off schedules.

Scenario classes (`diffquad.scenarios`) sample these; the simulator only consumes them, so no scenario is
coded twice (docs/architecture.md). Frames: force in world axes at the COM (N), torque in body axes (N m), wind
velocity in world axes (m/s), payload offset in body axes from the body-frame origin (m).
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
    `motor_noise_std` rad/s of Gaussian noise added to the rotor speeds every control period.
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

    def _map_other(self, name: str, value, fn_name: str, *args):
        if name == "wind" and value is not None and fn_name == "repeat":
            return TiledWind(value, args[0], value.batch_size)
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
