"""diffquad: a batched, differentiable PyTorch quadrotor simulator and evaluation suite.

Public API of the core: `QuadParams`, `QuadState`, `step`, `rollout`, `QuadSim`, `Disturbances`.
"""

from diffquad.core.constants import GRAVITY
from diffquad.core.disturbance import Disturbances, WindModel, schedule_active
from diffquad.core.dynamics import VehicleModel, derivatives, vehicle_model
from diffquad.core.integrator import default_substeps, rollout, step
from diffquad.core.params import QuadParams, attach_point_mass
from diffquad.core.sim import QuadSim
from diffquad.core.state import QuadState
from diffquad.core.vehicles import PRESETS, VEHICLES

__all__ = [
    "GRAVITY",
    "PRESETS",
    "VEHICLES",
    "Disturbances",
    "QuadParams",
    "QuadSim",
    "QuadState",
    "VehicleModel",
    "WindModel",
    "attach_point_mass",
    "default_substeps",
    "derivatives",
    "rollout",
    "schedule_active",
    "step",
    "vehicle_model",
]
