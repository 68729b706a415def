"""Gradients through the simulator: gradcheck (float64 finite differences) and long-horizon finiteness."""

import pytest
import torch

from diffquad import QuadParams, QuadState, rollout
from diffquad.core.vehicles import PRESETS

F64 = torch.float64


def _state(B, gen, p):
    q = torch.tensor([[1.0, 0.02, -0.03, 0.1]], dtype=F64).expand(B, 4)
    q = q / q.norm(dim=-1, keepdim=True)
    return QuadState(
        pos=0.1 * torch.randn(B, 3, generator=gen, dtype=F64),
        vel=0.5 * torch.randn(B, 3, generator=gen, dtype=F64),
        quat=q.clone(),
        omega=0.3 * torch.randn(B, 3, generator=gen, dtype=F64),
        rotor=p.hover_rotor_speeds().detach() * (1 + 0.05 * torch.rand(B, 4, generator=gen, dtype=F64)),
    )


def test_gradcheck_20_step_rollout_wrt_state_commands_and_params():
    gen = torch.Generator().manual_seed(0)
    B, T = 1, 20
    p0 = QuadParams.large_quad(batch=B, dtype=F64)
    s0 = _state(B, gen, p0)
    cmd = p0.hover_rotor_speeds().detach() * (1 + 0.1 * torch.rand(T, B, 4, generator=gen, dtype=F64))
    wind = torch.randn(B, 3, generator=gen, dtype=F64)
    # rotor drag on too, so that term's gradient is checked
    rotor_drag = torch.tensor([1e-5, 1e-5, 2e-5], dtype=F64)

    def f(pos, vel, omega, rotor, commands, mass, k_thrust, drag):
        p = QuadParams.from_dict(
            {**PRESETS["large_quad"], "mass": mass, "k_thrust": k_thrust, "drag": drag, "rotor_drag": rotor_drag},
            batch=B, dtype=F64,
        )
        s = QuadState.unchecked(pos, vel, s0.quat, omega, rotor)
        out = rollout(p, s, commands, dt=0.01, wind=wind)
        return out.pos[-1], out.quat[-1], out.omega[-1]

    inputs = (
        s0.pos.clone().requires_grad_(),
        s0.vel.clone().requires_grad_(),
        s0.omega.clone().requires_grad_(),
        s0.rotor.clone().requires_grad_(),
        cmd.clone().requires_grad_(),
        torch.tensor([0.8], dtype=F64, requires_grad=True),
        torch.tensor(7.64e-6, dtype=F64, requires_grad=True),
        torch.tensor([0.62, 0.6, 0.5], dtype=F64, requires_grad=True),
    )
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)


def test_gradients_finite_over_500_steps():
    gen = torch.Generator().manual_seed(1)
    B, T = 8, 500
    p = QuadParams.large_quad(batch=B)
    s0 = QuadState.hover(p)
    base = p.hover_rotor_speeds().detach()
    cmd = (base * (1 + 0.01 * torch.randn(T, B, 4, generator=gen))).requires_grad_()
    mass = p.mass.clone().requires_grad_()
    out = rollout(p.replace(mass=mass), s0, cmd, dt=0.01)
    loss = out.pos.pow(2).sum(-1).mean()
    loss.backward()
    assert torch.isfinite(cmd.grad).all() and torch.isfinite(mass.grad).all()
    assert cmd.grad.abs().sum() > 0 and mass.grad.abs().sum() > 0


def _directional_check(controller, experiment, motor_noise=0.0, horizon=0.6):
    """d loss / d z (autograd) of a tuning problem along a fixed direction against the central difference of
    the float64 loss, and the loss it flies: a rollout through `experiment` (and motor noise), the same noise
    and wind draws for every evaluation (the simulator is re-seeded per rollout)."""
    import math

    from diffquad.optim import Problem, TrialStream
    from diffquad.optim import gains as tuning

    from diffquad.evaluation.resolve import resolve

    run = resolve("clean", experiment=experiment, seed=0, num_trials=2, duration=horizon, dtype=F64,
                  motor_noise=motor_noise)
    stream = TrialStream(run, 2, horizon)
    base = tuning.gains_class(controller)()
    space = tuning.gain_space(controller)
    prob = Problem(space, tuning.make_builder(controller, base, dtype=F64), stream, stream.heldout(), dtype=F64)
    z0 = space.encode(base.as_dict())
    trials = stream(1)
    r = prob.loss_grad(z0, trials)
    d = torch.randn(z0.shape, generator=torch.Generator().manual_seed(5), dtype=F64)
    d = d / d.norm()
    h = 1e-6  # l1geo's loss curves fast: h = 1e-5 is 1e-4 off, 1e-6 and 1e-7 agree with autograd to 1e-6
    (lp, lm), _ = prob.losses([z0 + h * d, z0 - h * d], trials)
    fd = (lp - lm) / (2 * h)
    analytic = float((r.grad * d).sum())
    assert math.isfinite(r.loss) and abs(fd) > 1e-9, (controller, experiment, fd)
    assert analytic == pytest.approx(fd, rel=1e-4, abs=1e-12), (controller, experiment, analytic, fd)
    return r


@pytest.mark.slow
@pytest.mark.parametrize("controller, experiment, noise", [("geo-a", "wind", 0.0), ("l1geo", "latency", 0.0),
                                                           ("indi-a", "no", 20.0)])
def test_controller_gradients_match_finite_differences_through_disturbances(controller, experiment, noise):
    """The tuner's controllers other than geo (tests/test_tune_optim.py checks geo) against float64 central
    differences, each through one disturbance the tuner offers: geo-a in Dryden wind, l1geo with 0.02 s of
    actuation latency (backward through the latency buffer), indi-a with 20 rad/s motor noise."""
    _directional_check(controller, experiment, noise, horizon=0.5)
