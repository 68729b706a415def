"""Trajectories: min-jerk boundary conditions, derivative consistency, feasibility resampling, seeding,
analytic references (smooth start, size, speed, exact derivatives), batching API."""

import math
import warnings

import pytest
import torch

from diffquad.core.constants import GRAVITY
from diffquad.trajectories import (
    TRAJECTORIES,
    Circle,
    Lemniscate,
    Primitive,
    RandomPrimitives,
    check_feasibility,
    make_trajectory,
    min_jerk_coeffs,
    min_jerk_eval,
    peak_thrust_and_rate,
    smooth_phase,
)

F64 = torch.float64


CHAINS = [("pos", "vel"), ("vel", "acc"), ("acc", "jerk"), ("jerk", "snap"), ("yaw", "yaw_rate"),
          ("yaw_rate", "yaw_acc")]


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def fd_check(traj, t0=0.05, t1=None, n=40, h=1e-4):
    """Central differences of each FlatRef field against the next derivative (float64)."""
    t1 = traj.duration - 0.05 if t1 is None else t1
    ts = torch.linspace(t0, t1, n, dtype=F64)
    for t in ts:
        tt = torch.full((traj.batch_size,), float(t), dtype=F64)
        lo, mid, hi = traj(tt - h), traj(tt), traj(tt + h)
        for f, d in CHAINS:
            fd = (getattr(hi, f) - getattr(lo, f)) / (2 * h)
            scale = 1.0 + getattr(mid, d).abs().max()
            torch.testing.assert_close(fd, getattr(mid, d), atol=1e-5 * scale, rtol=0, msg=f"{f}->{d} t={t}")


def test_min_jerk_boundary_conditions():
    g = gen(1)
    B = 64
    p0, v0, a0, pf, vf, af = (torch.randn(B, 3, generator=g, dtype=F64) for _ in range(6))
    T = 0.5 + torch.rand(B, generator=g, dtype=F64) * 2
    coeffs = min_jerk_coeffs(p0, v0, a0, pf, vf, af, T)
    s = min_jerk_eval(p0, v0, a0, *coeffs, torch.zeros(B, dtype=F64))
    e = min_jerk_eval(p0, v0, a0, *coeffs, T)
    for got, want in zip(s[:3] + e[:3], (p0, v0, a0, pf, vf, af)):
        torch.testing.assert_close(got, want, atol=1e-9, rtol=0)


def test_min_jerk_rest_to_rest_known_values():
    # Rest-to-rest unit step in T = 1: p = 10t³ − 15t⁴ + 6t⁵, peak velocity 15/8 at t = 1/2.
    z = torch.zeros(1, 1, dtype=F64)
    coeffs = min_jerk_coeffs(z, z, z, z + 1, z, z, torch.ones(1, dtype=F64))
    p, v, a, _, _ = min_jerk_eval(z, z, z, *coeffs, torch.full((1,), 0.5, dtype=F64))
    assert p.item() == pytest.approx(0.5, abs=1e-12)
    assert v.item() == pytest.approx(15 / 8, abs=1e-12)
    assert a.item() == pytest.approx(0.0, abs=1e-12)
    assert [c.item() for c in coeffs] == pytest.approx([720.0, -360.0, 60.0], abs=1e-9)


@pytest.mark.parametrize("name", ["random", "primitive"])
def test_sampled_starts_at_rest_and_derivatives_consistent(name):
    opts = {"random_yaw": True} if name == "random" else {}
    traj = make_trajectory(name, 8, generator=gen(3), dtype=F64, **opts)
    r = traj(0.0)
    for f in ("pos", "vel", "acc"):
        assert getattr(r, f).abs().max() < 1e-12
    if name == "primitive":
        fd_check(traj)
        return
    # per env, central differences at instants ≥ 1 ms away from the junctions (jerk/snap jump there)
    h = 1e-5
    for i in range(8):
        sub = traj[i]
        junctions = traj.starts[i, 1 : int(traj.n_seg[i])]
        ts = torch.linspace(0.05, traj.duration - 0.05, 60, dtype=F64)
        ts = ts[(ts[:, None] - junctions[None]).abs().amin(-1) > 1e-3]
        for t in ts:
            lo, mid, hi = sub(t - h), sub(t), sub(t + h)
            for f, d in CHAINS:
                fd = (getattr(hi, f) - getattr(lo, f)) / (2 * h)
                want = getattr(mid, d)
                torch.testing.assert_close(fd, want, atol=1e-4 * (1 + want.abs().max()), rtol=0)


