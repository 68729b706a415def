"""Scenario sampling: ranges, schedules, when2fail intensities, reproducibility, errors, end to end."""

import math

import pytest
import torch

from diffquad import QuadParams, QuadSim, QuadState, schedule_active
from diffquad.scenarios import SCENARIOS, SwitchConfig, make_scenario, sample_switch_times

NOM = QuadParams.large_quad()


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_switch_schedule():
    B = 20000
    t, n = sample_switch_times(B, gen(1), SwitchConfig())
    assert t.shape == (B, 4) and t.dtype == torch.float64
    assert n.min() == 1 and n.max() == 4
    assert [float((n == k).float().mean()) for k in (1, 2, 3, 4)] == pytest.approx([0.25] * 4, abs=0.02)
    finite = torch.isfinite(t)
    assert torch.equal(finite.sum(-1), n)
    assert torch.equal(finite, torch.arange(4) < n[:, None])  # padded at the end
    tf = t[finite]
    assert float(tf.min()) >= 0.5 and float(tf.max()) <= 4.5
    gaps = t[:, 1:] - t[:, :-1]
    gaps = gaps[torch.isfinite(gaps)]
    assert float(gaps.min()) >= 0.5 - 1e-9
    assert float(tf.min()) < 0.55 and float(tf.max()) > 4.45  # fills the window
    assert not schedule_active(t, torch.zeros(B, dtype=torch.float64)).any()  # starts off
    assert schedule_active(t, t[:, 0] + 1e-9).all()  # on after the first switch
    # a tight config: 4 switches exactly 0.5 s apart must still fit
    t4, _ = sample_switch_times(100, gen(2), SwitchConfig(count=(4, 4), window=(0.0, 1.5)))
    torch.testing.assert_close(t4, torch.tensor([0.0, 0.5, 1.0, 1.5], dtype=torch.float64).expand(100, 4))
    with pytest.raises(ValueError, match="do not fit"):
        SwitchConfig(count=(1, 4), window=(0.5, 1.0))


@pytest.mark.parametrize("name,hi,field", [("force", 1.0, "force"), ("torque", 0.1, "torque")])
def test_force_torque_directions_magnitudes(name, hi, field):
    B = 20000
    s = make_scenario(name).sample(B, gen(3), dtype=torch.float64)
    d = s.describe()
    v, mag = d[field], d[f"{field}_magnitude"]
    assert 0 <= float(mag.min()) and float(mag.max()) <= hi
    assert float(mag.mean()) == pytest.approx(hi / 2, rel=0.03)
    u = v / mag[:, None]
    assert float(u.mean(0).norm()) < 0.03  # uniform on the sphere: mean direction ≈ 0
    assert u.abs().mean(0).tolist() == pytest.approx([0.5] * 3, abs=0.02)  # E|u_i| = 1/2 on the sphere
    assert float((u < 0).float().mean()) == pytest.approx(0.5, abs=0.02)  # not the positive octant
    dist = s.disturbances(NOM, 0.01)
    assert getattr(dist, field).dtype == torch.float32 and getattr(dist, field + "_switch").shape == (B, 4)
    w = make_scenario(name).sample(500, gen(4), intensity=0.7 * hi).describe()
    assert w[f"{field}_magnitude"].tolist() == pytest.approx([0.7 * hi] * 500, rel=1e-5)


