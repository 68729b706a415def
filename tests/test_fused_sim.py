"""The simulator compiled on per-env components (`QuadSim(compile="components")`, `step(compile="components")`)
gives the eager simulator's numbers to float32 round-off (each test compiles one graph: marked slow)."""

import warnings

import pytest
import torch

from diffquad import Disturbances, QuadParams, QuadSim, step
from diffquad.core.dynamics import terms_for
from diffquad.core.fuse.compiled import components_compiled
from diffquad.core.fuse.scalarize import MIN_BATCH
from diffquad.core.state import QuadState

B = MIN_BATCH + 8  # the smallest batches rewritten are above MIN_BATCH


class _Wind:
    def __init__(self, v):
        self.v, self.batch_size = v, v.shape[0]

    def reset(self, env_ids=None):
        pass

    def step(self, dt):
        return self.v


def _full_vehicle(gen):
    """hummingbird (rotor drag, flapping, lift, parasitic drag) with a COM offset and per-env masses: every term."""
    p = QuadParams.hummingbird(batch=B)
    return p.replace(com=0.01 * torch.randn(B, 3, generator=gen), mass=p.mass * (1 + 0.1 * torch.rand(B, generator=gen)))


def _fly(sim, cmds):
    for c in cmds:
        sim.step(c)
    return sim.state.flat()


@pytest.mark.slow
@pytest.mark.parametrize("terms", ["all", "paper"])
def test_components_sim_matches_eager(terms):
    """A 0.3-s flight with motor noise (2 substeps: the noise in the last), wind, force, torque, latency and one
    env that goes non-finite (frozen and flagged), every term on; the paper's terms with 1 substep."""
    gen = torch.Generator().manual_seed(3)
    if terms == "all":
        p = _full_vehicle(gen)
        d = Disturbances(force=0.2 * torch.randn(B, 3, generator=gen), torque=0.01 * torch.randn(B, 3, generator=gen),
                         wind=_Wind(torch.randn(B, 3, generator=gen)), latency_steps=torch.arange(B) % 3,
                         motor_noise_std=30.0)
        kw = dict(disturbances=d, all_terms=True)
    else:
        p, kw = QuadParams.large_quad(batch=B), dict(substeps=1)
    cmds = [p.hover_rotor_speeds() * (1 + 0.05 * torch.randn(B, 4, generator=gen)) for _ in range(30)]
    cmds[4] = cmds[4].clone()
    cmds[4][5] = float("nan")
    eager = QuadSim(p, generator=torch.Generator().manual_seed(0), **kw)
    fast = QuadSim(p, generator=torch.Generator().manual_seed(0), compile="components", **kw)
    torch._dynamo.utils.counters.clear()
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to eager would pass unseen
        got = _fly(fast, cmds)
    ref = _fly(eager, cmds)
    assert fast.state.pos.stride() == (1, B)  # the graph's batch-major state, fed back without a copy
    torch.testing.assert_close(got, ref, rtol=2e-5, atol=2e-5)
    assert fast.diverged.tolist() == eager.diverged.tolist() == [i == 5 for i in range(B)]
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 1  # one graph for every substep


@pytest.mark.slow
def test_components_functional_step_and_its_gradient():
    """`step(compile="components")`: the eager step's state and the gradient of a loss of three steps with
    respect to the command scale (AOT autograd through the rewritten graph)."""
    p = QuadParams.large_quad(batch=B)
    gen = torch.Generator().manual_seed(4)
    s0 = QuadState.hover(p)
    base = p.hover_rotor_speeds() * (1 + 0.05 * torch.randn(B, 4, generator=gen))

    def loss(compile):
        scale = torch.ones(B, 1, requires_grad=True)
        s = s0
        for _ in range(3):
            s = step(p, s, base * scale, 0.01, terms=terms_for(p), compile=compile)
        out = (s.pos[:, 2] ** 2).sum() + s.omega.square().sum()
        out.backward()
        return s.flat().detach(), scale.grad

    x_ref, g_ref = loss(False)
    x_got, g_got = loss("components")
    torch.testing.assert_close(x_got, x_ref, rtol=2e-5, atol=2e-5)
    torch.testing.assert_close(g_got, g_ref, rtol=1e-4, atol=1e-6)


def test_small_batches_and_failures_take_the_fallbacks(monkeypatch):
    """A batch of MIN_BATCH envs or fewer runs `small` (compile=True's graph); where building fails, one
    warning and every call eager."""
    calls = []
    small = lambda x: calls.append("small") or x + 1
    f = components_compiled(lambda x: x + 1, small=small)
    assert torch.equal(f(torch.zeros(MIN_BATCH, 3)), torch.ones(MIN_BATCH, 3)) and calls == ["small"]

    def broken(*a, **k):
        raise RuntimeError("InvalidCxxCompiler: no working C++ compiler found")

    monkeypatch.setattr(torch, "compile", broken)
    g = components_compiled(lambda x: x * 2, small=small)
    with pytest.warns(RuntimeWarning, match="InvalidCxxCompiler"):
        assert torch.equal(g(torch.ones(B, 3)), 2 * torch.ones(B, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        assert torch.equal(g(torch.ones(B, 3)), 2 * torch.ones(B, 3))


def test_compile_modes_are_checked():
    p = QuadParams.large_quad(batch=2)
    with pytest.raises(ValueError, match="compile must be one of"):
        QuadSim(p, compile="fast")
    with pytest.raises(ValueError, match="compile must be one of"):
        step(p, QuadState.hover(p), p.hover_rotor_speeds(), 0.01, compile="graph")
