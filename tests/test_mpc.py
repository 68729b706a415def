"""Tests of the MPC controllers (classical/mpc/): `mpc` and `l1mpc`.

The controllers use the default compiled solver (generated C cached in the default cache folder; the first
run on a machine compiles it once, ≈ 10–25 s). Flights are short and use few envs; the `slow` ones fly 2–4 s.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from classical.mpc import (
    PARAM_INDEX,
    L1MPCController,
    L1MPCGains,
    MPCConfig,
    MPCController,
    MPCGains,
    horizon_references,
)
from classical.mpc.references import taylor_refs
from diffquad.control.registry import make_controller
from diffquad.evaluation import metrics
from diffquad.control.controller import THRUST_MOMENTS, Observation
from diffquad.core.constants import GRAVITY
from diffquad.core.params import QuadParams
from diffquad.core.sim import QuadSim
from diffquad.core.state import QuadState
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import FlatRef, make_trajectory

DT = 0.01


def _flight(name, traj_name="circle", B=1, duration=4.0, ref_mass_scale=1.0, give_traj=True, start=None,
            traj=None, **kw):
    true = QuadParams.large_quad(B)
    reference = true.replace(mass=true.mass * ref_mass_scale)
    sim = QuadSim(true, DT)
    sim.reset(state=None if start is None else QuadState.hover(true, pos=torch.tensor(start)))
    traj = traj if traj is not None else make_trajectory(traj_name, B)
    ctrl = make_controller(name, dt=DT, **kw)
    if give_traj:
        ctrl.set_trajectory(traj)
    rec = fly(sim, ctrl, traj, reference, duration)
    return ctrl, rec, metrics.position_rmse(rec.pos, rec.pos_des)


def _obs(state: QuadState, t: float = 0.0) -> Observation:
    B = state.pos.shape[0]
    return Observation(state=state, specific_force=torch.zeros(B, 3), rotor_speeds=state.rotor,
                       t=torch.full((B,), t))


# ---------------------------------------------------------------------------------------------- fast


def test_registry_and_interface():
    for name, cls in (("mpc", MPCController), ("l1mpc", L1MPCController)):
        c = make_controller(name, dt=DT)
        assert isinstance(c, cls) and c.name == name and c.output_level == THRUST_MOMENTS and c.dt == DT
        assert c.solve_every == 2  # 50 Hz at 100 Hz control
    assert make_controller("mpc", dt=0.005, solve_rate_hz=100.0).solve_every == 2
    assert make_controller("mpc", dt=DT, solve_rate_hz=1000.0).solve_every == 1
    with pytest.raises(RuntimeError, match="reset"):
        MPCController()(None, None)
    with pytest.raises(ValueError):
        MPCController(workers=0)
    with pytest.raises(ValueError):
        MPCController(warm_start="lukewarm")


def test_gains_json_and_config():
    g = MPCGains(w_pos=(100.0, 100.0, 300.0), terminal_scale=2.0)
    c = make_controller("mpc", gains=json.loads(g.to_json()), dt=DT)
    assert c.config.w_pos == (100.0, 100.0, 300.0) and c.config.terminal_scale == 2.0
    assert c.config.w_att == MPCConfig().w_att  # untouched weights keep the defaults
    # None: the config's weights
    c2 = MPCController(config=MPCConfig(w_vel=(3.0, 3.0, 3.0)))
    assert c2.config.w_vel == (3.0, 3.0, 3.0)
    with pytest.raises(ValueError, match="per-env"):
        MPCGains(w_pos=torch.ones(2, 3)).apply_to(MPCConfig())
    lg = L1MPCGains.from_json({"w_thrust_lp": 7.0, "w_thrust": [1.0, 1.0, 1.0, 1.0]})
    c3 = make_controller("l1mpc", gains=lg, dt=DT)
    assert float(c3.l1.config.w_thrust) == 7.0 and c3.config.w_thrust == (1.0, 1.0, 1.0, 1.0)


def test_reference_params_reach_the_solver():
    p = QuadParams.large_quad(3)
    p = p.replace(mass=torch.tensor([0.7, 0.8, 0.9]), drag=torch.tensor([[0.1] * 3, [0.2] * 3, [0.3] * 3]))
    c = MPCController()
    c.reset(p)
    kd = [PARAM_INDEX[n] for n in ("kd_x", "kd_y", "kd_z")]
    np.testing.assert_allclose(c._params[:, PARAM_INDEX["mass"]], [0.7, 0.8, 0.9], rtol=1e-6)
    np.testing.assert_allclose(c._params[:, kd], [[0.1] * 3, [0.2] * 3, [0.3] * 3], rtol=1e-6)
    np.testing.assert_allclose(c._params[:, PARAM_INDEX["u_max"]], 7.64e-6 * 1000.0**2, rtol=1e-6)


def test_taylor_extrapolation_is_exact_for_a_quartic():
    coef = torch.tensor([0.3, -1.0, 2.0, 0.5, -0.7])  # p(t) = Σ c_k t^k / k!
    t0 = 0.4

    def deriv(order: int, t: float) -> float:
        return sum(float(coef[k]) * t ** (k - order) / math.factorial(k - order) for k in range(order, 5))

    vec = lambda o: torch.full((1, 3), deriv(o, t0))
    ref = FlatRef(vec(0), vec(1), vec(2), vec(3), vec(4), torch.tensor([0.2]), torch.tensor([0.5]),
                  torch.tensor([-1.0]))
    taus = torch.linspace(0, 0.5, 6, dtype=torch.float64)
    out = taylor_refs(ref, taus)
    for i, tau in enumerate(taus.tolist()):
        for o, key in enumerate(("pos", "vel", "acc", "jerk", "snap")):
            assert float(out[key][i, 0, 0]) == pytest.approx(deriv(o, t0 + tau), abs=1e-5)
        assert float(out["yaw"][i, 0]) == pytest.approx(0.2 + 0.5 * tau - 0.5 * tau**2, abs=1e-6)


def test_horizon_references_at_hover():
    p = QuadParams.large_quad(2).to(dtype=torch.float64)
    K = 4
    z = torch.zeros(K, 2, 3, dtype=torch.float64)
    stages = {"pos": z + 1.0, "vel": z, "acc": z, "jerk": z, "snap": z, "yaw": torch.zeros(K, 2, dtype=torch.float64),
              "yaw_rate": torch.zeros(K, 2, dtype=torch.float64), "yaw_acc": torch.zeros(K, 2, dtype=torch.float64)}
    lo, hi = torch.zeros(2, dtype=torch.float64), torch.full((2,), 7.64, dtype=torch.float64)
    x_ref, u_ref = horizon_references(stages, p.mass, p.inertia, p.drag, p.allocation_matrix_inv(), lo, hi,
                                      quat_now=torch.tensor([[-1.0, 0, 0, 0], [1.0, 0, 0, 0]], dtype=torch.float64))
    assert x_ref.shape == (2, K, 13) and u_ref.shape == (2, K - 1, 4)
    torch.testing.assert_close(u_ref, torch.full_like(u_ref, 0.75 * GRAVITY / 4))
    torch.testing.assert_close(x_ref[0, :, 6], torch.full((K,), -1.0, dtype=torch.float64))  # sign follows x0
    torch.testing.assert_close(x_ref[1, :, 6], torch.full((K,), 1.0, dtype=torch.float64))


def test_failures_are_counted_and_contained():
    """A NaN state (env 1) and a reference 1e4 m away (env 2): counted fallbacks, finite commands, no
    exception, and env 0 gets exactly the command it gets alone."""
    B = 3
    p = QuadParams.large_quad(B)
    hover = QuadState.hover(p)
    pos = hover.pos.clone()
    pos[1, 0] = float("nan")
    state = QuadState.unchecked(pos, hover.vel, hover.quat, hover.omega, hover.rotor)
    traj = make_trajectory("hover", B)
    for cls in (MPCController, L1MPCController):
        c, alone = cls(), cls()
        c.reset(p)
        alone.reset(p[0:1])
        for k in range(6):
            ref = traj(torch.full((B,), k * DT))
            ref.pos = ref.pos.clone()
            ref.pos[2, 2] += 1e4
            cmd = c(_obs(state, k * DT), ref)
            assert torch.isfinite(cmd.thrust).all() and torch.isfinite(cmd.moments).all()
            ref0 = traj(torch.full((1,), k * DT))
            cmd0 = alone(_obs(QuadState.unchecked(*(getattr(hover, n)[0:1] for n in
                                                     ("pos", "vel", "quat", "omega", "rotor"))), k * DT), ref0)
            torch.testing.assert_close(cmd.thrust[0:1], cmd0.thrust, rtol=0, atol=0)
            torch.testing.assert_close(cmd.moments[0:1], cmd0.moments, rtol=0, atol=0)
        st = c.trial_stats()
        assert st["mpc_solves"].tolist() == [3, 3, 3]
        assert st["mpc_failures"].tolist() == [0, 3, 3]
        assert torch.isfinite(st["mpc_solve_time_mean_ms"]).all()
        # a reset of the failing envs clears their statistics only
        c.reset(p, torch.tensor([1, 2]))
        assert c.trial_stats()["mpc_solves"].tolist() == [3, 0, 0]


# ---------------------------------------------------------------------------------------------- slow


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mpc", "l1mpc"])
@pytest.mark.parametrize("traj_name", ["hover", "circle"])
def test_tracking_exact_model(name, traj_name):
    """Exact model, trajectory given. Circle (r 2 m, 0.2 Hz): RMSE < 2 mm (measured 0.37 mm mpc, 0.45 mm
    l1mpc; docs/mpc.md: 5.8–6.0 ± 2.4 mm on random trajectories up to 25 m/s²). Hover from a 0.245 m offset:
    the RMSE is the transient's (measured 0.075 m for both), and the vehicle settles within 2 mm."""
    ctrl, rec, rmse = _flight(name, traj_name, duration=4.0,
                              start=(0.2, -0.1, 0.1) if traj_name == "hover" else None)
    if traj_name == "circle":
        assert float(rmse.max()) < 0.002, rmse
    else:
        assert 0.05 < float(rmse.max()) < 0.09, rmse
        assert float((rec.pos[-1] - rec.pos_des[-1]).norm()) < 0.002
    st = ctrl.trial_stats()
    assert int(st["mpc_failures"].sum()) == 0 and st["mpc_solves"].tolist() == [200]


