"""Vehicle parameter tables: plain data, one dict per vehicle, each with its provenance.

`QuadParams.preset(name)` (in `diffquad.core.params`) turns an entry into batched tensors; this module holds the
numbers only. Units SI; inertia about the body-frame origin in body axes (kg m²); field names as `QuadParams`.
"""

from __future__ import annotations

import copy
import math
from typing import Any


def _rotorpy_inertia(ixx: float, iyy: float, izz: float) -> list[list[float]]:
    return [[ixx, 0.0, 0.0], [0.0, iyy, 0.0], [0.0, 0.0, izz]]


#: Parameter tables (plain data with provenance). One source of truth for every preset.
PRESETS: dict[str, dict[str, Any]] = {
    # Paper Table I ("large quadrotor", Zhang et al. T-RO 2025). beta 45°, k_h 0.
    "large_quad": {
        "mass": 0.75,
        "inertia": [0.0047, 0.005, 0.0074],
        "arm_length": 0.166,
        "beta": math.radians(45.0),
        "k_thrust": 7.64e-6,
        "k_torque": 1.07e-7,
        "tau_motor": 0.01,
        "omega_min": 0.0,
        "omega_max": 1000.0,
        "drag": [0.62, 0.62, 0.62],
        "k_h": 0.0,
    },
    # The vehicle the paper's code actually flies (github valmik/AdaptiveQuadBench, aqb/quad_param/quadrotor.py,
    # on its simulator fork Dz298/rotorpy, vehicles/multirotor.py). It differs from Table I: mass 0.826 kg
    # (Table I 0.75), tau_m 0.005 s (0.01), k_m = 7.64e-6 * 0.0140 = 1.0696e-7, RotorPy's Hummingbird rotor
    # drag k_d 1.19e-4 and k_z 2.32e-4 kg/rad at each hub, k_flap 0. Its planar drag 0.62 is given under the
    # keys 'cd1x/cd1y/cd1z' while the simulator reads 'cd1_x' (key mismatch) and falls back to the parasitic
    # c_D = 0: the planar drag is never applied, so it is 0 here. d = 0.166 m at ±45°, omega in [0, 1000].
    "aqb_quad": {
        "mass": 0.826,
        "inertia": [0.0047, 0.005, 0.0074],
        "arm_length": 0.166,
        "beta": math.radians(45.0),
        "k_thrust": 7.64e-6,
        "k_torque": 7.64e-6 * 0.0140,
        "tau_motor": 0.005,
        "omega_min": 0.0,
        "omega_max": 1000.0,
        "drag": [0.0, 0.0, 0.0],
        "k_h": 0.0,
        "rotor_drag": [1.19e-04, 1.19e-04, 2.32e-04],
        "k_flap": 0.0,
        "drag_quad": [0.0, 0.0, 0.0],
        "rotor_lift": 0.0,
    },
    # A 2 kg vehicle outside xadap's training family (mass 0.025-1.2 kg, `diffquad.envs.randomization`), built
    # from large_quad by the family's own scaling laws at s = (2 / 0.75)^(1/3) = 1.3867: arm 0.166 s, inertia
    # J_large_quad s^5, omega_max 1000 s^-0.85, thrust-to-weight 3 (sets k_thrust), kappa = k_torque/k_thrust
    # 0.0140 s^-0.8, linear drag 0.62 s^2 (the scaled-uncertainty laws), tau_m 0.03 s (larger rotors).
    "heavy_quad": {
        "mass": 2.0,
        "inertia": [0.0241, 0.02564, 0.03795],
        "arm_length": 0.2302,
        "beta": math.radians(45.0),
        "k_thrust": 2.5653e-05,
        "k_torque": 2.7659e-07,
        "tau_motor": 0.03,
        "omega_min": 0.0,
        "omega_max": 757.37,
        "drag": [1.1923, 1.1923, 1.1923],
        "k_h": 0.0,
    },
    # RotorPy 3.0.0 crazyflie_params.py: d = 0.043 m at ±45°, k_eta 2.3e-8, k_m 7.8e-10, k_d 10.2506e-7,
    # k_z 7.553e-7, k_h 0, k_flap 0, c_D 0, tau_m 0.072 s, omega in [0, 2500] rad/s.
    "crazyflie": {
        "mass": 0.03,
        "inertia": _rotorpy_inertia(1.43e-5, 1.43e-5, 2.89e-5),
        "arm_length": 0.043,
        "beta": math.radians(45.0),
        "k_thrust": 2.3e-08,
        "k_torque": 7.8e-10,
        "tau_motor": 0.072,
        "omega_min": 0.0,
        "omega_max": 2500.0,
        "rotor_drag": [10.2506e-07, 10.2506e-07, 7.553e-07],
        "k_flap": 0.0,
        "drag_quad": [0.0, 0.0, 0.0],
        "rotor_lift": 0.0,
    },
    # RotorPy 3.0.0 hummingbird_params.py: d = 0.17 m at ±45°, k_eta 5.57e-6, k_m 1.36e-7, k_d 1.19e-4,
    # k_z 2.32e-4, k_h 3.39e-3, k_flap 0, c_D (0.005, 0.005, 0.01), tau_m 0.005 s, omega in [0, 1500] rad/s.
    "hummingbird": {
        "mass": 0.5,
        "inertia": _rotorpy_inertia(3.65e-3, 3.68e-3, 7.03e-3),
        "arm_length": 0.17,
        "beta": math.radians(45.0),
        "k_thrust": 5.57e-06,
        "k_torque": 1.36e-07,
        "tau_motor": 0.005,
        "omega_min": 0.0,
        "omega_max": 1500.0,
        "rotor_drag": [1.19e-04, 1.19e-04, 2.32e-04],
        "k_flap": 0.0,
        "drag_quad": [0.5e-2, 0.5e-2, 1e-2],
        "rotor_lift": 3.39e-3,
    },
}

# The Crazyflie of the paper's simulator fork (github Dz298/rotorpy, vehicles/crazyflie_params.py): RotorPy's
# Crazyflie above but with 5-ms motors (tau_m 0.005 s; RotorPy 3.0.0: 0.072 s) and parasitic drag
# c_D (0.5e-2, 0.5e-2, 1e-2) N/(m/s)² (RotorPy 3.0.0: 0; the fork's file has no cd1_x, so its simulator applies
# this quadratic drag). That file also sets motor_noise_std 100 rad/s, a vehicle property there and a setting
# here (`--motor_noise 100`). Everything else as "crazyflie".
PRESETS["aqb_crazyflie"] = {**copy.deepcopy(PRESETS["crazyflie"]), "tau_motor": 0.005, "drag_quad": [0.5e-2, 0.5e-2, 1e-2]}

VEHICLES = tuple(PRESETS)
