"""Physics checks of the right-hand side and the integrator against independent computations."""

import math

import numpy as np
import pytest
import torch

from diffquad import GRAVITY, QuadParams, QuadState, attach_point_mass, rollout, step, vehicle_model
from diffquad.core.dynamics import body_wrench, derivatives
from diffquad.core.rotation import quat_from_axis_angle, quat_to_rotmat
from diffquad.core.sim import QuadSim
from diffquad.core.vehicles import PRESETS

F64 = torch.float64


def zeros3(B):
    return torch.zeros(B, 3, dtype=F64)


def rhs(p, s, cmd=None, wind=None, force=None, torque=None):
    B = p.batch_size
    cmd = s.rotor if cmd is None else cmd
    return derivatives(vehicle_model(p), *s.as_tuple(), cmd, zeros3(B) if wind is None else wind,
                       zeros3(B) if force is None else force, zeros3(B) if torque is None else torque)


def random_state(B, gen, p):
    q = torch.randn(B, 4, generator=gen, dtype=F64)
    q = q / q.norm(dim=-1, keepdim=True)
    return QuadState(
        pos=torch.randn(B, 3, generator=gen, dtype=F64),
        vel=torch.randn(B, 3, generator=gen, dtype=F64),
        quat=q,
        omega=torch.randn(B, 3, generator=gen, dtype=F64),
        rotor=p.hover_rotor_speeds() * (1 + 0.2 * torch.rand(B, 4, generator=gen, dtype=F64)),
    )


@pytest.mark.parametrize("name", list(PRESETS))
def test_hover_rotor_speed_gives_zero_acceleration(name):
    p = QuadParams.preset(name, batch=2, dtype=F64)
    d = rhs(p, QuadState.hover(p))
    torch.testing.assert_close(d.vel, zeros3(2), atol=1e-12, rtol=0)
    torch.testing.assert_close(d.omega, zeros3(2), atol=1e-10, rtol=0)
    torch.testing.assert_close(d.rotor, torch.zeros(2, 4, dtype=F64), atol=1e-9, rtol=0)