class _NoTrajectory:
    """The MPC without its `set_trajectory`, so `fly` cannot hand it the reference: it extrapolates."""

    def __init__(self, ctrl):
        self.ctrl, self.name, self.output_level, self.dt = ctrl, ctrl.name, ctrl.output_level, ctrl.dt

    def reset(self, reference_params, env_ids=None):
        self.ctrl.reset(reference_params, env_ids)

    def __call__(self, obs, ref):
        return self.ctrl(obs, ref)


@pytest.mark.slow
def test_circle_without_trajectory_extrapolates():
    """Taylor extrapolation of the reference over the horizon (circle, exact model): RMSE 1.3 mm measured,
    3.4× the 0.37 mm with the trajectory given (test_tracking_exact_model); bounds 0.8–5 mm."""
    true = QuadParams.large_quad(1)
    ctrl = make_controller("mpc", dt=DT)
    assert not hasattr(_NoTrajectory(ctrl), "set_trajectory")
    rec = fly(QuadSim(true, DT), _NoTrajectory(ctrl), make_trajectory("circle", 1), true, 4.0)
    rmse = float(metrics.position_rmse(rec.pos, rec.pos_des).max())
    assert 0.0008 < rmse < 0.005, rmse
    assert ctrl.trial_stats()["mpc_failures"].tolist() == [0]


