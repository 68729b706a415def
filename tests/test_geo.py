"""`geo` (Lee et al. 2010) in closed loop with QuadSim: hover, step, circle, constant force, batching, dtypes and
the gradient of a tracking loss w.r.t. the gains (checked against central finite differences)."""

import pytest
import torch
from flights import DT, circle_rmse, scenario_flight

from classical.geo import GeoController, GeoGains, OuterLoop, ThrustMomentLimiter
from diffquad import QuadParams, QuadSim, QuadState
from diffquad.control.controller import THRUST_MOMENTS, Observation
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import FlatRef, make_trajectory

MASS, KX = 0.75, 16.0  # large_quad mass and the default position gain: geo's offset under 1 N is 1/(m kx)


def check_common(rec):
    """Hover, step and circle requirements shared by geo, geo-a and l1geo; returns the circle RMSE."""
    assert not rec.diverged.any()
    n5 = round(5.0 / DT) + 1
    assert float(rec.pos[:n5, 0].norm(dim=-1).max()) < 1e-3  # hover within 1 mm for 5 s
    x = rec.pos[:, 3, 0]
    assert float(x.max()) < 1.0 + 0.10  # step: overshoot < 10 %
    after = round(3.0 / DT)
    assert float((rec.pos[after:, 3] - torch.tensor([1.0, 0.0, 0.0])).norm(dim=-1).max()) < 0.02  # settled
    rmse = circle_rmse(rec, 4)
    assert rmse < 0.1
    return rmse


def steady(rec, env, axis, last=0.5):
    k = round(last / DT)
    return float((rec.pos[-k:, env, axis] - rec.pos_des[-k:, env, axis]).mean())


@pytest.fixture(scope="module")
def geo_rec():
    return scenario_flight(GeoController())


def test_geo_scenarios(geo_rec):
    rmse = check_common(geo_rec)
    assert rmse < 0.01  # ~0.5 mm with the default gains
    # no integrator: a constant force leaves an offset F / (m kx) (here 8.3 cm) in its direction
    z_err, x_err = steady(geo_rec, 1, 2), steady(geo_rec, 2, 0)
    assert z_err == pytest.approx(-1.0 / (MASS * KX), rel=0.05)
    assert x_err == pytest.approx(1.0 / (MASS * KX), rel=0.05)
    assert circle_rmse(geo_rec, 5) > 2 * circle_rmse(geo_rec, 4)  # the weak rotor hurts geo


def _obs(state, t=None):
    B = state.batch_size
    z = torch.zeros(B, 3, dtype=state.dtype)
    return Observation(state=state, specific_force=z, rotor_speeds=state.rotor,
                       t=torch.zeros(B, dtype=state.dtype) if t is None else t)


