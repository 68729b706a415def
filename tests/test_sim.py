"""QuadSim: equivalence with the functional step, latency, schedules, subset resets, divergence masking."""

import pytest
import torch

from diffquad import Disturbances, QuadParams, QuadSim, QuadState, attach_point_mass, step

F64 = torch.float64


def test_sim_step_equals_functional_step():
    p = QuadParams.large_quad(batch=4, dtype=F64)
    sim = QuadSim(p, dt=0.01)
    s = QuadState.hover(p)
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        cmd = p.hover_rotor_speeds() * (1 + 0.1 * torch.rand(4, 4, generator=gen, dtype=F64))
        s = step(p, s, cmd, 0.01, substeps=sim.substeps)
        sim.step(cmd)
    torch.testing.assert_close(sim.state.flat(), s.flat(), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(sim.t, torch.full((4,), 0.2, dtype=F64))


def test_latency_delays_the_command_by_whole_periods():
    p = QuadParams.large_quad(batch=3, dtype=F64)
    lat = torch.tensor([0, 2, 5])
    sim = QuadSim(p, dt=0.01, disturbances=Disturbances(latency_steps=lat))
    hover = p.hover_rotor_speeds()
    gen = torch.Generator().manual_seed(1)
    cmds = [hover * (1 + 0.1 * torch.rand(3, 4, generator=gen, dtype=F64)) for _ in range(12)]
    ref = [QuadState.hover(p[i]) for i in range(3)]
    for k, c in enumerate(cmds):
        sim.step(c)
        for i, d in enumerate(lat.tolist()):
            applied = cmds[k - d][i : i + 1] if k >= d else hover[i : i + 1]
            ref[i] = step(p[i], ref[i], applied, 0.01, substeps=sim.substeps)
    for i in range(3):
        torch.testing.assert_close(sim.state[i : i + 1].flat(), ref[i].flat(), rtol=1e-14, atol=1e-12)


def test_force_torque_schedule_switches_on_and_off():
    p = QuadParams.large_quad(batch=2, dtype=F64)
    f = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]], dtype=F64)
    sw = torch.tensor([[0.05, 0.10], [float("inf"), float("inf")]], dtype=F64)
    sim = QuadSim(p, dt=0.01, disturbances=Disturbances(force=f, force_switch=sw))
    on = []
    for _ in range(15):
        on.append(sim.inputs()[0][:, 2].clone())
        sim.step(p.hover_rotor_speeds())
    on = torch.stack(on)
    assert (on[:5, 0] == 0).all() and (on[5:10, 0] == -1).all() and (on[10:, 0] == 0).all()
    assert (on[:, 1] == 0).all()
    assert sim.state.vel[0, 2] < -1e-3 and sim.state.vel[1, 2].abs() < 1e-9


def test_payload_attach_keeps_origin_state_continuous_and_pulls_down():
    p = QuadParams.large_quad(batch=1, dtype=F64)
    d = Disturbances(payload_mass=torch.tensor([0.3], dtype=F64), payload_offset=torch.tensor([[0.02, 0, 0]], dtype=F64),
                     payload_switch=torch.tensor([[0.1, float("inf")]], dtype=F64))
    sim = QuadSim(p, dt=0.01, disturbances=d)
    for _ in range(10):
        sim.step(p.hover_rotor_speeds())
    before = sim.state.clone()
    assert before.vel.abs().max() < 1e-9
    sim.step(p.hover_rotor_speeds())
    jump = (sim.state.pos - before.pos).norm()
    assert jump < 1e-3  # continuous: only the step's own motion
    assert sim.state.vel[0, 2] < 0  # heavier now
    loaded = attach_point_mass(p, d.payload_mass, d.payload_offset)
    assert sim.model().inv_mass[0, 0].item() == pytest.approx(1 / loaded.mass.item())


