"""The functional `step` / `rollout`: the parameter set's vehicle model derived once and re-derived when it
must be, and the compiled path (`compile=True`) against the eager one, values and gradients."""

import pytest
import torch

from diffquad import QuadParams, rollout, step
from diffquad.core import integrator
from diffquad.core.dynamics import terms_for, vehicle_model
from diffquad.core.integrator import advance, default_substeps
from diffquad.core.state import QuadState


def _inputs(B: int, seed: int = 0):
    p = QuadParams.large_quad(batch=B)
    g = torch.Generator().manual_seed(seed)
    s = QuadState.hover(p)
    x = s.flat() + 0.05 * torch.randn(B, 17, generator=g) * (torch.arange(17) < 13)
    x[:, 6:10] = x[:, 6:10] / x[:, 6:10].norm(dim=-1, keepdim=True)
    cmd = p.hover_rotor_speeds() * (1 + 0.1 * torch.randn(B, 4, generator=g))
    wind = 0.5 * torch.randn(B, 3, generator=g)
    return p, QuadState.from_flat(x), cmd, wind


def test_step_is_advance_of_a_fresh_model_bit_for_bit_and_reuses_it():
    p, s, cmd, wind = _inputs(5)
    ref = advance(vehicle_model(p), s.flat(), cmd, 0.01, default_substeps(p, 0.01), wind, torch.zeros(5, 3),
                  torch.zeros(5, 3))
    for _ in range(2):  # the second call reuses the model the first derived
        assert torch.equal(step(p, s, cmd, 0.01, wind=wind).flat(), ref)
    m1 = integrator.prepared(p, False)[0]
    assert integrator.prepared(p, True)[0] is m1


def test_a_parameter_written_in_place_is_derived_afresh():
    p, s, cmd, _ = _inputs(4)
    p = p.replace(mass=p.mass.clone())  # the preset's fields are broadcast views
    before = step(p, s, cmd, 0.01, substeps=2)
    with torch.no_grad():
        p.mass.mul_(1.5)
    after = step(p, s, cmd, 0.01, substeps=2)
    ref = advance(vehicle_model(p), s.flat(), cmd, 0.01, 2, *(torch.zeros(4, 3),) * 3)
    assert torch.equal(after.flat(), ref) and not torch.equal(after.flat(), before.flat())


def test_gradients_reach_parameters_that_require_grad_on_every_call():
    p, s, cmd, _ = _inputs(3)
    mass = p.mass.clone().requires_grad_(True)
    q = p.replace(mass=mass)
    for _ in range(2):  # a cached model would hold a freed graph on the second backward
        step(q, s, cmd, 0.01, substeps=2).vel[:, 2].sum().backward()
    assert mass.grad is not None and bool((mass.grad != 0).all())


def test_a_model_derived_under_inference_mode_is_not_used_with_autograd():
    p, s, cmd, _ = _inputs(3)
    with torch.inference_mode():
        step(p, s, cmd, 0.01, substeps=2)
    c = cmd.clone().requires_grad_(True)
    step(p, s, c, 0.01, substeps=2).vel.sum().backward()
    assert c.grad is not None and torch.isfinite(c.grad).all()


def test_rollout_per_period_inputs_and_bad_commands():
    p, s, cmd, wind = _inputs(4)
    cmds = cmd.expand(3, 4, 4)
    winds = torch.stack([wind, -wind, 2 * wind])
    out = rollout(p, s, cmds, 0.01, wind=winds)
    x = s
    for k in range(3):
        x = step(p, x, cmds[k], 0.01, wind=winds[k])
        assert torch.equal(out.pos[k + 1], x.pos)
    with pytest.raises(ValueError, match=r"commands must have shape \(T, 4, 4\)"):
        rollout(p, s, cmd, 0.01)


@pytest.mark.slow
def test_compiled_step_and_rollout_match_eager_values_and_gradients():
    """One compile (B = 6, the preset's terms, default substeps, with grad; every substep and period reuses
    the graph): values to float32 round-off over a 20-period rollout and a step, and the gradients of a loss w.r.t. the initial state, the commands and
    a parameter."""
    torch._dynamo.reset()
    B, T = 6, 20
    p0, s, cmd, wind = _inputs(B, seed=3)
    terms = terms_for(p0)

    def run(compile_: bool):
        mass = p0.mass.clone().requires_grad_(True)
        p = p0.replace(mass=mass)
        x0 = s.flat().clone().requires_grad_(True)
        cmds = (cmd * (1 + 0.02 * torch.arange(T)[:, None, None])).requires_grad_(True)
        traj = rollout(p, QuadState.from_flat(x0), cmds, 0.01, wind=wind, terms=terms, compile=compile_)
        one = step(p, QuadState.from_flat(x0), cmds[0], 0.01, wind=wind, terms=terms, compile=compile_)
        loss = traj.pos.square().sum() + traj.quat[-1, :, 1:].square().sum() + one.omega.square().sum()
        loss.backward()
        return traj.flat().detach(), one.flat().detach(), x0.grad, cmds.grad, mass.grad

    torch._dynamo.utils.counters.clear()
    eager, fast = run(False), run(True)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 1  # compiled (not the eager fallback), once
    for a, b in zip(fast, eager):
        torch.testing.assert_close(a, b, rtol=2e-5, atol=1e-5)
