"""`ExampleMLPController`: the example policy (`policies.example`) as an evaluation controller.

Per control period: the 18 observations of `policies.example.policy.observation` (true state, reference),
the TorchScript actor written by `policies.example.train`, per-rotor actions clipped to [−1, 1], rotor speeds
ω = ω_max sqrt((a + 1)/2) with ω_max of the reference model. Output level: rotor speeds. Batched; the network
runs in float32. Not registered by default: `diffquad.control.registry.register("example-mlp",
"policies.example.controller:ExampleMLPController")`, then `eval/run.py --controller example-mlp --checkpoint FILE`.
"""

from __future__ import annotations

import os
from typing import ClassVar

import torch

from diffquad.control.controller import ROTOR_SPEEDS, Command, Observation, in_dtype
from diffquad.envs.task import TaskConfig, action_to_rotor_speeds
from policies.example.policy import action_map, observation


class ExampleMLPController:
    """checkpoint: the file `policies.example.train` wrote (required); gains: none (must be None); dt: the
    training's control period (0.01 s)."""

    name = "example-mlp"
    registry_order: ClassVar[int] = 90
    output_level = ROTOR_SPEEDS
    accepts_checkpoint: ClassVar[bool] = True

    def __init__(self, gains=None, dt: float = 0.01, device="cpu", dtype=torch.float32,
                 checkpoint: str | os.PathLike | None = None) -> None:
        if gains is not None:
            raise ValueError("example-mlp has no gains (it is a learned policy); pass checkpoint=FILE")
        if checkpoint is None:
            raise ValueError("example-mlp needs checkpoint=FILE (write one with python -m policies.example.train)")
        if not (isinstance(dt, (int, float)) and abs(float(dt) - TaskConfig().dt) < 1e-9):
            raise ValueError(f"example-mlp runs at the control period it was trained for ({TaskConfig().dt} s), "
                             f"got dt={dt!r}")
        try:
            self.net = torch.jit.load(str(checkpoint), map_location=device)
        except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
            raise ValueError(f"example-mlp checkpoint {str(checkpoint)!r} is not a TorchScript file written by "
                             f"policies.example.train ({type(e).__name__})") from None
        self.dt, self.device, self.dtype = float(dt), torch.device(device), dtype
        self.omega_max: torch.Tensor | None = None

    def reset(self, reference_params, env_ids=None) -> None:
        """(Re)start envs with the reference model (only its ω_max is used; the policy keeps no state)."""
        self.omega_max = reference_params.omega_max.to(torch.float32)
        self.dtype = reference_params.dtype
        self.net.to(reference_params.device)

    def __call__(self, obs: Observation, ref) -> Command:
        if self.omega_max is None:
            raise RuntimeError("ExampleMLPController: call reset(reference_params) before using the controller")
        x = observation(*in_dtype(obs.state, ref, torch.float32))
        with torch.no_grad():
            a = action_map(self.net(x))
        return Command(rotor_speeds=action_to_rotor_speeds(a, self.omega_max).to(self.dtype))


__all__ = ["ExampleMLPController"]