def test_free_fall_is_g_t2_over_2():
    p = QuadParams.large_quad(dtype=F64).replace(drag=zeros3(1))
    s0 = QuadState.hover(p)
    s0 = QuadState(pos=s0.pos, vel=s0.vel, quat=s0.quat, omega=s0.omega, rotor=torch.zeros(1, 4, dtype=F64))
    traj = rollout(p, s0, torch.zeros(100, 1, 4, dtype=F64), dt=0.01)
    t = torch.arange(101, dtype=F64) * 0.01
    torch.testing.assert_close(traj.pos[:, 0, 2], -0.5 * GRAVITY * t**2, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(traj.vel[:, 0, 2], -GRAVITY * t, rtol=1e-12, atol=1e-12)


def test_free_fall_with_linear_drag_matches_exponential():
    """ż = v, v̇ = −g − (k_d/m) v: v(t) = −g τ (1 − e^{−t/τ}), τ = m / k_d (level attitude, still air)."""
    p = QuadParams.large_quad(dtype=F64)
    s0 = QuadState.hover(p)
    s0 = QuadState(pos=s0.pos, vel=s0.vel, quat=s0.quat, omega=s0.omega, rotor=torch.zeros(1, 4, dtype=F64))
    traj = rollout(p, s0, torch.zeros(100, 1, 4, dtype=F64), dt=0.01, substeps=4)
    tau = 0.75 / 0.62
    t = torch.arange(101, dtype=F64) * 0.01
    v = -GRAVITY * tau * (1 - torch.exp(-t / tau))
    z = -GRAVITY * tau * (t - tau * (1 - torch.exp(-t / tau)))
    torch.testing.assert_close(traj.vel[:, 0, 2], v, rtol=1e-9, atol=1e-11)
    torch.testing.assert_close(traj.pos[:, 0, 2], z, rtol=1e-9, atol=1e-11)


def test_torque_free_spin_conserves_angular_momentum():
    """Rotors off, no aerodynamic moment: L_world = R J Ω is constant (float64, 1e-9 relative over 1 s)."""
    p = QuadParams.large_quad(batch=3, dtype=F64)
    gen = torch.Generator().manual_seed(1)
    s = random_state(3, gen, p)
    s = QuadState(pos=s.pos, vel=s.vel, quat=s.quat, omega=3 * s.omega, rotor=torch.zeros(3, 4, dtype=F64))
    L0 = (quat_to_rotmat(s.quat) @ (p.inertia @ s.omega[..., None]))[..., 0]
    traj = rollout(p, s, torch.zeros(100, 3, 4, dtype=F64), dt=0.01, substeps=10)
    R = quat_to_rotmat(traj.quat[-1])
    L1 = (R @ (p.inertia @ traj.omega[-1][..., None]))[..., 0]
    rel = (L1 - L0).norm(dim=-1) / L0.norm(dim=-1)
    assert rel.max().item() < 1e-9
    # and the rotational kinetic energy too
    E0 = (s.omega * (p.inertia @ s.omega[..., None])[..., 0]).sum(-1)
    E1 = (traj.omega[-1] * (p.inertia @ traj.omega[-1][..., None])[..., 0]).sum(-1)
    assert ((E1 - E0).abs() / E0).max().item() < 1e-9


def test_motor_step_response_is_first_order():
    p = QuadParams.large_quad(dtype=F64)
    s0 = QuadState.hover(p)
    w0 = s0.rotor[0, 0].item()
    cmd = torch.full((50, 1, 4), w0 + 150.0, dtype=F64)
    traj = rollout(p, s0, cmd, dt=0.001, substeps=2)
    t = torch.arange(51, dtype=F64) * 0.001
    expect = w0 + 150.0 * (1 - torch.exp(-t / 0.01))
    torch.testing.assert_close(traj.rotor[:, 0, 0], expect, rtol=0, atol=150 * 1e-7)


def test_command_is_clipped_not_the_motor_state():
    p = QuadParams.large_quad(dtype=F64)
    s0 = QuadState.hover(p)
    s1 = step(p, s0, torch.full((1, 4), 5000.0, dtype=F64), dt=0.01, substeps=10)
    w0 = s0.rotor[0, 0].item()
    expect = 1000.0 + (w0 - 1000.0) * math.exp(-1.0)
    assert s1.rotor[0, 0].item() == pytest.approx(expect, rel=1e-6)


def test_rk4_error_shrinks_16x_when_step_halves():
    p = QuadParams.large_quad(batch=4, dtype=F64)
    gen = torch.Generator().manual_seed(3)
    s0 = random_state(4, gen, p)
    cmd = p.hover_rotor_speeds() * (1 + 0.3 * torch.rand(10, 4, 4, generator=gen, dtype=F64))
    ref = rollout(p, s0, cmd, dt=0.01, substeps=64)
    errs = []
    for n in (2, 4, 8):
        out = rollout(p, s0, cmd, dt=0.01, substeps=n)
        errs.append((out.flat()[-1] - ref.flat()[-1]).abs().max().item())
    r1, r2 = errs[0] / errs[1], errs[1] / errs[2]
    assert 13 < r1 < 20 and 14 < r2 < 18, errs


def test_planar_drag_in_steady_wind_is_kd_v_rel():
    p = QuadParams.large_quad(dtype=F64)
    s = QuadState.hover(p)
    wind = torch.tensor([[3.0, -1.0, 0.5]], dtype=F64)
    d = rhs(p, s, wind=wind)
    torch.testing.assert_close(d.vel, 0.62 * wind / 0.75, rtol=1e-12, atol=1e-12)
    # rotated body: the drag is applied in body axes, R diag(k) Rᵀ (v_w): for equal k it is frame independent
    yawed = quat_from_axis_angle(torch.tensor([[0.0, 0.0, 1.0]], dtype=F64), torch.tensor([0.7], dtype=F64))
    s2 = QuadState(pos=s.pos, vel=s.vel, quat=yawed, omega=s.omega, rotor=s.rotor)
    torch.testing.assert_close(rhs(p, s2, wind=wind).vel, 0.62 * wind / 0.75, rtol=1e-12, atol=1e-12)


def test_planar_lift_term_k_h():
    p = QuadParams.large_quad(dtype=F64).replace(k_h=torch.tensor([0.05], dtype=F64))
    s = QuadState.hover(p)
    wind = torch.tensor([[2.0, 1.0, 0.0]], dtype=F64)
    d = rhs(p, s, wind=wind)
    assert d.vel[0, 2].item() == pytest.approx(0.05 * 5.0 / 0.75, rel=1e-12)


def rotorpy_wrench_numpy(rp, body_rates, rotor_speeds, airspeed):
    """RotorPy's `Multirotor.compute_body_wrench` equations (Folk et al. 2023, eqs. 8–9), typed in
    independently with numpy: rp has rotor_pos [4,3], k_eta, k_m, k_d, k_z, k_h, k_flap, c_D [3], dirs [4]."""
    F = np.zeros(3)
    M = np.zeros(3)
    for i in range(4):
        r = rp["rotor_pos"][i]
        v = airspeed + np.cross(body_rates, r)
        w = rotor_speeds[i]
        T = np.array([0, 0, rp["k_eta"] * w**2 + rp["k_h"] * (v[0] ** 2 + v[1] ** 2)])
        H = -w * np.array([rp["k_d"], rp["k_d"], rp["k_z"]]) * v
        M_flap = -rp["k_flap"] * w * np.cross(v, [0, 0, 1])
        F += T + H
        M += np.cross(r, T + H) + M_flap + np.array([0, 0, rp["dirs"][i] * rp["k_m"] * w**2])
    F += -np.linalg.norm(airspeed) * rp["c_D"] * airspeed
    return F, M


def test_rotor_aero_terms_match_rotorpy_formulas():
    """Rotor drag, flapping, parasitic drag and translational lift vs RotorPy's equations at random states."""
    p = QuadParams.hummingbird(batch=5, dtype=F64).replace(k_flap=torch.full((5,), 2e-4, dtype=F64))
    gen = torch.Generator().manual_seed(7)
    omega = torch.randn(5, 3, generator=gen, dtype=F64)
    rotor = 300 + 900 * torch.rand(5, 4, generator=gen, dtype=F64)
    air = 4 * torch.randn(5, 3, generator=gen, dtype=F64)
    F, M = body_wrench(vehicle_model(p), omega, rotor, air)
    v = PRESETS["hummingbird"]
    d = v["arm_length"] / math.sqrt(2)
    rp = dict(
        rotor_pos=np.array([[d, d, 0], [d, -d, 0], [-d, -d, 0], [-d, d, 0]]), k_eta=v["k_thrust"],
        k_m=v["k_torque"], k_d=v["rotor_drag"][0], k_z=v["rotor_drag"][2], k_h=v["rotor_lift"], k_flap=2e-4,
        c_D=np.array(v["drag_quad"]), dirs=[1, -1, 1, -1],
    )
    for b in range(5):
        Fr, Mr = rotorpy_wrench_numpy(rp, omega[b].numpy(), rotor[b].numpy(), air[b].numpy())
        np.testing.assert_allclose(F[b].numpy(), Fr, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(M[b].numpy(), Mr, rtol=1e-10, atol=1e-12)


def test_rotor_aero_terms_match_installed_rotorpy():
    """Same check against RotorPy 3.0.0 itself (in the `dev` extra)."""
    from rotorpy.vehicles import hummingbird_params as hb
    from rotorpy.vehicles import multirotor

    qp = dict(hb.quad_params)
    qp["k_flap"] = 2e-4
    vehicle = multirotor.Multirotor(qp, aero=True)
    p = QuadParams.hummingbird(dtype=F64).replace(k_flap=torch.tensor([2e-4], dtype=F64))
    gen = torch.Generator().manual_seed(8)
    for _ in range(4):
        omega = torch.randn(1, 3, generator=gen, dtype=F64)
        rotor = 300 + 900 * torch.rand(1, 4, generator=gen, dtype=F64)
        air = 4 * torch.randn(1, 3, generator=gen, dtype=F64)
        F, M = body_wrench(vehicle_model(p), omega, rotor, air)
        Fr, Mr = vehicle.compute_body_wrench(omega[0].numpy(), rotor[0].numpy(), air[0].numpy())
        np.testing.assert_allclose(F[0].numpy(), Fr, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(M[0].numpy(), Mr, rtol=1e-9, atol=1e-12)


def test_trajectory_matches_rotorpy_multirotor():
    """One second of open-loop flight, QuadSim (float64) against RotorPy 3.0.0's `Multirotor.step` (aero on,
    first-order motors, DOP853 at rtol 1e-12: the reference ODE solution): RotorPy's Hummingbird with flapping,
    starting at 1.1 m/s and 0.23 rad/s, fed the same rotor-speed command sequence (hover ± 3 % sinusoids per
    rotor, the vehicle tumbles and travels 4.5 m). Positions agree to 1e-7 m with the default 4 RK4 substeps
    (measured 3.8e-8 m) and to 5e-9 m with 8 (2.1e-9 m): the error falls 16× per halving, RK4's h⁴, so the two
    integrate the same equations; attitudes agree to 5e-7 (measured 2.1e-7), rotor speeds to 1e-2 rad/s (2.7e-3)."""
    from rotorpy.vehicles import hummingbird_params as hb
    from rotorpy.vehicles import multirotor

    qp = {**hb.quad_params, "k_flap": 2e-4}
    p = QuadParams.hummingbird(dtype=F64).replace(k_flap=torch.tensor([2e-4], dtype=F64))
    w_h = p.hover_rotor_speeds()[0].numpy()
    T, dt = 100, 0.01
    t = np.arange(T)[:, None] * dt
    cmd = w_h * (1 + 0.03 * np.sin(2 * np.pi * t * np.array([1.0, 1.3, 0.7, 1.1]) + np.arange(4)))
    v0, w0 = np.array([1.0, -0.5, 0.3]), np.array([0.1, -0.2, 0.05])
    s = {"x": np.zeros(3), "v": v0, "q": np.array([0.0, 0.0, 0.0, 1.0]), "w": w0, "wind": np.zeros(3),
         "rotor_speeds": w_h.copy()}
    vehicle = multirotor.Multirotor(qp, initial_state=s, aero=True,
                                    integrator_kwargs={"method": "DOP853", "rtol": 1e-12, "atol": 1e-13})
    ref = []
    for k in range(T):
        s = vehicle.step(s, {"cmd_motor_speeds": cmd[k]}, dt)
        ref.append(np.concatenate([s["x"], s["q"][[3, 0, 1, 2]], s["rotor_speeds"]]))
    ref = np.array(ref)
    assert np.abs(ref[-1, :3]).max() > 4.0 and abs(ref[-1, 3]) < 0.2  # far from hover: a real test

    def fly_quadsim(substeps):
        sim = QuadSim(p, dt=dt, substeps=substeps)
        sim.reset(state=QuadState(pos=torch.zeros(1, 3, dtype=F64), vel=torch.tensor(v0[None]),
                                  quat=torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=F64), omega=torch.tensor(w0[None]),
                                  rotor=torch.tensor(w_h[None])))
        out = []
        for k in range(T):
            st = sim.step(torch.tensor(cmd[k : k + 1]))
            out.append(torch.cat([st.pos, st.quat, st.rotor], -1)[0].numpy())
        return np.array(out)

    default = QuadSim(p, dt=dt).substeps
    assert default == 4
    err = {n: np.abs(fly_quadsim(n) - ref) for n in (default, 8)}
    pos = {n: e[:, :3].max() for n, e in err.items()}
    assert pos[4] < 1e-7 and pos[8] < 5e-9 and pos[4] / pos[8] > 10
    assert err[4][:, 3:7].max() < 5e-7 and err[4][:, 7:].max() < 1e-2  # quaternion (w, x, y, z); rotor rad/s of ~1000


def test_payload_zero_offset_equals_pure_mass_change():
    p = QuadParams.large_quad(batch=3, dtype=F64)
    gen = torch.Generator().manual_seed(2)
    s = random_state(3, gen, p)
    mp = torch.full((3,), 0.2, dtype=F64)
    loaded = attach_point_mass(p, mp, zeros3(3))
    heavier = p.replace(mass=p.mass + mp)
    a, b = rhs(loaded, s), rhs(heavier, s)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12)


def test_offset_payload_torque_and_hover():
    p = QuadParams.large_quad(dtype=F64)
    mp = torch.tensor([0.3], dtype=F64)
    r = torch.tensor([[0.03, -0.02, -0.05]], dtype=F64)
    q = attach_point_mass(p, mp, r)
    # four equal thrusts summing to the total weight: torque about the new COM is r_p × (−m_p g e_z)
    w = math.sqrt((0.75 + 0.3) * GRAVITY / (4 * 7.64e-6))
    rotor = torch.full((1, 4), w, dtype=F64)
    F, M = body_wrench(vehicle_model(q), zeros3(1), rotor, zeros3(1))
    expect = torch.linalg.cross(r, torch.tensor([[0.0, 0.0, -0.3 * GRAVITY]], dtype=F64))
    torch.testing.assert_close(M, expect, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(F, torch.tensor([[0.0, 0.0, 1.05 * GRAVITY]], dtype=F64))
    # the rotor speeds that hover the loaded vehicle hold it still
    s = QuadState.hover(q)
    assert not torch.allclose(s.rotor[0, 0], s.rotor[0, 1])  # asymmetric speeds
    d = rhs(q, s)
    torch.testing.assert_close(d.vel, zeros3(1), atol=1e-12, rtol=0)
    torch.testing.assert_close(d.omega, zeros3(1), atol=1e-10, rtol=0)


def test_com_offset_kinematics_match_direct_com_integration():
    """With a COM offset the origin's acceleration a = a_c − R(Ω̇×c + Ω×(Ω×c)): check by integrating the
    COM position p_c = p + R c from the rollout and differentiating numerically against a_c from the wrench."""
    p = attach_point_mass(QuadParams.large_quad(dtype=F64), torch.tensor([0.25], dtype=F64),
                          torch.tensor([[0.04, 0.03, -0.06]], dtype=F64))
    gen = torch.Generator().manual_seed(4)
    s0 = random_state(1, gen, p)
    cmd = (p.hover_rotor_speeds() * (1 + 0.1 * torch.rand(1, 1, 4, generator=gen, dtype=F64))).expand(20, 1, 4)
    traj = rollout(p, s0, cmd, dt=1e-4, substeps=1)
    R = quat_to_rotmat(traj.quat[:, 0])
    pc = traj.pos[:, 0] + (R @ p.com[0])
    k = 10
    h = 1e-4
    acc_fd = (pc[k + 1] - 2 * pc[k] + pc[k - 1]) / h**2
    m = vehicle_model(p)
    s = traj[k]
    # a_c from the wrench at step k (cmd held), with the state's own COM velocity
    from diffquad.core.rotation import cross, mtv, mv

    Rk = quat_to_rotmat(s.quat)
    v_c = s.vel + mv(Rk, cross(s.omega, m.com))
    Fb, _ = body_wrench(m, s.omega, s.rotor, mtv(Rk, v_c))
    a_c = mv(Rk, Fb) * m.inv_mass + torch.tensor([0, 0, -GRAVITY], dtype=F64)
    torch.testing.assert_close(acc_fd, a_c[0], rtol=0, atol=1e-5)


def test_batch_independence():
    """Env i of a batch of 1024 equals the same env simulated alone (varied vehicles and commands)."""
    gen = torch.Generator().manual_seed(5)
    B = 1024
    base = QuadParams.large_quad(batch=B, dtype=F64)
    p = base.replace(mass=base.mass * (1 + 0.2 * torch.rand(B, generator=gen, dtype=F64)),
                     motor_eff=1 - 0.3 * torch.rand(B, 4, generator=gen, dtype=F64))
    s0 = random_state(B, gen, p)
    cmd = p.hover_rotor_speeds() * (1 + 0.2 * torch.rand(10, B, 4, generator=gen, dtype=F64))
    wind = torch.randn(B, 3, generator=gen, dtype=F64)
    full = rollout(p, s0, cmd, dt=0.01, wind=wind)
    for i in (0, 517, 1023):
        alone = rollout(p[i], s0[i : i + 1], cmd[:, i : i + 1], dt=0.01, wind=wind[i : i + 1])
        torch.testing.assert_close(full.flat()[:, i], alone.flat()[:, 0], rtol=1e-13, atol=1e-13)


def test_float32_close_to_float64():
    p64 = QuadParams.large_quad(batch=8, dtype=F64)
    gen = torch.Generator().manual_seed(6)
    s0 = random_state(8, gen, p64)
    cmd = p64.hover_rotor_speeds() * (1 + 0.05 * torch.rand(100, 8, 4, generator=gen, dtype=F64))
    a = rollout(p64, s0, cmd, dt=0.01)
    b = rollout(p64.to(dtype=torch.float32), s0.to(dtype=torch.float32), cmd.float(), dt=0.01)
    assert (a.pos[-1] - b.pos[-1].double()).abs().max().item() < 1e-3
