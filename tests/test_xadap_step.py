"""xadap's one step (policies.xadap.step): the training task and the deployed controller run the same code, and
a flight of it is differentiable."""

import torch
from test_xadap import random_policy  # pytest puts tests/ on sys.path

from diffquad import QuadParams, QuadSim
from diffquad.control.registry import make_controller
from diffquad.control.sensors import observe
from diffquad.core.state import QuadState
from diffquad.envs import QuadTask, TaskConfig
from diffquad.envs.task import action_to_rotor_speeds
from diffquad.trajectories import make_trajectory
from policies.xadap.checkpoint import load_policy, save_policy
from policies.xadap.interface import OBS_DIM, mix_actions
from policies.xadap.outer_loop import OuterLoop, TiltPrioritizedLoop
from policies.xadap.step import XAdapObservation, XAdapStep, task_spec


def test_training_task_and_controller_give_identical_observations_histories_and_actions(tmp_path):
    """The training task (phase 2: the student acts with `output(obs, latent(history))`, the latent refreshed every
    `latent_every` steps) and `XAdapController` on the same flight (the controller flies the task's simulator,
    with the loop of the checkpoint, which is the training's: k_p, integral action with its anti-windup, drag
    compensation from the filtered specific force) see bit-identical observations and histories and give
    bit-identical actions and rotor speeds, through the reset of one env inside a step (as in training); the
    integral, the drag estimate and the rate change ΔΩ are all at work (non-zero)."""
    H, B, every = 48, 4, 2
    pol = random_policy(4, H)
    # low anti-windup bounds: the clips act within the flight
    loop = TiltPrioritizedLoop(max_integral_acc=0.05, yaw_integral_gain=2.0, max_yaw_integral_rate=0.01)
    assert loop.drag_compensation and all(v > 0 for v in loop.integral_gain) and loop.kp == (8.0, 8.0, 30.0)
    f = save_policy(tmp_path / "x.pt", pol, loop, 0.01, latent_every=every)
    ctrl = make_controller("xadap", checkpoint=f)
    assert ctrl.outer == loop
    task = QuadTask(TaskConfig(num_envs=B, history=H, trajectory_pool=8, seed=3), task_spec(ctrl.outer))
    seen = []
    ctrl.step.register_forward_pre_hook(lambda module, args: seen.append(args[0].clone()))
    ctrl.reset(task.sim.params)
    obs, z = task.observations(), None
    done = torch.zeros(B, dtype=torch.bool)
    for k in range(30):
        if done.any():
            ctrl.reset(task.sim.params, done)
        cmd = ctrl(observe(task.sim), task.traj(task.sim.t))
        assert torch.equal(seen[-1], obs["policy"])
        o = ctrl.outer_loop  # the same outer-loop state
        assert torch.equal(o.integral, task.observer.outer.integral)
        assert torch.equal(o.yaw_integral, task.observer.outer.yaw_integral)
        assert torch.equal(o.filter.state, task.observer.outer.filter.state)
        hist = obs["history"].view(B, H, OBS_DIM)
        window = ctrl.step.window().transpose(1, 2)  # the controller keeps the embedded history
        assert torch.equal(window, pol.embed(hist))
        with torch.no_grad():
            if k % every == 0:
                z = pol.latent(hist)
            u = pol.output(obs["policy"], z)
        assert torch.equal(ctrl.step.u, u) and torch.equal(ctrl.latent, z)
        assert torch.equal(cmd.rotor_speeds, action_to_rotor_speeds(mix_actions(u), task.sim.params.omega_max))
        if k == 17:  # env 1 far from its reference: the step terminates and resets it
            task.sim.state.pos[1] += 10.0
        obs, _, terminated, truncated = task.step(u)
        done = terminated | truncated
        assert k != 17 or bool(done[1])
    assert float(seen[-1][:, 4:8].abs().max()) > 0.1  # the commands are not all zero
    assert float(seen[-1][:, 12:15].abs().max()) > 1e-3  # ΔΩ is observed
    assert float(o.filter.state.abs().max()) > 1e-3  # the drag estimate acts
    lim = o.limit  # some integral component sits on its anti-windup bound
    assert bool(((o.integral.abs() - lim).abs() < 1e-6).any()) and bool((o.integral.abs() > 0).all())
    assert bool(((o.yaw_integral.abs() - o.yaw_limit).abs() < 1e-6).any())  # the heading integral too