def test_payload_ranges_and_disturbances():
    B = 5000
    nominal = QuadParams.large_quad()
    s = make_scenario("payload").sample(B, gen(5))
    d = s.describe()
    r = d["payload_mass_ratio"]
    assert 0 <= float(r.min()) and float(r.max()) <= 0.5 and float(r.mean()) == pytest.approx(0.25, abs=0.01)
    assert float(d["payload_offset_rel"].abs().max()) <= 0.2
    dist = s.disturbances(nominal, 0.01)
    torch.testing.assert_close(dist.payload_mass, r * 0.75)
    assert float(dist.payload_offset.abs().max()) <= 0.2 * 0.166 + 1e-7
    assert float(dist.payload_offset.abs().max()) > 0.19 * 0.166
    assert not schedule_active(dist.payload_switch, torch.zeros(B)).any()
    # payload is time-scheduled, not part of the true vehicle
    assert torch.equal(s.true_params(nominal).mass, nominal.mass.expand(B))
    w = make_scenario("payload").sample(10, gen(5), intensity=0.8).disturbances(nominal, 0.01)
    torch.testing.assert_close(w.payload_mass, torch.full((10,), 0.8 * 0.75))
    # per-env nominal (batch B) is used as is
    heavy = QuadParams.large_quad(batch=10).replace(mass=torch.linspace(0.5, 1.0, 10))
    w2 = make_scenario("payload").sample(10, gen(5), intensity=0.5).disturbances(heavy, 0.01)
    torch.testing.assert_close(w2.payload_mass, 0.5 * torch.linspace(0.5, 1.0, 10))


def test_rotoreff_range_and_cap():
    B = 5000
    s = make_scenario("rotoreff").sample(B, gen(6))
    k = s.describe()["k_eff"]
    assert k.shape == (B, 4) and float(k.min()) >= 0.7 and float(k.max()) <= 1.3
    assert float(k.min()) < 0.71 and float(k.max()) > 1.29
    torch.testing.assert_close(s.true_params(NOM).motor_eff, k)
    assert torch.equal(s.reference_params(NOM).motor_eff, NOM.motor_eff.expand(B, 4))
    big = make_scenario("rotoreff").sample(B, gen(6), intensity=5.0)
    assert big.delta == 0.99
    kb = big.describe()["k_eff"]
    assert float(kb.min()) >= 0.01 - 1e-6 and float(kb.max()) <= 1.99 + 1e-6
    big.true_params(NOM).validate()
    half = make_scenario("rotoreff").sample(B, gen(6), intensity=0.5).describe()["k_eff"]
    assert float((half - 1).abs().max()) <= 0.5 + 1e-6


def test_latency_steps():
    s = make_scenario("latency").sample(3, gen(0))
    assert s.disturbances(NOM, 0.01).latency_steps.tolist() == [2, 2, 2]
    assert s.disturbances(NOM, 0.005).latency_steps.dtype == torch.long
    s2 = make_scenario("latency", delay=0.05).sample(3, gen(0))
    assert s2.disturbances(NOM, 0.01).latency_steps.tolist() == [5, 5, 5]
    s3 = make_scenario("latency").sample(2, gen(0), intensity=0.034)
    assert s3.disturbances(NOM, 0.01).latency_steps.tolist() == [3, 3]
    assert make_scenario("latency", delay=0.0).sample(2, gen(0)).disturbances(NOM, 0.01).latency_steps.tolist() == [0, 0]


def test_scaled_uncertainty_laws_without_noise():
    B = 2000
    s = make_scenario("uncertainty", mode="scaled", noise=0.0).sample(B, gen(7), dtype=torch.float64)
    nom = QuadParams.large_quad(dtype=torch.float64)
    ref, true = s.reference_params(nom), s.true_params(nom)
    c = s.c
    assert float(c.abs().max()) <= 0.3 and float(c.abs().max()) > 0.29
    m0, J0 = nom.mass[0], nom.inertia[0]
    torch.testing.assert_close(ref.mass, m0 * (1 + c) ** 3)
    torch.testing.assert_close(ref.inertia, J0 * ((1 + c) ** 5)[:, None, None])
    torch.testing.assert_close(ref.arm_length, nom.arm_length[0] * (1 + c))
    torch.testing.assert_close(ref.k_thrust, nom.k_thrust[0] * torch.exp(4.73 * c))
    torch.testing.assert_close(ref.k_torque / ref.k_thrust, (nom.k_torque / nom.k_thrust)[0] * (1 + c))
    torch.testing.assert_close(ref.drag, nom.drag[0] * ((1 + c) ** 2)[:, None])
    torch.testing.assert_close(ref.omega_max, nom.omega_max[0] * (1 + c))
    torch.testing.assert_close(ref.tau_motor, nom.tau_motor[0] * (1 + c))
    for f in ("mass", "inertia", "k_thrust", "k_torque", "drag", "motor_eff", "com"):
        assert torch.equal(getattr(true, f), getattr(nom, f).expand_as(getattr(true, f)))
    ref.validate()


