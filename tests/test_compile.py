"""The torch.compile fast path gives the eager simulator's numbers (one compile, so marked slow)."""

import pytest
import torch

from diffquad import Disturbances, QuadParams, QuadSim


@pytest.mark.slow
@pytest.mark.parametrize("vehicle", ["hummingbird", "large_quad"])
def test_compiled_sim_matches_eager(vehicle):
    """hummingbird: rotor aero and parasitic drag on (per-hub cross products); large_quad: without rotor aero, the
    thrusts and moments as the wrench matrix times ω² — both have an eager and a compiled form (core.rotation)."""
    B = 8
    p = getattr(QuadParams, vehicle)(batch=B)
    gen = torch.Generator().manual_seed(0)
    f = 0.2 * torch.randn(B, 3, generator=gen)
    d = Disturbances(force=f, latency_steps=torch.arange(B) % 3)
    eager, fast = QuadSim(p, disturbances=d), QuadSim(p, disturbances=d, compile=True)
    cmd = p.hover_rotor_speeds() * (1 + 0.05 * torch.rand(B, 4, generator=gen))
    bad = cmd.clone()
    bad[3] = float("nan")
    for k in range(6):
        c = bad if k == 2 else cmd
        eager.step(c)
        fast.step(c)
    torch.testing.assert_close(fast.state.flat(), eager.state.flat(), rtol=1e-5, atol=1e-5)
    assert fast.diverged.tolist() == eager.diverged.tolist() == [i == 3 for i in range(B)]