def _flight(policy, mass, steps=20):
    """RMSE (m) of a short hover of xadap's step (`XAdapObservation` + `XAdapStep`, float64) on a vehicle of
    mass `mass` [1], from an offset start."""
    f64 = torch.float64
    p = QuadParams.preset("aqb_quad", batch=2, dtype=f64)
    p = p.replace(mass=mass.expand(2))
    sim = QuadSim(p)
    sim.reset(state=QuadState.hover(p, pos=torch.tensor([0.1, -0.05, 0.05], dtype=f64).expand(2, 3)))
    outer, traj = OuterLoop(TiltPrioritizedLoop(), 2, 0.01, dtype=f64), make_trajectory("hover", 2, dtype=f64)
    build = XAdapObservation(2, 0.01, dtype=f64)
    step = XAdapStep(policy, latent_every=3)
    prev = torch.zeros(2, 4, dtype=f64)
    fresh = torch.ones(2, dtype=torch.bool)
    err = []
    for k in range(steps):
        s = sim.state
        ref = traj(sim.t)
        f = sim.specific_force()
        thrust, rates = outer(s, ref, f, fresh)
        x = build(s.omega, f, thrust, rates, prev, torch.full((2,), k), fresh)
        fresh = torch.zeros_like(fresh)
        prev = step(x)
        sim.step(action_to_rotor_speeds(prev, p.omega_max))
        err.append((sim.state.pos - ref.pos).pow(2).sum(-1))
    return torch.stack(err).mean().sqrt()


def test_gradient_through_an_xadap_flight_matches_finite_differences():
    """d RMSE / d vehicle mass and d RMSE / d a policy weight through 20 periods of xadap's step (outer loop with
    integral and drag filter included; the shipped weights) equal float64 central differences."""
    pol = load_policy()[0].double()
    weight = pol.head[-1].bias
    mass = torch.tensor([0.8], dtype=torch.float64, requires_grad=True)
    loss = _flight(pol, mass)
    g_mass, g_w = torch.autograd.grad(loss, (mass, weight))
    eps = 1e-6
    with torch.no_grad():
        fd_mass = (_flight(pol, mass + eps) - _flight(pol, mass - eps)) / (2 * eps)
        fd_w = torch.zeros(4, dtype=torch.float64)
        for i in range(4):
            weight[i] += eps
            hi = _flight(pol, mass)
            weight[i] -= 2 * eps
            lo = _flight(pol, mass)
            weight[i] += eps
            fd_w[i] = (hi - lo) / (2 * eps)
    assert float(g_mass.abs()) > 1e-4 and float(g_w.abs().max()) > 1e-4
    torch.testing.assert_close(g_mass, fd_mass.reshape(1), rtol=1e-5, atol=1e-8)
    torch.testing.assert_close(g_w, fd_w, rtol=1e-5, atol=1e-8)


def test_the_step_writes_the_same_history_with_and_without_gradients():
    """With gradients flowing the history is updated out of place; without, in place: the same values."""
    pol = random_policy(6)
    x = torch.randn(30, 3, OBS_DIM, generator=torch.Generator().manual_seed(0))
    a_plain, a_grad = XAdapStep(pol, 2), XAdapStep(pol, 2)
    for k in range(30):
        with torch.no_grad():
            out = a_plain(x[k])
        out_g = a_grad(x[k].clone().requires_grad_())
        assert out_g.requires_grad and torch.equal(out, out_g.detach())
    assert torch.equal(a_plain.ring, a_grad.ring.detach())

