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
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    eager, fast = QuadSim(p, disturbances=d), QuadSim(p, disturbances=d, compile=True)
    assert fast.substeps >= 2  # the substeps share one graph
    cmd = p.hover_rotor_speeds() * (1 + 0.05 * torch.rand(B, 4, generator=gen))
    bad = cmd.clone()
    bad[3] = float("nan")
    for k in range(6):
        c = bad if k == 2 else cmd
        eager.step(c)
        fast.step(c)
    torch.testing.assert_close(fast.state.flat(), eager.state.flat(), rtol=1e-5, atol=1e-5)
    assert fast.diverged.tolist() == eager.diverged.tolist() == [i == 3 for i in range(B)]
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 1  # no recompile, e.g. on aliased inputs


@pytest.mark.parametrize("substeps", [1, 2, 3])
def test_substep_period_is_the_control_period_bit_for_bit(substeps):
    """The compiled path's period (`substep_period`: one masked substep per call, the noise in the last one)
    gives eagerly the very bits of `control_period`, with clipped motor noise, a command beyond the motor
    range and an env that goes non-finite (frozen at its period-start state and flagged) or was flagged."""
    from diffquad.core.dynamics import ALL_TERMS, vehicle_model
    from diffquad.core.sim import control_period, masked_substep, substep_period
    from diffquad.core.state import QuadState

    B = 6
    p = QuadParams.hummingbird(batch=B)
    m = vehicle_model(p)
    gen = torch.Generator().manual_seed(1)
    x = QuadState.hover(p).flat()
    x = x + 0.05 * torch.randn(x.shape, generator=gen) * (torch.arange(17) < 13)
    x[:, 6:10] = x[:, 6:10] / x[:, 6:10].norm(dim=-1, keepdim=True)
    cmd = p.hover_rotor_speeds() * (1 + 0.3 * torch.randn(B, 4, generator=gen))
    cmd[0] = 1e5  # beyond ω_max: clipped
    cmd[2] = float("nan")  # goes non-finite
    noise = 400.0 * torch.randn(B, 4, generator=gen)  # large enough to hit the clip
    wind, force, torque = (0.3 * torch.randn(B, 3, generator=gen) for _ in range(3))
    diverged = torch.tensor([False, False, False, True, False, False])
    period = substep_period(masked_substep)
    for rn, clip in ((noise, True), (noise, False), (None, False)):
        ref = control_period(m, x, cmd, 0.01, substeps, wind, force, torque, ALL_TERMS, rn, diverged, clip)
        got = period(m, x, cmd, 0.01, substeps, wind, force, torque, ALL_TERMS, rn, diverged, clip)
        assert torch.equal(got[0], ref[0]) and torch.equal(got[1], ref[1])
        assert got[1].tolist() == [False, False, True, True, False, False]
        assert torch.equal(got[0][2:4], x[2:4])


def test_a_failing_compile_falls_back_to_eager_with_a_warning(monkeypatch):
    """Where torch.compile cannot build (no C++ compiler, no Triton) the simulator warns once, naming the error,
    and steps eagerly: the same numbers as an eager simulator, bit for bit."""
    calls = []

    def broken_compile(fn, **kwargs):
        def compiled(*args, **kw):
            calls.append(1)
            raise RuntimeError("InvalidCxxCompiler: no working C++ compiler found")
        return compiled

    monkeypatch.setattr(torch, "compile", broken_compile)
    B = 4
    p = QuadParams.large_quad(batch=B)
    eager, fallback = QuadSim(p), QuadSim(p, compile=True)
    cmd = p.hover_rotor_speeds() * 1.01
    with pytest.warns(RuntimeWarning, match="torch.compile of the simulator failed .*InvalidCxxCompiler"):
        fallback.step(cmd)
    eager.step(cmd)
    for _ in range(3):
        eager.step(cmd)
        fallback.step(cmd)
    assert calls == [1]  # tried once, then eager for good
    assert torch.equal(fallback.state.flat(), eager.state.flat())


def test_training_compiles_phase_one_only_when_asked():
    """`train/xadap.py --compile_sim` steps phase 1's simulator compiled (`TrainConfig.compile_sim`, off by
    default), and a task config carries the choice to its simulator (eager unless asked)."""
    from diffquad.envs.task import QuadTask, TaskConfig
    from policies.xadap.step import task_spec
    from policies.xadap.outer_loop import TiltPrioritizedLoop
    from policies.xadap.training import TrainConfig, _make_runner, task_config

    assert TrainConfig().compile_sim is False and TaskConfig().compile is False
    assert task_config(TrainConfig(compile_sim=True), 8).compile is False  # phase 2's task
    runner = _make_runner(TrainConfig(num_envs=8, compile_sim=True), None)  # builds, does not step: nothing compiles
    assert runner.env.task.cfg.compile is True
    from diffquad.core.sim import control_period

    assert runner.env.task.sim._period is not control_period
    assert QuadTask(TaskConfig(num_envs=8), task_spec(TiltPrioritizedLoop())).sim._period is control_period
