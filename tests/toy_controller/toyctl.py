"""A controller package from outside the repository (tests/test_outside_controller.py installs it through a
fake `.dist-info` holding one entry point): one module that imports nothing of `classical`, `policies`,
`train` or `eval`, and declares everything the registry, the evaluation and the tuner need.

Position PD with gravity feed-forward (per unit mass), the thrust along the measured body z, and the attitude
of the desired thrust vector held by a PD on the rotation error (per unit inertia)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from diffquad.control.controller import THRUST_MOMENTS, Command
from diffquad.control.flatness import thrust_vector_attitude
from diffquad.control.gains import Gains, as_gains, gain
from diffquad.core.constants import GRAVITY
from diffquad.core.rotation import mv, quat_to_rotmat, vee


@dataclass(eq=False)
class ToyGains(Gains):
    """kp (3,) 1/s², kd (3,) 1/s: position PD per unit mass; katt () 1/s², krate () 1/s: attitude PD per unit
    inertia."""

    kp: Tensor = gain(6.0, 6.0, 8.0)
    kd: Tensor = gain(4.0, 4.0, 5.0)
    katt: Tensor = gain(120.0)
    krate: Tensor = gain(16.0)

    SHAPES: ClassVar[dict[str, tuple[int, ...]]] = {"kp": (3,), "kd": (3,), "katt": (), "krate": ()}
    POSITIVE: ClassVar[frozenset[str]] = frozenset({"kp", "kd", "katt", "krate"})


class ToyController:
    """See the module docstring. `max_tilt` (rad): the desired thrust vector's largest tilt."""

    name = "toy"
    output_level = THRUST_MOMENTS
    registry_order: ClassVar[int] = 900
    gains_class: ClassVar[type[Gains]] = ToyGains
    gain_sets: ClassVar[dict[str, dict]] = {"paper": {"kp": [5.0, 5.0, 7.0]}, "stiff": {"kp": [12.0, 12.0, 14.0]}}
    option_sets: ClassVar[dict[str, dict]] = {"paper": {"max_tilt": 0.5}}
    tuned_gains: ClassVar[tuple[str, ...]] = ("kp", "kd")

    def __init__(self, gains=None, dt: float = 0.01, device="cpu", dtype=torch.float32, max_tilt: float = 0.8):
        if not 0 < max_tilt < 1.5:
            raise ValueError(f"max_tilt must be in (0, 1.5) rad, got {max_tilt!r}")
        self.gains = as_gains(ToyGains, gains).to(device=device, dtype=dtype)
        self.dt, self.max_tilt = float(dt), float(max_tilt)
        self.mass = self.inertia = None

    def reset(self, reference_params, env_ids=None) -> None:
        """Take the reference model's mass and inertia (the full batch; the controller has no state)."""
        p = reference_params
        self.mass, self.inertia = p.mass, p.inertia
        self._g = self.gains.to(device=p.device, dtype=p.dtype)

    def __call__(self, obs, ref) -> Command:
        s, g = obs.state, self._g
        acc = ref.acc + g.kp * (ref.pos - s.pos) + g.kd * (ref.vel - s.vel)
        acc = acc + torch.tensor([0.0, 0.0, GRAVITY], dtype=acc.dtype, device=acc.device)
        horiz = acc[..., :2]
        limit = acc[..., 2:].clamp_min(0.1) * torch.tan(torch.tensor(self.max_tilt, dtype=acc.dtype))
        scale = (limit / torch.linalg.vector_norm(horiz, dim=-1, keepdim=True).clamp_min(1e-9)).clamp(max=1.0)
        acc = torch.cat((horiz * scale, acc[..., 2:]), -1)
        R = quat_to_rotmat(s.quat)
        zero = torch.zeros_like(acc)
        Rd = thrust_vector_attitude(acc, zero, zero, ref.yaw, torch.zeros_like(ref.yaw),
                                    torch.zeros_like(ref.yaw)).R
        e_R = 0.5 * vee(Rd.transpose(-1, -2) @ R - R.transpose(-1, -2) @ Rd)
        thrust = self.mass * (acc * R[..., :, 2]).sum(-1)
        moments = mv(self.inertia, -g.katt * e_R - g.krate * s.omega)
        return Command(thrust=thrust, moments=moments)