@pytest.mark.slow
def test_l1mpc_beats_mpc_with_mass_error():
    """Reference mass 1.1 × true: the MPC's model is wrong (steady offset), L1 cancels the thrust mismatch."""
    _, _, r_mpc = _flight("mpc", "hover", duration=3.0, ref_mass_scale=1.1)
    _, _, r_l1 = _flight("l1mpc", "hover", duration=3.0, ref_mass_scale=1.1)
    assert float(r_l1) < 0.5 * float(r_mpc), (float(r_l1), float(r_mpc))


@pytest.mark.slow
def test_controller_warm_starts():
    """From a 0.6 m offset: the first (cold) solve needs more iterations than the later, warm-started ones,
    and fewer on average than re-solving cold every time."""
    start = (0.4, -0.3, 0.3)
    warm, _, _ = _flight("mpc", "hover", duration=2.0, start=start)
    cold, _, _ = _flight("mpc", "hover", duration=2.0, start=start, warm_start="cold")
    ws, cs = warm.solver_stats(), cold.solver_stats()
    assert float(ws["mean_iterations"][0]) < float(ws["first_iterations"][0])
    assert float(ws["mean_iterations"][0]) < float(cs["mean_iterations"][0])


@pytest.mark.slow
def test_workers_identical_to_serial():
    B = 4
    traj = make_trajectory("random", B, generator=torch.Generator().manual_seed(3), max_accel=25.0, max_rate=10.0)
    ser, rec1, _ = _flight("l1mpc", B=B, duration=1.0, traj=traj, workers=1)
    par, rec2, _ = _flight("l1mpc", B=B, duration=1.0, traj=traj, workers=2)
    try:
        assert len(par._workers) == 1 and par._workers[0].proc.is_alive()  # shards: this process + 1 worker
        assert torch.equal(rec1.command, rec2.command)
        for k in ("mpc_solves", "mpc_failures"):
            assert torch.equal(ser.trial_stats()[k], par.trial_stats()[k])
    finally:
        procs = [w.proc for w in par._workers]
        par.close()
    assert procs and not any(p.is_alive() for p in procs)
    # after close() the controller continues serially
    sim = QuadSim(QuadParams.large_quad(B), DT)
    sim.reset()
    rec3 = fly(sim, par, traj, QuadParams.large_quad(B), 0.1)
    assert torch.isfinite(rec3.command).all()
