"""IMU / sensor model: the `Observation` a controller gets from a `QuadSim` at one control instant.

The accelerometer is at the body-frame origin and measures the specific force Rᵀ(a − g) in body axes
(`QuadSim.specific_force`, evaluated from the dynamics at the current state under the last applied command);
the gyro measures the body rates; the motor sensors measure the rotor speeds. Each may carry zero-mean
Gaussian white noise (off by default), drawn from a `torch.Generator` so runs are reproducible.
No host syncs; differentiable (the noise is additive).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from diffquad.control.controller import Observation
from diffquad.core.state import QuadState


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations of additive white Gaussian sensor noise (0: none).

    accel: m/s² per axis on the specific force; gyro: rad/s per axis on the body rates (the observation's
    `state.omega` then holds the measured rates); rotor: rad/s on each measured rotor speed.
    """

    accel: float = 0.0
    gyro: float = 0.0
    rotor: float = 0.0

    def __post_init__(self) -> None:
        for name in ("accel", "gyro", "rotor"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v < float("inf")):
                raise ValueError(f"SensorNoise.{name} must be a finite number ≥ 0, got {v!r}")

    @property
    def is_zero(self) -> bool:
        return self.accel == 0 and self.gyro == 0 and self.rotor == 0


def draw_noise(noise: SensorNoise | None, batch: int, device, dtype, generator: torch.Generator | None = None
               ) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
    """Unit-variance draws for `observe_with`: (accel [B,3], gyro [B,3], rotor [B,4]), None where that sensor
    is noiseless; drawn from `generator` in that order (the draws `observe` makes)."""
    if noise is None or noise.is_zero:
        return None, None, None

    def draw(std: float, n: int) -> Tensor | None:
        return torch.randn((batch, n), generator=generator, device=device, dtype=dtype) if std > 0 else None

    return draw(noise.accel, 3), draw(noise.gyro, 3), draw(noise.rotor, 4)


def observe_with(sim, noise: SensorNoise | None, draws: tuple[Tensor | None, Tensor | None, Tensor | None]
                 ) -> Observation:
    """`observe` with the unit draws of `draw_noise` given (no random numbers drawn here, so it can run inside
    a `torch.compile` graph)."""
    s = sim.state
    f = sim.specific_force()
    w = s.rotor
    a, g, r = draws
    if a is not None:
        f = f + noise.accel * a
    if g is not None:
        s = QuadState.unchecked(s.pos, s.vel, s.quat, s.omega + noise.gyro * g, s.rotor)
    if r is not None:
        w = w + noise.rotor * r
    return Observation(state=s, specific_force=f, rotor_speeds=w, t=sim.t)


def observe(sim, noise: SensorNoise | None = None, generator: torch.Generator | None = None) -> Observation:
    """Observation of `sim` (a `QuadSim`) now.

    state: the true state (with gyro noise, a copy whose `omega` is the measured rate; other fields true);
    specific_force [B,3] m/s², body axes, at the body-frame origin (+ accel noise); rotor_speeds [B,4] rad/s
    measured (+ rotor noise); t [B] s since each env's reset.
    """
    s = sim.state
    return observe_with(sim, noise, draw_noise(noise, s.pos.shape[0], s.pos.device, s.pos.dtype, generator))