def test_random_primitives_junction_continuity_and_coverage():
    traj = RandomPrimitives(32, generator=gen(4), dtype=F64, random_yaw=True)
    K = traj.coef.shape[1]
    assert (traj.n_seg >= 2).all() and (traj.n_seg <= K).all()
    # segments exactly cover [0, duration]
    last = traj.n_seg - 1
    end = traj.starts.gather(1, last[:, None]) + traj.T.gather(1, last[:, None])
    torch.testing.assert_close(end.squeeze(1), torch.full((32,), 5.0, dtype=F64), atol=1e-12, rtol=0)
    # each segment evaluated at its local end equals the next segment's start state
    pos, vel, acc, _, _ = min_jerk_eval(traj.p0, traj.v0, traj.a0, traj.alpha, traj.beta, traj.gamma, traj.T)
    for got, nxt in ((pos, traj.p0), (vel, traj.v0), (acc, traj.a0)):
        torch.testing.assert_close(got[:, :-1], nxt[:, 1:], atol=1e-9, rtol=0)
    y0, ya_, yb_, yg_ = (x.unsqueeze(-1) for x in (traj.y0, traj.y_alpha, traj.y_beta, traj.y_gamma))
    zero = torch.zeros_like(y0)
    yaw, yr, ya, _, _ = min_jerk_eval(y0, zero, zero, ya_, yb_, yg_, traj.T)
    torch.testing.assert_close(yaw[:, :-1], y0[:, 1:], atol=1e-9, rtol=0)
    assert yr.abs().max() < 1e-9 and ya.abs().max() < 1e-9
    # the global evaluation is continuous across junctions
    for k in range(1, int(traj.n_seg.min())):
        tj = traj.starts[:, k]
        a, b = traj(tj - 1e-9), traj(tj + 1e-9)
        for f in ("pos", "vel", "acc", "yaw"):
            torch.testing.assert_close(getattr(a, f), getattr(b, f), atol=1e-6, rtol=0)
    # ends at rest and holds
    r_end, r_after = traj(5.0), traj(7.0)
    assert r_end.vel.abs().max() < 1e-9 and r_end.acc.abs().max() < 1e-9
    torch.testing.assert_close(r_after.pos, r_end.pos)
    for f in ("vel", "acc", "jerk", "snap", "yaw_rate", "yaw_acc"):
        assert getattr(r_after, f).abs().max() == 0


def test_random_yaw_rate_bounded():
    traj = RandomPrimitives(64, generator=gen(5), dtype=F64, random_yaw=True, max_yaw_rate=0.7)
    ts = torch.linspace(0, 5, 501, dtype=F64)[:, None].expand(-1, 64)
    r = traj._eval(ts)
    assert r.yaw_rate.abs().max() <= 0.7 + 1e-9
    assert r.yaw_rate.abs().max() > 0.3  # not trivially zero
    assert RandomPrimitives(4, generator=gen(5))(2.0).yaw.abs().max() == 0  # default: yaw ≡ 0


def test_seeding():
    for name in ("random", "primitive"):
        a = make_trajectory(name, 16, generator=gen(7))
        b = make_trajectory(name, 16, generator=gen(7))
        c = make_trajectory(name, 16, generator=gen(8))
        t = torch.linspace(0, 5, 16)
        assert torch.equal(a(t).pos, b(t).pos) and torch.equal(a(t).jerk, b(t).jerk)
        assert not torch.allclose(a(t).pos, c(t).pos)
        assert not torch.allclose(a(t).pos[0], a(t).pos[1])  # envs differ


def test_feasibility_rejects_and_resamples():
    B, lim = 256, 16.0
    free = RandomPrimitives(B, generator=gen(11), dtype=F64, max_tilt_deg=None)
    f_free, _ = peak_thrust_and_rate(free)
    bad = f_free > lim
    assert bad.any() and (~bad).any()  # some sampled primitives exceed the thrust limit, some don't
    assert not check_feasibility(free, max_accel=lim)[bad].any()
    cons = RandomPrimitives(B, generator=gen(11), dtype=F64, max_accel=lim, max_tilt_deg=None)
    f_cons, _ = peak_thrust_and_rate(cons, dt=0.002)
    assert (f_cons <= lim + 1e-3).all()
    # only the failing envs were resampled (same first draw)
    assert torch.equal(cons.coef[~bad], free.coef[~bad])
    assert not torch.isclose(cons.coef[bad], free.coef[bad]).all(-1).all(-1).any()
    # per-env [B] limits and a body-rate limit
    lims = torch.where(torch.arange(B) % 2 == 0, 18.0, 25.0)
    cons2 = RandomPrimitives(B, generator=gen(11), dtype=F64, max_accel=lims, max_rate=12.0)
    f2, w2 = peak_thrust_and_rate(cons2)
    assert (f2 <= lims).all() and (w2 <= 12.0).all()
    # a single hand-made primitive that needs more thrust than allowed is flagged
    p = Primitive(1, generator=gen(0), dtype=F64)
    f_p, _ = peak_thrust_and_rate(p)
    assert not check_feasibility(p, max_accel=float(f_p) - 0.1).any()
    assert check_feasibility(p, max_accel=float(f_p) + 0.1).all()


def test_feasibility_impossible_raises():
    with pytest.raises(ValueError, match="max_accel"):
        make_trajectory("random", 4, generator=gen(0), max_accel=GRAVITY - 0.5)
    with pytest.raises(RuntimeError, match="infeasible"):
        make_trajectory("primitive", 4, generator=gen(0), max_accel=GRAVITY + 0.01, max_resample=3)