def test_scaled_uncertainty_with_noise_stays_relative():
    B = 5000
    s = make_scenario("uncertainty", mode="scaled").sample(B, gen(8), dtype=torch.float64)
    nom = QuadParams.large_quad(dtype=torch.float64)
    ref = s.reference_params(nom)
    ratio = ref.k_thrust / nom.k_thrust
    hi, lo = math.exp(4.73 * 0.3) * 1.2, math.exp(-4.73 * 0.3) * 0.8  # relative to the true k_t: not 140x off
    assert float(ratio.max()) <= hi and float(ratio.min()) >= lo
    assert float(ratio.max()) > 0.9 * hi and float(ratio.min()) < 1.1 * lo
    law = ref.mass / (nom.mass * (1 + s.c) ** 3)
    assert float(law.min()) >= 0.8 - 1e-9 and float(law.max()) <= 1.2 + 1e-9 and float(law.max()) > 1.19
    ref.validate()
    w = make_scenario("uncertainty", mode="scaled").sample(B, gen(8), intensity=0.9)
    assert float(w.c.abs().max()) <= 0.9 and float(w.c.abs().max()) > 0.89
    w.reference_params(NOM).validate()


def test_uniform_uncertainty():
    B = 5000
    s = make_scenario("uncertainty").sample(B, gen(9), dtype=torch.float64)
    nom = QuadParams.large_quad(dtype=torch.float64)
    ref = s.reference_params(nom)
    for f in ("mass", "arm_length", "k_thrust", "k_torque", "tau_motor", "omega_max", "drag"):
        r = getattr(ref, f) / getattr(nom, f)
        assert float(r.min()) >= 0.9 - 1e-12 and float(r.max()) <= 1.1 + 1e-12 and float(r.max()) > 1.09, f
    d = torch.diagonal(ref.inertia, dim1=-2, dim2=-1) / torch.diagonal(nom.inertia, dim1=-2, dim2=-1)
    torch.testing.assert_close(d, s.describe()["ref_ratio_inertia"])
    assert float((d - 1).abs().max()) <= 0.1 + 1e-12
    assert torch.equal(s.true_params(nom).mass, nom.mass.expand(B))
    ref.validate()
    w = make_scenario("uncertainty").sample(B, gen(9), intensity=0.5).describe()["ref_ratio_mass"]
    assert float((w - 1).abs().max()) <= 0.5 + 1e-6 and float((w - 1).abs().max()) > 0.49


@pytest.mark.parametrize("name", SCENARIOS)
def test_reproducible(name):
    kw = {"mode": "scaled"} if name == "uncertainty" else {}
    sc = make_scenario(name, **kw)
    a, b, c = (sc.sample(64, gen(s)) for s in (11, 11, 12))
    da, db, dc = a.describe(), b.describe(), c.describe()
    assert da.keys() == db.keys()
    for k in da:
        assert torch.equal(da[k], db[k]), k
    if name not in ("no", "latency"):
        assert any(not torch.equal(da[k], dc[k]) for k in da)
    torch.testing.assert_close(a.reference_params(NOM).k_thrust, b.reference_params(NOM).k_thrust, rtol=0, atol=0)
    if name == "wind":
        wa, wb, wc = (s.disturbances(NOM, 0.01).wind for s in (a, b, c))
        xa = torch.stack([wa.step(0.01) for _ in range(5)])
        xb = torch.stack([wb.step(0.01) for _ in range(5)])
        assert torch.equal(xa, xb) and not torch.equal(xa, torch.stack([wc.step(0.01) for _ in range(5)]))


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), "x"])
def test_bad_intensity(bad):
    for name in SCENARIOS:
        with pytest.raises(ValueError, match="intensity") as e:
            make_scenario(name).sample(4, gen(0), intensity=bad)
        assert repr(bad) in str(e.value) and "0 ≤ I" in str(e.value)
    with pytest.raises(ValueError, match=r"0 ≤ I < 1"):
        make_scenario("uncertainty", mode="scaled").sample(4, gen(0), intensity=1.0)


