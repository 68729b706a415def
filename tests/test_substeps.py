"""The default RK4 substeps give closed-loop metrics within 1 % of a 4× finer step (`diffquad.core.integrator.default_substeps`)."""

import torch

from diffquad.control.registry import make_controller
from diffquad import QuadParams, QuadSim
from diffquad.evaluation.closed_loop import fly
from diffquad.evaluation.metrics import heading_error_deg, position_rmse
from diffquad.trajectories import make_trajectory


def test_default_substeps_within_one_percent_of_4x_finer():
    B = 12  # trial 0 of this seed saturates the rotors (the case one substep per τ_m gets 2 % wrong)
    p = QuadParams.large_quad(batch=B, dtype=torch.float64)
    traj = make_trajectory("random", B, generator=torch.Generator().manual_seed(0), dtype=torch.float64,
                           max_accel=20.0, max_rate=6.0, random_yaw=True)
    out = {}
    default = QuadSim(p, dt=0.01).substeps
    for name, sub in (("default", default), ("fine", 4 * default)):
        sim = QuadSim(p, dt=0.01, substeps=sub)
        rec = fly(sim, make_controller("geo", dtype=torch.float64), traj, p, 5.0)
        out[name] = (position_rmse(rec.pos, rec.pos_des), heading_error_deg(rec.yaw, rec.yaw_des))
    for a, b in zip(out["default"], out["fine"]):
        assert ((a - b).abs() / b).max().item() < 0.01, (a, b)
