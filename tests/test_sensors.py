"""IMU model: specific force at hover, in free fall and tilted; noise on/off and reproducibility."""

import math

import pytest
import torch

from diffquad.control.sensors import SensorNoise, observe
from diffquad.core.constants import GRAVITY
from diffquad.core.params import QuadParams
from diffquad.core.rotation import quat_from_axis_angle
from diffquad.core.sim import QuadSim
from diffquad.core.state import QuadState


def hover_sim(B=2, dtype=torch.float64):
    return QuadSim(QuadParams.large_quad(batch=B, dtype=dtype), dt=0.01)


def test_hover_specific_force_is_g_up():
    sim = hover_sim()
    obs = observe(sim)
    want = torch.tensor([0.0, 0.0, GRAVITY], dtype=torch.float64).expand(2, 3)
    assert torch.allclose(obs.specific_force, want, atol=1e-4)
    sim.step(sim.state.rotor)  # still hovering after a step
    assert torch.allclose(observe(sim).specific_force, want, atol=1e-4)
    assert torch.equal(obs.rotor_speeds, sim.params.hover_rotor_speeds())
    assert obs.t.shape == (2,)


def test_free_fall_reads_zero():
    sim = hover_sim()
    s = sim.state
    sim.reset(state=QuadState(s.pos, s.vel, s.quat, s.omega, torch.zeros_like(s.rotor)))
    assert observe(sim).specific_force.abs().max().item() < 1e-12  # at rest, rotors off: exactly 0
    for _ in range(5):
        sim.step(torch.zeros(2, 4, dtype=torch.float64))
    f = observe(sim).specific_force
    v_b = sim.state.vel  # level attitude: body = world axes
    # only the linear drag remains: −k_d v / m (≈ 0.4 m/s² after 50 ms of fall, vs g at hover)
    assert torch.allclose(f, -0.62 * v_b / 0.75, atol=1e-9)
    assert f.norm(dim=-1).max().item() < 0.05 * GRAVITY


def test_tilted_hover_thrust_stays_on_body_z():
    sim = hover_sim()
    s = sim.state
    axis = torch.tensor([[1.0, 0.0, 0.0], [0.6, 0.8, 0.0]], dtype=torch.float64)
    q = quat_from_axis_angle(axis, torch.tensor([0.5, -1.0], dtype=torch.float64))
    sim.reset(state=QuadState(s.pos, s.vel, q, s.omega, s.rotor))
    f = observe(sim).specific_force
    assert f[:, :2].abs().max().item() < 1e-9
    assert f[:, 2].tolist() == pytest.approx([GRAVITY, GRAVITY], abs=1e-4)


def test_noise_off_by_default_and_reproducible():
    sim = hover_sim(B=3)
    clean = observe(sim, SensorNoise())
    assert torch.equal(clean.specific_force, sim.specific_force())
    noise = SensorNoise(accel=0.1, gyro=0.01, rotor=5.0)
    o1 = observe(sim, noise, torch.Generator().manual_seed(3))
    o2 = observe(sim, noise, torch.Generator().manual_seed(3))
    assert torch.equal(o1.specific_force, o2.specific_force) and torch.equal(o1.rotor_speeds, o2.rotor_speeds)
    assert torch.equal(o1.state.omega, o2.state.omega)
    assert not torch.equal(o1.specific_force, clean.specific_force)
    assert torch.equal(o1.state.pos, sim.state.pos) and torch.equal(sim.state.omega, torch.zeros(3, 3, dtype=torch.float64))
    # statistics over many draws
    g = torch.Generator().manual_seed(0)
    d = torch.stack([observe(sim, noise, g).rotor_speeds - sim.state.rotor for _ in range(500)])
    assert d.std().item() == pytest.approx(5.0, rel=0.05) and abs(d.mean().item()) < 0.2
    with pytest.raises(ValueError):
        SensorNoise(accel=-1.0)
    with pytest.raises(ValueError):
        SensorNoise(gyro=math.inf)


def test_closed_loop_observes_through_the_sensor_model():
    """`fly` builds its observations with `observe`: gyro noise changes the flight (reproducibly from its
    generator), no noise gives exactly the ideal-sensor flight."""
    from diffquad.control.registry import make_controller
    from diffquad.evaluation.closed_loop import fly
    from diffquad.trajectories import make_trajectory

    p = QuadParams.large_quad(batch=2, dtype=torch.float64)
    traj = make_trajectory("circle", 2, dtype=torch.float64)

    def run(noise, seed=0):
        sim = QuadSim(p, dt=0.01)
        sim.reset()
        g = torch.Generator().manual_seed(seed)
        ctl = make_controller("geo", dtype=torch.float64)
        return fly(sim, ctl, traj, p, 0.5, sensor_noise=noise, sensor_generator=g).pos

    ideal = run(None)
    assert torch.equal(run(SensorNoise()), ideal)
    noisy = run(SensorNoise(gyro=0.05))
    assert not torch.allclose(noisy, ideal, atol=1e-9)
    assert torch.equal(run(SensorNoise(gyro=0.05)), noisy)