def test_nonfinite_env_is_masked_and_flagged_others_unaffected():
    p = QuadParams.large_quad(batch=3)
    sim, ref = QuadSim(p), QuadSim(p)
    cmd = p.hover_rotor_speeds() * 1.01
    bad = cmd.clone()
    bad[1, 2] = float("nan")
    for k in range(5):
        sim.step(bad if k == 2 else cmd)
        ref.step(cmd)
    assert sim.diverged.tolist() == [False, True, False]
    assert sim.state.is_finite().all()
    torch.testing.assert_close(sim.state[[0, 2]].flat(), ref.state[[0, 2]].flat(), rtol=0, atol=0)
    sim.reset(env_ids=torch.tensor([1]))
    assert sim.diverged.tolist() == [False, False, False]


def test_reset_subset_only_touches_those_envs():
    p = QuadParams.large_quad(batch=4)
    sim = QuadSim(p)
    for _ in range(10):
        sim.step(p.hover_rotor_speeds() * 1.05)
    before = sim.state.clone()
    start = QuadState(pos=torch.tensor([[1.0, 2.0, 3.0]]), vel=torch.zeros(1, 3), quat=torch.tensor([[1.0, 0, 0, 0]]),
                      omega=torch.zeros(1, 3), rotor=p.hover_rotor_speeds()[:1])
    sim.reset(env_ids=torch.tensor([2]), state=start)
    assert sim.state.pos[2].tolist() == [1.0, 2.0, 3.0]
    torch.testing.assert_close(sim.state[[0, 1, 3]].flat(), before[[0, 1, 3]].flat())
    assert sim.t.tolist() == pytest.approx([0.1, 0.1, 0.0, 0.1])


def test_specific_force_at_hover_is_g_along_body_z():
    p = QuadParams.large_quad(batch=2, dtype=F64)
    sim = QuadSim(p)
    torch.testing.assert_close(sim.specific_force(), torch.tensor([[0, 0, 9.81]] * 2, dtype=F64), atol=1e-9, rtol=0)
    # rotors off: free fall measures (almost) nothing but drag
    off = QuadState(pos=torch.zeros(2, 3, dtype=F64), vel=torch.zeros(2, 3, dtype=F64),
                    quat=torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=F64), omega=torch.zeros(2, 3, dtype=F64),
                    rotor=torch.zeros(2, 4, dtype=F64))
    sim.reset(state=off)
    sim.last_command = torch.zeros(2, 4, dtype=F64)
    torch.testing.assert_close(sim.specific_force(), torch.zeros(2, 3, dtype=F64), atol=1e-12, rtol=0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"dt": -0.01}, "dt"),
        ({"substeps": 0}, "substeps"),
        ({"disturbances": Disturbances(force=torch.zeros(3, 2))}, "force"),
        ({"disturbances": Disturbances(latency_steps=torch.tensor([-1, 0]))}, "latency_steps"),
        ({"disturbances": Disturbances(payload_mass=torch.ones(2))}, "payload"),
    ],
)
def test_bad_simulator_input_is_a_clear_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        QuadSim(QuadParams.large_quad(batch=2), **kwargs)


def test_bad_state_is_a_clear_error():
    z = torch.zeros(2, 3)
    q = torch.tensor([[1.0, 0, 0, 0]] * 2)
    r = torch.zeros(2, 4)
    with pytest.raises(ValueError, match="vel"):
        QuadState(pos=z, vel=torch.full((2, 3), float("nan")), quat=q, omega=z, rotor=r)
    with pytest.raises(ValueError, match="rotor"):
        QuadState(pos=z, vel=z, quat=q, omega=z, rotor=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="quat"):
        QuadState(pos=z, vel=z, quat=2 * q, omega=z, rotor=r)
    with pytest.raises(ValueError, match="omega"):
        QuadState(pos=z, vel=z, quat=q, omega=torch.zeros(3, 3), rotor=r)


class _SteadyWind:
    """A steady wind [B,3] (m/s, world): a `WindModel` whose every period blows `v`."""

    def __init__(self, v: torch.Tensor) -> None:
        self.v, self.batch_size = v, v.shape[0]

    def reset(self, env_ids=None) -> None:
        pass

    def step(self, dt: float) -> torch.Tensor:
        return self.v