def _random_state(B, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = QuadParams.large_quad(batch=B, dtype=dtype)
    q = torch.randn(B, 4, generator=g, dtype=torch.float64) * torch.tensor([1.0, 0.2, 0.2, 0.5], dtype=torch.float64)
    q[:, 0] += 3.0
    q = (q / q.norm(dim=-1, keepdim=True)).to(dtype)
    r = lambda s: (torch.randn(B, 3, generator=g, dtype=torch.float64) * s).to(dtype)
    return p, QuadState(pos=r(0.5), vel=r(1.0), quat=q, omega=r(1.0), rotor=p.hover_rotor_speeds())


def _circle_ref(B, dtype, t=1.7):
    return make_trajectory("circle", B, duration=5.0, dtype=dtype)(torch.full((B,), t, dtype=dtype))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_api_shapes_dtypes_and_batch_independence(dtype):
    B = 5
    p, state = _random_state(B, dtype)
    ref = _circle_ref(B, dtype)
    c = GeoController(dtype=dtype)
    assert c.name == "geo" and c.output_level == THRUST_MOMENTS and c.dt == DT
    c.reset(p)
    obs = _obs(state)
    outer = c.outer_loop(obs, ref)
    assert isinstance(outer, OuterLoop)
    shapes = {"thrust": (B,), "R_des": (B, 3, 3), "omega_des": (B, 3), "omega_dot_des": (B, 3), "acc_cmd": (B, 3)}
    for name, shape in shapes.items():
        v = getattr(outer, name)
        assert tuple(v.shape) == shape and v.dtype == dtype, name
    cmd = c(obs, ref)
    assert cmd.thrust.shape == (B,) and cmd.moments.shape == (B, 3) and cmd.moments.dtype == dtype
    # env i's command depends on env i only
    for i in (0, 3):
        ci = GeoController(dtype=dtype)
        ci.reset(p[[i]])
        sub = ci(_obs(state[[i]]), FlatRef(**{k: v[[i]] for k, v in vars(ref).items()}))
        tol = {"rtol": 1e-4, "atol": 1e-5} if dtype == torch.float32 else {"rtol": 1e-10, "atol": 1e-12}
        assert torch.allclose(sub.thrust, cmd.thrust[[i]], **tol)
        assert torch.allclose(sub.moments, cmd.moments[[i]], **tol)
    # extra force enters the desired force; acc_cmd is F_des / m
    extra = torch.tensor([0.3, -0.2, 0.5], dtype=dtype).expand(B, 3)
    outer2 = c.outer_loop(obs, ref, extra_force=extra)
    assert torch.allclose((outer2.acc_cmd - outer.acc_cmd) * p.mass[:, None], extra, atol=1e-5)


def test_outer_loop_on_reference_is_flatness_and_moment_is_feedforward():
    """With zero tracking error the commanded attitude, rates and moment are the flat ones."""
    dtype = torch.float64
    B = 3
    p = QuadParams.large_quad(batch=B, dtype=dtype)
    ref = _circle_ref(B, dtype, t=2.3)
    c = GeoController(dtype=dtype, drag_feedforward=False)
    c.reset(p)
    from diffquad.control.flatness import flat_ref
    from diffquad.core.rotation import rotmat_to_quat

    flat = flat_ref(ref, mass=p.mass)
    state = QuadState(pos=ref.pos, vel=ref.vel, quat=rotmat_to_quat(flat.R), omega=flat.omega,
                      rotor=p.hover_rotor_speeds())
    outer = c.outer_loop(_obs(state), ref)
    assert torch.allclose(outer.R_des, flat.R, atol=1e-12)
    assert torch.allclose(outer.omega_des, flat.omega, atol=1e-12)
    assert torch.allclose(outer.thrust, flat.thrust, atol=1e-12)
    M = c.attitude_moments(_obs(state), outer)
    J = p.inertia
    w = flat.omega
    expected = (J @ flat.omega_dot[..., None])[..., 0] + torch.linalg.cross(w, (J @ w[..., None])[..., 0], dim=-1)
    assert torch.allclose(M, expected, atol=1e-12)


def test_limiter_keeps_rotors_in_bounds_and_leaves_feasible_commands():
    B = 64
    p = QuadParams.large_quad(batch=B)
    lim = ThrustMomentLimiter(p)
    g = torch.Generator().manual_seed(1)
    f = torch.rand(B, generator=g) * 40.0
    M = (torch.rand(B, 3, generator=g) - 0.5) * torch.tensor([4.0, 4.0, 0.6])
    f2, M2 = lim(f, M)
    u = torch.linalg.solve(p.allocation_matrix(), torch.cat((f2[:, None], M2), -1)[..., None])[..., 0]
    u_max = p.k_thrust[:, None] * p.omega_max[:, None] ** 2
    assert bool((u >= -1e-6).all()) and bool((u <= u_max + 1e-6).all())
    # a feasible command passes unchanged
    f0 = torch.full((B,), 7.0)
    M0 = torch.tensor([0.05, -0.05, 0.01]).expand(B, 3)
    f1, M1 = lim(f0, M0)
    assert torch.equal(f1, f0) and torch.allclose(M1, M0)


def test_gradient_matches_finite_differences():
    """d(2-s tracking loss)/d(gains) through QuadSim + fly, float64, vs central differences (all 12 gains; the
    perturbed gain sets fly as one batch with per-env gains)."""
    f64 = torch.float64

    def losses(gains, B):
        p = QuadParams.large_quad(batch=B, dtype=f64)
        sim = QuadSim(p, dt=DT)
        sim.reset(state=QuadState.hover(p, pos=torch.tensor([0.2, -0.1, 0.1], dtype=f64)))
        traj = make_trajectory("circle", B, duration=5.0, dtype=f64)
        rec = fly(sim, GeoController(gains, dtype=f64), traj, p, 2.0)
        return (rec.pos - rec.pos_des).pow(2).sum(-1).mean(0)  # [B]

    g = GeoGains().to(dtype=f64).requires_grad_()
    loss = losses(g, 1).sum()
    loss.backward()
    names = ("kx", "kv", "kR", "kw")
    grad = torch.cat([getattr(g, n).grad for n in names])
    assert bool(torch.isfinite(grad).all())
    base = torch.cat([getattr(g, n).detach() for n in names])
    K = base.numel()
    h = 1e-4 * base
    P = torch.cat((torch.diag(h), -torch.diag(h))) + base
    Lp = losses(GeoGains(**{n: P[:, 3 * i:3 * i + 3] for i, n in enumerate(names)}), 2 * K).detach()
    fd = (Lp[:K] - Lp[K:]) / (2 * h)
    assert torch.allclose(grad, fd, rtol=1e-4, atol=1e-4 * float(fd.abs().max()) * 1e-3)
    assert float(((grad - fd).abs() / fd.abs()).max()) < 1e-4
