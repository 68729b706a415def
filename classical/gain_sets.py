"""The numbers of the classical controllers' ``paper`` gain set (each class declares `gain_sets = {"paper":
PAPER[...]}`; the ``default`` set, every gains class's field defaults tuned for `large_quad`, needs no table).

* ``paper`` — the hand-tuned gains of the paper's code (github valmik/AdaptiveQuadBench, aqb/controller/*.py,
  and RotorPy's SE3Control in its fork Dz298/rotorpy, controllers/quadrotor_control.py), converted to this
  project's units. They are absolute gains there, for the vehicle the code flies (`aqb_quad`: m = 0.826 kg,
  J = diag(0.0047, 0.005, 0.0074) kg m²); this project's gains are per unit reference mass / inertia, so:

  geo (GeometricControl, "param for circle", the last assignment of `self.k`, which wins):
      k_x = (5, 5, 10) N/m          → kx = k_x / m        = (6.0533, 6.0533, 12.1065) 1/s²
      k_v = (4, 4, 8) N s/m         → kv = k_v / m        = (4.8426, 4.8426, 9.6852) 1/s
      k_R = 0.3 N m/rad             → kR = k_R / J_ii     = (63.830, 60.000, 40.541) 1/s²
      k_Ω = 0.03 N m s/rad          → kw = k_Ω / J_ii     = (6.3830, 6.0000, 4.0541) 1/s
  geo-a (GeometricAdaptiveController, on geo's gains above):
      γ_x = 1 N/(m/s)/s (θ̇_x = γ_x (e_v + c1 e_x))  → gamma_x = γ_x / m = 1.2107 1/s (this project's
          Δ̂̇_x = m γ_x (e_v + c_x e_x)); the original adds only the thrust-axis component θ_x · R e3 to the
          thrust: fly it with the controller option `force_along_thrust=True`.
      c1 = min(√(k_x/m), 4 k_x k_v / (k_v² + 4 m k_x)) with the x-axis gains = 2.4600 1/s → c_x
      bound ‖θ_x‖ ≤ 2 N (a ball)  → bound_x = 2 N per world axis (a box holding that ball)
      γ_R = 0.1 N m/(rad/s)/s     → gamma_R = γ_R / J_ii = (21.277, 20.000, 13.514) 1/s
      c2 = min(√(k_R/J_xx)/J_zz, 4 k_Ω / (8 k_R J_zz + (k_Ω + J_xx)²)) = 6.3277 1/s → c_R
      no bound on θ_R in the original → bound_R = 2 N m per axis, above the 1.79 N m the rotors can give
      (the box never binds).
  l1geo (L1_GeoControl, geo's gains above): A_s = −1 (velocity and rate states) → as_v = as_w = 1 1/s; the
      three low-pass cut-offs 500 rad/s → w_thrust = w_moment1 = w_moment2 = 500 rad/s. The original drives
      the predictor with the commanded wrench: controller option `measured_input=False`.
  indi-a (INDIAdaptiveController): its outer loop is RotorPy's SE3Control, F_des = m (−k_p e_x − k_d e_v +
      ẍ_d + g e3), M = J (−k_att e_R − k_datt e_Ω) + Ω × JΩ, gains already per unit mass / inertia:
      k_p = (6.5, 6.5, 15) → kx, k_d = (4, 4, 9) → kv, k_att = 544 → kR, k_datt = 46.64 → kw (all axes);
      the second-order Butterworth cut-off 30 Hz (at 100 Hz) → filter_cutoff = 30 Hz;
      LMS: G ← G − μ (G δ − Δω²_F) δᵀ with μ = 1e-7 on the inverse effectiveness (ω² per unit
      (m/s², rad/s²)), δ the last command-minus-measurement increment. Its step relative to G is μ‖δ‖²;
      with ‖δ‖ ≲ 10 (m/s², rad/s²) that is ≤ 1e-5 per step → lms_rate = 1e-5 on every row of this project's
      normalised LMS (the original adapts negligibly either way).
  mpc (ModelPredictiveControl / QuadOptimizer): 0.5 s horizon, 10 intervals (this project's defaults);
      Q = diag(10·I3 position, 10·I3 velocity, 0.1·I4 quaternion, 0.01·I3 rates), R = 0.01·I4 on the rotor
      thrusts (N), W_e = Q. → w_pos = w_vel = 10, w_att = 0.1 (on vec of the error quaternion; for small
      errors ‖q − q_ref‖ ≈ ‖vec(q_ref⁻¹ ⊗ q)‖), w_rate = 0.01, w_thrust = 0.01 1/N², terminal_scale = 1.
      Re-solved every 0.05 s (horizon / intervals) and held: controller option `solve_rate_hz=20`.
  l1mpc (L1_ModelPredictiveControl): mpc's weights plus the L1 values of l1geo (as_v = as_w = 1,
      w_thrust_lp = w_moment1 = w_moment2 = 500).

`PAPER` is plain data (controller → gains mapping, as `Gains.from_json` reads it); the registry hands out
copies (`diffquad.control.registry.info(name).gain_set("paper")`).
"""

