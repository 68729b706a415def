"""The `paper` setting's original-style samplers match their definitions (moments of 10⁴ draws)."""

import math

import numpy as np
import torch

from diffquad import Disturbances, QuadParams, QuadSim, QuadState
from diffquad.scenarios.aqb_sampling import (
    AQB_LENGTHS,
    AQBDrydenWind,
    aqb_gust_sigma,
    aqb_wind_direction,
    octant_vectors,
)

N = 10_000


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_force_octant_moments():
    v = octant_vectors(_gen(), N, 1.0)
    assert bool((v >= 0).all()) and bool((v <= 1).all())
    torch.testing.assert_close(v.mean(0), torch.full((3,), 0.5, dtype=v.dtype), atol=0.01, rtol=0)
    torch.testing.assert_close(v.var(0), torch.full((3,), 1 / 12, dtype=v.dtype), atol=0.004, rtol=0)
    # mean magnitude of U(0,1)^3: 0.9606 (the issue's ≈ 0.96 N for a 1 N range)
    assert abs(float(v.norm(dim=-1).mean()) - 0.9606) < 0.01


def test_wind_direction_is_cube_normalised_not_uniform():
    d = aqb_wind_direction(_gen(1), N)
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(N, dtype=d.dtype))
    assert float(d.mean(0).abs().max()) < 0.02  # symmetric, vertical component included
    assert abs(float((d[:, 2] ** 2).mean()) - 1 / 3) < 0.01
    # E[x⁴] is 1/5 for a uniform direction; the normalised cube puts more mass near the diagonals
    ref = np.random.default_rng(7).uniform(-1, 1, (400_000, 3))
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    m4, m4_ref = float((d**4).mean()), float((ref**4).mean())
    assert abs(m4 - m4_ref) < 0.006 and m4 < 0.2 - 0.015


def test_gust_sigma_range():
    s = aqb_gust_sigma(_gen(2), N)
    assert float(s.min()) >= 30 and float(s.max()) <= 60
    assert abs(float(s.mean()) - 45) < 0.3


def _reference_gust(L, sigma, dt, us):
    """The original's difference equation, written out (Dz298/rotorpy wind/dryden_utils.py)."""
    b, c = 2 * math.sqrt(3) * L, 2 * L
    al = sigma * math.sqrt(2 * L / math.pi)
    be, de, ga = al * b, 2 * c, c * c
    C = (1 + 2 * de / dt + 4 * ga / dt**2, 2 - 8 * ga / dt**2, 1 - 2 * de / dt + 4 * ga / dt**2,
         al + 2 * be / dt, 2 * al, al - 2 * be / dt)
    u1 = u2 = y1 = y2 = 0.0
    out = []
    for u in us:
        y = (C[3] * u + C[4] * u1 + C[5] * u2 - C[1] * y1 - C[2] * y2) / C[0]
        u2, u1, y2, y1 = u1, u, y1, y
        out.append(y)
    return np.array(out)


def test_dryden_filter_matches_the_original_and_starts_from_zero():
    assert abs(AQB_LENGTHS[0] - 15.41) < 0.01 and AQB_LENGTHS[2] == 2.0
    sigma = torch.tensor([[35.0, 45.0, 55.0]], dtype=torch.float64)
    w = AQBDrydenWind(torch.tensor([[1.0, -2.0, 0.5]], dtype=torch.float64), sigma, seed=3)
    us = 2 * torch.rand((300, 1, 3), generator=_gen(3), dtype=torch.float64) - 1  # same stream as the model
    ys = torch.stack([w.step(0.01) for _ in range(300)])[:, 0]
    for i in range(3):
        ref = _reference_gust(AQB_LENGTHS[i], float(sigma[0, i]), 0.01, us[:, 0, i].tolist())
        np.testing.assert_allclose(ys[:, i].numpy() - (1.0, -2.0, 0.5)[i], ref, rtol=1e-9, atol=1e-12)
    # from zero: the gusts of many envs grow with time (non-stationary), the vertical ones faster
    many = AQBDrydenWind(torch.zeros(2500, 3), torch.full((2500, 3), 45.0), seed=1)
    early = torch.stack([many.step(0.01) for _ in range(50)])[-1].std(0)
    late = torch.stack([many.step(0.01) for _ in range(450)])[-1].std(0)
    assert bool((late > 1.5 * early).all()) and float(late[2]) > float(late[0])
    many.reset(torch.tensor([0, 1]))
    assert float(many.gust()[:2].abs().max()) == 0.0


def _one_noisy_step(clip: bool) -> torch.Tensor:
    p = QuadParams.large_quad(batch=N // 4, dtype=torch.float64)
    sim = QuadSim(p, dt=0.01, disturbances=Disturbances(motor_noise_std=50.0, motor_noise_clip=clip),
                  generator=_gen(4))
    s = QuadState.hover(p)
    sim.state = QuadState(pos=s.pos, vel=s.vel, quat=s.quat, omega=s.omega, rotor=torch.zeros_like(s.rotor))
    sim.step(torch.zeros(N // 4, 4, dtype=torch.float64))
    return sim.state.rotor


def test_motor_noise_clipped_to_the_motor_range():
    raw, clipped = _one_noisy_step(False), _one_noisy_step(True)
    assert abs(float(raw.mean())) < 1.5 and abs(float(raw.std()) - 50) < 1.5
    assert float(clipped.min()) == 0.0
    # E[max(0, N(0, σ²))] = σ / √(2π)
    assert abs(float(clipped.mean()) - 50 / math.sqrt(2 * math.pi)) < 1.0
    torch.testing.assert_close(clipped, raw.clamp_min(0.0))


def test_per_env_motor_noise_gain_scales_each_envs_noise():
    """`QuadSim.set_motor_noise_gain` multiplies the same draws per env: gain 0 is noise-free, gain 2 is twice gain 1."""
    p = QuadParams.large_quad(batch=3, dtype=torch.float64)
    hover = QuadState.hover(p)

    def one_step(gain):
        sim = QuadSim(p, dt=0.01, disturbances=Disturbances(motor_noise_std=50.0), generator=_gen(5))
        sim.set_motor_noise_gain(gain)
        sim.state = hover
        sim.step(hover.rotor)
        return sim.state.rotor - hover.rotor  # the command holds hover: what is left is the noise

    plain = one_step(None)
    scaled = one_step(torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64))
    assert float(scaled[0].abs().max()) < 1e-9
    torch.testing.assert_close(scaled[1], plain[1])
    torch.testing.assert_close(scaled[2], 2 * plain[2])
    assert float(plain.abs().min()) > 0