def test_bad_names_and_config():
    with pytest.raises(ValueError, match="'gale'.*allowed.*'wind'"):
        make_scenario("gale")
    with pytest.raises(ValueError, match="unknown WindConfig field.*speed"):
        make_scenario("wind", speed=3.0)
    with pytest.raises(ValueError, match="mode"):
        make_scenario("uncertainty", mode="gaussian")
    with pytest.raises(ValueError, match="batch"):
        make_scenario("force").sample(0, gen(0))
    with pytest.raises(ValueError, match="nominal params have batch 3"):
        make_scenario("force").sample(4, gen(0)).disturbances(QuadParams.large_quad(batch=3), 0.01)
    sc = make_scenario("force", magnitude=(0.5, 0.5), switch={"count": (2, 2)})
    d = sc.sample(8, gen(0)).describe()
    assert d["force_magnitude"].tolist() == pytest.approx([0.5] * 8) and d["n_switches"].tolist() == [2] * 8


def test_no_scenario_is_nominal():
    s = make_scenario("no").sample(5, gen(0), intensity=3.0)
    assert torch.equal(s.true_params(NOM).mass, NOM.mass.expand(5))
    assert torch.equal(s.reference_params(NOM).inertia, NOM.inertia.expand(5, 3, 3))
    d = s.disturbances(NOM, 0.01)
    assert d.force is None and d.wind is None and d.payload_mass is None and d.latency_steps is None
    assert s.describe() == {}


def _drag_flight(accel, kappa, dt):
    """Positions [T+1,B,3] of a level vehicle with ẍ = c_k − κ ẋ, c_k [T,B,3] constant over period k, from
    rest: the exact solution period by period (numpy)."""
    import numpy as np

    c = np.asarray(accel, dtype=np.float64)
    x, v, out = np.zeros(c.shape[1:]), np.zeros(c.shape[1:]), [np.zeros(c.shape[1:])]
    e = math.exp(-kappa * dt)
    for ck in c:
        vinf = ck / kappa
        x = x + vinf * dt + (v - vinf) * (1 - e) / kappa
        v = vinf + (v - vinf) * e
        out.append(x.copy())
    return np.stack(out)