def test_reduced_terms_are_exact_for_vehicles_without_them():
    """The fast path (only the groups a vehicle has) equals evaluating every term."""
    from diffquad.core.dynamics import ALL_TERMS, terms_for

    p = QuadParams.large_quad(batch=3, dtype=F64)
    assert terms_for(p) == type(ALL_TERMS)(com=False, rotor_aero=False, parasitic=False)
    assert terms_for(QuadParams.hummingbird(dtype=F64)).rotor_aero
    gen = torch.Generator().manual_seed(3)
    wind = _SteadyWind(torch.randn(3, 3, generator=gen, dtype=F64))
    fast, full = (QuadSim(p, disturbances=Disturbances(wind=wind), all_terms=a) for a in (False, True))
    for _ in range(30):
        cmd = p.hover_rotor_speeds() * (1 + 0.2 * torch.rand(3, 4, generator=gen, dtype=F64))
        fast.step(cmd)
        full.step(cmd)
    torch.testing.assert_close(fast.state.flat(), full.state.flat(), rtol=1e-12, atol=1e-12)


def test_default_substeps_rule_in_both_precisions():
    from diffquad import default_substeps

    for dt in (torch.float32, F64):
        assert default_substeps(QuadParams.large_quad(dtype=dt), 0.01) == 2  # h = τ_m / 2 = 5 ms
        assert default_substeps(QuadParams.hummingbird(dtype=dt), 0.01) == 4  # τ_m = 5 ms
        assert default_substeps(QuadParams.large_quad(dtype=dt), 0.015) == 3


def test_reset_swaps_vehicle_and_disturbances_of_some_envs_only():
    from diffquad.scenarios import make_scenario

    p = QuadParams.large_quad(batch=4)
    wind = make_scenario("wind").sample(4, torch.Generator().manual_seed(0)).disturbances(p, 0.01).wind
    sim = QuadSim(p, disturbances=Disturbances(wind=wind), all_terms=True, max_latency_steps=2)
    for _ in range(10):
        sim.step(p.hover_rotor_speeds() * 1.02)
    before, t_before, wind_before = sim.state.clone(), sim.t.clone(), sim.wind.clone()
    heavy = p.replace(mass=p.mass * torch.tensor([1.0, 2.0, 1.0, 1.0]))
    force = torch.tensor([[0.0, 0, 0], [0, 0, 5.0], [0, 0, 0], [0, 0, 0]])
    d = Disturbances(force=force, payload_mass=torch.full((4,), 0.1), payload_offset=torch.zeros(4, 3),
                     latency_steps=torch.tensor([0, 2, 0, 0]), wind=wind)
    mask = torch.tensor([False, True, False, False])
    sim.reset(mask, params=heavy, disturbances=d)
    keep = [0, 2, 3]
    torch.testing.assert_close(sim.state[keep].flat(), before[keep].flat())
    torch.testing.assert_close(sim.t[keep], t_before[keep])
    torch.testing.assert_close(sim.wind[keep], wind_before[keep])
    assert sim.t[1] == 0 and sim.state.pos[1].abs().max() == 0
    assert sim.params.mass.tolist() == pytest.approx([0.75, 1.5, 0.75, 0.75])
    assert sim.inputs()[0][:, 2].tolist() == pytest.approx([0.0, 5.0, 0.0, 0.0])
    assert sim.model().inv_mass[:, 0].tolist() == pytest.approx([1 / 0.75, 1 / 1.6, 1 / 0.75, 1 / 0.75])
    assert sim.disturbances.latency_steps.tolist() == [0, 2, 0, 0]
    # the reset env hovers at its own (heavier) hover speed
    torch.testing.assert_close(sim.state.rotor[1], heavy.hover_rotor_speeds()[1])
    with pytest.raises(ValueError, match="wind"):
        sim.reset(mask, disturbances=Disturbances(wind=make_scenario("wind").sample(
            4, torch.Generator().manual_seed(1)).disturbances(p, 0.01).wind))
    with pytest.raises(ValueError, match="whole batch"):
        sim.reset(mask, params=p[:2])