from __future__ import annotations

import math
from typing import Any

# ---------------------------------------------------------------------- the original code's numbers
_M = 0.826  # kg, aqb/quad_param/quadrotor.py
_J = (0.0047, 0.005, 0.0074)  # kg m², diagonal
_KX = (5.0, 5.0, 10.0)  # N/m
_KV = (4.0, 4.0, 8.0)  # N s/m
_KR = 0.3  # N m / rad
_KW = 0.03  # N m s / rad


def _r(x: float) -> float:
    return float(f"{x:.6g}")


def _per_mass(v) -> list[float]:
    return [_r(x / _M) for x in v]


def _per_inertia(v: float) -> list[float]:
    return [_r(v / j) for j in _J]


_GEO = {"kx": _per_mass(_KX), "kv": _per_mass(_KV), "kR": _per_inertia(_KR), "kw": _per_inertia(_KW)}
_C1 = min(math.sqrt(_KX[0] / _M), 4 * _KX[0] * _KV[0] / (_KV[0] ** 2 + 4 * _M * _KX[0]))
_C2 = min(math.sqrt(_KR / _J[0]) / _J[2], 4 * _KW / (8 * _KR * _J[2] + (_KW + _J[0]) ** 2))
_L1 = {"as_v": [1.0, 1.0, 1.0], "as_w": [1.0, 1.0, 1.0], "w_moment1": [500.0] * 3, "w_moment2": [500.0] * 3}
_MPC = {"w_pos": [10.0] * 3, "w_vel": [10.0] * 3, "w_att": [0.1] * 3, "w_rate": [0.01] * 3,
        "w_thrust": [0.01] * 4, "terminal_scale": 1.0}

#: controller → its gains mapping in the ``paper`` set (`Gains.from_json` input)
PAPER: dict[str, dict[str, Any]] = {
    "geo": dict(_GEO),
    "geo-a": {**_GEO, "gamma_x": [_r(1.0 / _M)] * 3, "c_x": _r(_C1), "bound_x": [2.0] * 3,
              "gamma_R": _per_inertia(0.1), "c_R": _r(_C2), "bound_R": [2.0] * 3},
    "l1geo": {**_GEO, **_L1, "w_thrust": 500.0},
    "indi-a": {"kx": [6.5, 6.5, 15.0], "kv": [4.0, 4.0, 9.0], "kR": [544.0] * 3, "kw": [46.64] * 3,
               "filter_cutoff": 30.0, "lms_rate": [1e-5] * 4},
    "mpc": dict(_MPC),
    "l1mpc": {**_MPC, **_L1, "w_thrust_lp": 500.0},
}

__all__ = ["PAPER"]