@pytest.mark.parametrize("name", SCENARIOS)
def test_end_to_end_hover(name):
    """Every scenario, open loop (float64; up to 5 s) at the nominal hover speeds, against what its disturbance does
    to the Table I vehicle (m 0.75 kg, planar drag 0.62 kg/s on each axis: κ = 0.827 1/s), by hand:
    no / latency (a constant command delayed is the same command) / uncertainty (only the controllers'
    model changes): the vehicle stays put; force (world, at the COM, on and off per its schedule) and wind
    (drag κ (w − v)): the exact per-period solution of ẍ = c − κẋ, the body staying level. Over the first
    0.05 s after each disturbance starts (before the tilt it causes matters): rotor effectiveness, vertical
    acceleration g (mean k_eff − 1) and roll/pitch acceleration J⁻¹ Σ r_i × T_i (T_i = k_eff,i m g / 4);
    torque, ω = J⁻¹τ Δt; payload, vertical acceleration −g m_p / (m + m_p)."""
    F64 = torch.float64
    nom = QuadParams.large_quad(dtype=F64)
    B, dt, W = 4, 0.01, 5
    kw = {"mode": "scaled"} if name == "uncertainty" else {}
    s = make_scenario(name, **kw).sample(B, gen(13), dtype=F64)
    d = s.describe()
    # periods flown: to past each env's first switch (≤ 4.5 s) + W where the check needs it, else 1 s
    T = {"force": 500, "wind": 200, "rotoreff": W + 1}.get(name, 100)
    if name in ("torque", "payload"):
        T = int(math.ceil(float(d["switch_times"][:, 0].max()) / dt)) + W + 2
    true = s.true_params(nom)
    ref = s.reference_params(nom)
    ref.validate()
    dist = s.disturbances(nom, dt)
    sim = QuadSim(true, dt, disturbances=dist)
    sim.reset(state=QuadState.hover(nom.expand(B)))  # rotors at the nominal hover speeds, as commanded
    hover = nom.expand(B).hover_rotor_speeds()
    pos, omega, wind = [sim.state.pos.clone()], [sim.state.omega.clone()], []
    for _ in range(T):
        state = sim.step(hover)
        pos.append(state.pos.clone())
        omega.append(state.omega.clone())
        wind.append(sim.wind.clone())
    pos, omega, wind = torch.stack(pos), torch.stack(omega), torch.stack(wind)
    assert torch.isfinite(pos).all() and not sim.diverged.any()
    kappa, g, m = 0.62 / 0.75, 9.81, 0.75
    J = torch.tensor([0.0047, 0.005, 0.0074], dtype=F64)
    t0 = torch.arange(T, dtype=F64) * dt  # start of each period
    rows = torch.arange(B)
    if name in ("no", "latency", "uncertainty"):
        assert float(pos.abs().max()) < 1e-9
        if name == "uncertainty":
            assert not torch.allclose(ref.mass, true.mass)  # the reference is what differs
        return
    if name in ("force", "wind"):
        if name == "force":
            on = schedule_active(dist.force_switch, t0[:, None].expand(T, B))  # [T,B]
            c = d["force"][None] / m * on[..., None]
        else:
            c = kappa * wind
        expect = torch.as_tensor(_drag_flight(c.numpy(), kappa, dt))
        assert float(expect.abs().max()) > 0.05  # the disturbance moves the vehicle
        torch.testing.assert_close(pos, expect, rtol=0, atol=1e-3 * float(expect.abs().max()))
        return
    if name == "rotoreff":
        eff = d["k_eff"]  # [B,4]
        a = g * (eff.mean(-1) - 1.0)
        z = pos[W, :, 2]
        torch.testing.assert_close(z, 0.5 * a * (W * dt) ** 2, rtol=0.03, atol=1e-7)
        arm = 0.166 / math.sqrt(2)
        x_i = torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=F64) * arm
        y_i = torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=F64) * arm
        thrust = eff * m * g / 4
        alpha = torch.stack(((thrust * y_i).sum(-1) / J[0], -(thrust * x_i).sum(-1) / J[1]), -1)
        torch.testing.assert_close(omega[W, :, :2], alpha * W * dt, rtol=0.03, atol=1e-4)
        return
    t1 = d["switch_times"][:, 0]  # first switch of every env, s
    k1 = torch.ceil(t1 / dt - 1e-9).long()  # first period that starts with the disturbance on
    if name == "torque":
        w = omega[k1 + W, rows] - omega[k1, rows]
        expect = d["torque"] / J * W * dt
        torch.testing.assert_close(w, expect, rtol=0.03, atol=0.03 * float(expect.abs().max()))
    else:  # payload
        mp = d["payload_mass_ratio"] * m
        a = -g * mp / (m + mp)
        dz = pos[k1 + W, rows, 2] - pos[k1, rows, 2] - (pos[k1, rows, 2] - pos[k1 - 1, rows, 2]) * W
        torch.testing.assert_close(dz, 0.5 * a * (W * dt) ** 2, rtol=0.05, atol=1e-6)
