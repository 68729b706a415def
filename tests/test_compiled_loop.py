"""The compiled closed loop (`fly(..., compile=...)`) flies as the eager one, and its gradients match.

geo goes through inductor (the path `eval/run.py --compile` takes, the simulator compiled too); geo-a, l1geo
and indi-a through the `aot_eager` backend (the same dynamo graph capture of the stateful controller and the
same functionalised graph, without inductor's C++ compile, which costs ≈ 40 s per controller on one core).
"""

import warnings

import pytest
import torch

from diffquad import Disturbances, QuadParams, QuadSim
from diffquad.control.registry import make_controller
from diffquad.control.sensors import SensorNoise
from diffquad.evaluation import closed_loop
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import make_trajectory

B = 4


def _flight(name, compile, duration=5.0, sim_compile=False, controller=None, latency=True):
    """A `duration`-s flight of B envs on random primitives with an external force, latency (0 or 1 period;
    `latency`) and sensor noise; returns (recording, controller)."""
    p = QuadParams.large_quad(batch=B)
    traj = make_trajectory("random", B, generator=torch.Generator().manual_seed(0))
    force = 0.3 * torch.randn(B, 3, generator=torch.Generator().manual_seed(2))
    d = Disturbances(force=force, latency_steps=torch.arange(B) % 2 if latency else None)
    sim = QuadSim(p, disturbances=d, compile=sim_compile)
    ctrl = controller if controller is not None else make_controller(name)
    rec = fly(sim, ctrl, traj, p, duration, sensor_noise=SensorNoise(accel=0.05, gyro=0.005, rotor=1.0),
              sensor_generator=torch.Generator().manual_seed(1), compile=compile)
    return rec, ctrl


def _assert_same_flight(fast, ref):
    assert not ref.diverged.any()
    assert (fast.pos - ref.pos).abs().max() < 1e-4  # m, over the whole 5-s flight
    assert (fast.command - ref.command).abs().max() < 0.5  # rad/s, of ≈ 500 rad/s at hover
    assert fast.diverged.tolist() == ref.diverged.tolist()


def test_geo_inductor_closed_loop_matches_eager():
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    ref, _ = _flight("geo", False)
    fast, _ = _flight("geo", True, sim_compile=True)
    _assert_same_flight(fast, ref)
    assert (fast.pos - ref.pos).abs().max() > 0  # the compiled graphs really ran (inductor rounds differently)
    # one graph for the controller's period, one for the simulator's substep: no recompile over 500 periods
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 2


@pytest.mark.parametrize("name", ["geo-a", "l1geo", "indi-a"])
def test_stateful_controllers_compile_without_breaks_and_match_eager(name):
    torch._dynamo.utils.counters.clear()
    ref, _ = _flight(name, False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a graph break would warn and fall back to eager
        fast, _ = _flight(name, "aot_eager")
    _assert_same_flight(fast, ref)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 1


def test_gradient_through_compiled_loop_matches_eager():
    """d(mean squared tracking error of a 0.5-s flight) / d(geo's gains), inductor against eager (no latency:
    the latency ring buffer is written in place, which autograd does not allow through its gather)."""
    grads = []
    for compile in (False, True):
        ctrl = make_controller("geo")
        ctrl.gains.requires_grad_()
        rec, _ = _flight("geo", compile, duration=0.5, controller=ctrl, latency=False)
        loss = ((rec.pos - rec.pos_des) ** 2).sum(-1).mean()
        loss.backward()
        grads.append(torch.cat([g.grad for g in ctrl.gains.parameters()]))
    eager, fast = grads
    assert eager.abs().max() > 0
    torch.testing.assert_close(fast, eager, rtol=1e-3, atol=1e-3 * eager.abs().max().item())


class _BreakingGeo:
    """geo with a host sync in its step: dynamo cannot capture it as one graph."""

    def __init__(self):
        self.inner = make_controller("geo")
        self.name, self.output_level, self.dt = "breaking", self.inner.output_level, self.inner.dt

    def reset(self, reference_params, env_ids=None):
        self.inner.reset(reference_params, env_ids)

    def __call__(self, obs, ref):
        if float(obs.state.pos.sum()) > 1e9:  # .item(): a graph break
            raise RuntimeError("unreachable")
        return self.inner(obs, ref)


def test_controller_that_cannot_compile_flies_eagerly_warned_once():
    closed_loop._eager_only.discard(("_BreakingGeo", "eager"))
    ref, _ = _flight("geo", False, duration=0.2)
    with pytest.warns(RuntimeWarning, match="_BreakingGeo failed"):
        fast, _ = _flight(None, "eager", duration=0.2, controller=_BreakingGeo())
    assert torch.equal(fast.pos, ref.pos)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # said once per process
        again, _ = _flight(None, "eager", duration=0.2, controller=_BreakingGeo())
    assert torch.equal(again.pos, ref.pos)


class _CountingTrajectory:
    """A trajectory that counts its evaluations (per-instant calls and grid calls)."""

    def __init__(self, traj):
        self.traj, self.calls, self.grid_calls = traj, 0, 0

    def __call__(self, t):
        self.calls += 1
        return self.traj(t)

    def at_grid(self, t):
        self.grid_calls += 1
        return self.traj.at_grid(t)


def test_compiled_loop_evaluates_the_reference_in_chunks_with_the_eager_values():
    """Compiled, the reference is evaluated many instants per call (`recorder.RefGrid`) at the times the
    clock shows: the recorded reference equals the eager loop's bit for bit; eager, one call per instant."""
    from diffquad.evaluation import recorder

    n = 250  # periods of the 2.5-s flight
    p = QuadParams.large_quad(batch=B)
    recs = {}
    for compile in (False, "aot_eager"):
        traj = _CountingTrajectory(make_trajectory("random", B, generator=torch.Generator().manual_seed(0)))
        with warnings.catch_warnings():
            # a fallback to the eager loop warns: geo must get graphs of its own after the stateful
            # controllers' tests above (one compiled `_control` per kind: with one shared dynamo cache the
            # lookup of indi-a's graphs raised AttributeError `G` on this geo controller: it flew eagerly)
            warnings.simplefilter("error", RuntimeWarning)
            recs[compile] = fly(QuadSim(p), make_controller("geo"), traj, p, n * 0.01, compile=compile)
        if compile:
            assert traj.calls == 0 and traj.grid_calls == -(-(n + 1) // recorder.CHUNK)
        else:
            assert (traj.calls, traj.grid_calls) == (n + 1, 0)
    for name in ("pos_des", "yaw_des"):
        assert torch.equal(getattr(recs[False], name), getattr(recs["aot_eager"], name))

