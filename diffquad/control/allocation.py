"""Control allocation: collective thrust + body moments → rotor speeds (paper eqs. 5–6), with saturation.

Uses the **reference** model (what the controller believes), never the true vehicle: u = G_ref⁻¹ [T, τ],
each rotor thrust clipped to [k_t ω_min², k_t ω_max²] of the reference model, ω_i = sqrt(u_i / k_t).
"""

from __future__ import annotations

import torch
from torch import Tensor

from diffquad.control.controller import ROTOR_SPEEDS, THRUST_MOMENTS, Command
from diffquad.core.params import QuadParams


class Allocator:
    """Precomputed G⁻¹ and limits of a reference model [B]; call with thrust [B] N and moments [B,3] N m
    (body axes) to get rotor speed commands [B,4] rad/s. Differentiable (zero gradient where saturated)."""

    def __init__(self, reference: QuadParams) -> None:
        self.G_inv = reference.allocation_matrix_inv()  # [B,4,4]
        self.k_thrust = reference.rotor_thrust_coefficients()  # what the model believes per rotor
        self.u_min, self.u_max = reference.rotor_thrust_limits()
        # a floor keeps sqrt differentiable at zero thrust: 1e-6 of the max rotor thrust
        self._u_floor = torch.maximum(self.u_min, 1e-6 * self.u_max)

    def thrusts(self, thrust: Tensor, moments: Tensor) -> Tensor:
        """Rotor thrusts u [B,4] (N) before saturation."""
        wrench = torch.cat((thrust[:, None], moments), -1)
        return (self.G_inv * wrench[:, None, :]).sum(-1)

    def __call__(self, thrust: Tensor, moments: Tensor) -> Tensor:
        u = self.thrusts(thrust, moments)
        u = torch.minimum(torch.maximum(u, self._u_floor), self.u_max)
        return torch.sqrt(u / self.k_thrust)

    def rotor_speeds(self, cmd: Command, level: str) -> Tensor:
        """Rotor speed command [B,4] of a controller `Command` at output `level`."""
        if level == ROTOR_SPEEDS:
            return cmd.rotor_speeds
        if level == THRUST_MOMENTS:
            return self(cmd.thrust, cmd.moments)
        raise ValueError(f"unknown output level {level!r}; allowed: {(ROTOR_SPEEDS, THRUST_MOMENTS)}")

    def __getitem__(self, env_ids) -> "Allocator":
        sub = object.__new__(Allocator)
        for k, v in vars(self).items():
            setattr(sub, k, v[env_ids])
        return sub
