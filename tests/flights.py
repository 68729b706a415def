"""Shared closed-loop flights for the controller tests (geo, geo-a, l1geo): one batch of six envs."""

import torch

from diffquad import Disturbances, QuadParams, QuadSim
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import FlatRef, make_trajectory

DT = 0.01
GEO_OFFSET = 1.0 / (0.75 * 16.0)  # geo's steady offset under 1 N: 1/(m kx) = 8.3 cm (asserted in test_geo.py)


def scenario_flight(controller, duration=6.0, dtype=torch.float32):
    """One batched flight of six envs: 0 hover, 1 hover + 1 N down, 2 hover + 1 N along +x, 3 a 1 m step in x
    (reference jumps to (1,0,0) and holds), 4 circle r = 2 m at 0.2 Hz, 5 the same circle with rotor 1 at 70 %
    effectiveness (true vehicle only)."""
    B = 6
    ref_params = QuadParams.large_quad(batch=B, dtype=dtype)
    eff = torch.ones(B, 4, dtype=dtype)
    eff[5, 0] = 0.7
    force = torch.zeros(B, 3, dtype=dtype)
    force[1, 2], force[2, 0] = -1.0, 1.0
    sim = QuadSim(ref_params.replace(motor_eff=eff), dt=DT, disturbances=Disturbances(force=force))
    hover = make_trajectory("hover", B, duration=duration, dtype=dtype)
    circle = make_trajectory("circle", B, duration=5.0, dtype=dtype)
    offset = torch.zeros(B, 3, dtype=dtype)
    offset[3, 0] = 1.0
    is_circle = torch.tensor([False, False, False, False, True, True])

    def traj(t):
        h, c = hover(t), circle(t)
        pick = {f: torch.where(is_circle.reshape(-1, *[1] * (getattr(h, f).dim() - 1)), getattr(c, f), getattr(h, f))
                for f in ("vel", "acc", "jerk", "snap", "yaw", "yaw_rate", "yaw_acc")}
        return FlatRef(pos=torch.where(is_circle[:, None], c.pos, h.pos + offset), **pick)

    return fly(sim, controller, traj, ref_params, duration)


def circle_rmse(rec, env):
    n = round(5.0 / DT) + 1
    e = rec.pos[:n, env] - rec.pos_des[:n, env]
    return float(e.pow(2).sum(-1).mean().sqrt())


def steady(rec, env, axis, last=0.5):
    """Mean error of `env` along `axis` over the last `last` seconds (the steady state)."""
    k = round(last / DT)
    return float((rec.pos[-k:, env, axis] - rec.pos_des[-k:, env, axis]).mean())


def assert_nominal_flights(rec):
    """The assertions every geometric-family controller meets on `scenario_flight`: no divergence, hover
    within 1 mm for 5 s, the 1 m step overshoots < 10 % and settles within 2 cm after 3 s, circle RMSE < 1 cm."""
    assert not rec.diverged.any()
    n5 = round(5.0 / DT) + 1
    assert float(rec.pos[:n5, 0].norm(dim=-1).max()) < 1e-3
    assert float(rec.pos[:, 3, 0].max()) < 1.10
    assert float((rec.pos[int(3.0 / DT):, 3] - torch.tensor([1.0, 0.0, 0.0])).norm(dim=-1).max()) < 0.02
    assert circle_rmse(rec, 4) < 0.01


def traced_period_flight(setup, field: str, periods: int = 30, scalarize: bool = False):
    """The flight `setup()` builds (a fresh (sim, controller, trajectory, reference) per call) flown twice:
    by the eager loop for `periods` control periods, and through the exported period (`period_graph`: the
    first period eager with its random draws recorded, the other `periods` − 1 by the `Runner` of its export,
    `scalarize`: on per-env components). Returns the eager recording, the traced flight's `field` of the state
    at every instant stacked [periods + 1, B, …], the draws' specs and the exported program."""
    from diffquad.control.allocation import Allocator
    from diffquad.evaluation import period_graph as pg
    from diffquad.evaluation import slots as sl

    sim, ctrl, traj, p = setup()
    ref = fly(sim, ctrl, traj, p, periods * sim.dt)
    sim, ctrl, traj, p = setup()
    seen = [getattr(sim.state, field)]
    with sim.traced_steps():
        ctrl.reset(p)
        roots = pg.roots_of(sim, ctrl, Allocator(p), traj(sim.t), None, None)
        specs = []
        with pg.record_draws(pg.generator_paths(roots, sl.walk(roots)), specs):
            pg.one_period(roots)
        seen.append(getattr(sim.state, field))
        roots["ref"] = traj(sim.t)
        ep, layout, _ = pg.trace(roots, specs, scalarize=scalarize)
        run = pg.Runner(roots, layout, pg.boxed(ep.module()))
        for _ in range(periods - 1):
            run.period(traj(sim.t))
            seen.append(getattr(sim.state, field))
    return ref, torch.stack(seen), specs, ep