def test_circle():
    traj = Circle(3, dtype=F64)
    r0 = traj(0.0)
    assert r0.pos.abs().max() < 1e-12 and r0.vel.abs().max() < 1e-12 and r0.acc.abs().max() < 1e-12
    ts = torch.linspace(0, 5, 201, dtype=F64)[:, None].expand(-1, 3)
    r = traj._eval(ts)
    centre = torch.tensor([-2.0, 0.0, 0.0], dtype=F64)
    torch.testing.assert_close(torch.linalg.vector_norm(r.pos - centre, dim=-1), torch.full_like(ts, 2.0))
    assert r.pos[..., 2].abs().max() == 0
    steady = ts[:, 0] > traj.ramp_time
    speed = torch.linalg.vector_norm(r.vel, dim=-1)[steady]
    torch.testing.assert_close(speed, torch.full_like(speed, 2 * math.pi * 0.2 * 2.0))
    # 0.2 Hz: in steady state the phase advances 2π·0.2 rad/s
    ang = torch.atan2(r.pos[..., 1], r.pos[..., 0] + 2.0)[:, 0]
    omega = torch.diff(_unwrap(ang)) / (ts[1, 0] - ts[0, 0])
    torch.testing.assert_close(omega[steady[1:]], torch.full_like(omega[steady[1:]], 2 * math.pi * 0.2))
    fd_check(traj, t0=0.02, n=60)


def _unwrap(a):
    d = torch.diff(a)
    d = torch.remainder(d + math.pi, 2 * math.pi) - math.pi
    return torch.cat((a[:1], a[0] + torch.cumsum(d, 0)))


def test_lemniscate():
    traj = Lemniscate(2, dtype=F64)
    r0 = traj(0.0)
    assert r0.pos.abs().max() < 1e-12 and r0.vel.abs().max() < 1e-12 and r0.jerk.abs().max() < 1e-12
    ts = torch.linspace(0, 20, 2001, dtype=F64)[:, None].expand(-1, 2)
    r = traj._eval(ts)
    assert r.pos[..., 0].max() == pytest.approx(2.0, abs=1e-3)
    assert r.pos[..., 1].min() == pytest.approx(-1.0, abs=1e-3)
    fd_check(traj, t0=0.02, n=60)


def test_smooth_phase_is_c4_at_ramp_end():
    Tr = 1.5
    t = torch.tensor([Tr - 1e-9, Tr + 1e-9], dtype=F64)
    s = smooth_phase(t, Tr)
    for x, want in zip(s[1:], (1.0, 0.0, 0.0, 0.0)):
        torch.testing.assert_close(x, torch.full_like(x, want), atol=1e-6, rtol=0)
    torch.testing.assert_close(s[0][0], s[0][1], atol=1e-8, rtol=0)


def test_hover_and_factory():
    assert set(TRAJECTORIES) == {"random", "chain", "primitive", "circle", "hover", "lemniscate"}
    for name in TRAJECTORIES:
        traj = make_trajectory(name, 5, generator=gen(0))
        r = traj(torch.linspace(0, 6, 5))
        assert r.pos.shape == (5, 3) and r.snap.shape == (5, 3) and r.yaw.shape == (5,)
        assert r.pos.dtype == torch.float32 and torch.isfinite(r.pos).all()
        assert traj.duration == 5.0 and traj.batch_size == 5
        sub = traj[torch.tensor([0, 3])]
        assert sub.batch_size == 2
        torch.testing.assert_close(sub(1.2).pos, traj(1.2).pos[[0, 3]])
        assert traj.to(dtype=F64)(1.0).pos.dtype == F64
    h = make_trajectory("hover", 2)(3.0)
    assert h.pos.abs().max() == 0 and h.acc.abs().max() == 0
    with pytest.raises(ValueError, match="bogus.*random"):
        make_trajectory("bogus", 2)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        make_trajectory("circle", 2, max_accel=10.0)
    assert any("exceeds" in str(x.message) for x in w)
    # per-env time and bool-mask subset
    traj = make_trajectory("random", 4, generator=gen(2), dtype=F64)
    t = torch.tensor([0.5, 1.0, 2.0, 3.0], dtype=F64)
    r = traj(t)
    for i in range(4):
        torch.testing.assert_close(traj[i](float(t[i])).pos[0], r.pos[i])
    assert traj[torch.tensor([True, False, True, False])].batch_size == 2


def test_random_defaults_stay_within_the_tilt_limit():
    """Every default chain keeps the thrust axis within 45° of vertical (never inverted flight)."""
    import math

    from diffquad.trajectories.base import peak_demands

    traj = RandomPrimitives(256, generator=gen(21), dtype=F64)
    _, _, tilt = peak_demands(traj, dt=0.005)
    assert tilt.max().item() <= math.radians(45.0) + 1e-3
    free = RandomPrimitives(256, generator=gen(21), dtype=F64, max_tilt_deg=None)
    assert peak_demands(free, dt=0.005)[2].max().item() > math.radians(45.0)  # the check is doing work
