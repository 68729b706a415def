"""The whole period as one compiled graph with autograd (`fly(..., compile="graph")`, the tuning's compiled
path): the same flight, loss and gains' gradient as the eager loop, and the exported period reused from disk.

The graph is compiled here by AOT autograd without inductor (`aot_eager`: the same exported, functional ATen
graph differentiated the same way, without the C++ compile that takes minutes per graph on one core); the
inductor-compiled, component-wise graph of a tuning batch is opt-in (`DIFFQUAD_TEST_GRAPH=1`).
"""

from __future__ import annotations

import os
import warnings

import pytest
import torch

from diffquad import Disturbances, QuadParams, QuadSim
from diffquad.control.registry import make_controller
from diffquad.control.sensors import SensorNoise
from diffquad.evaluation import period_autograd, period_graph
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import make_trajectory


@pytest.fixture(scope="module")
def graph_cache(tmp_path_factory):
    """One cache folder for the module's tests (the second loads what the first saved)."""
    return tmp_path_factory.mktemp("diffquad_cache")


@pytest.fixture
def aot_eager(monkeypatch, graph_cache):
    from torch._dynamo.backends.debugging import aot_eager as backend

    monkeypatch.setattr(period_autograd, "COMPILER", backend)
    monkeypatch.setenv("DIFFQUAD_CACHE", str(graph_cache))
    period_autograd._compiled.clear()
    period_autograd._failed.clear()
    yield
    period_autograd._compiled.clear()


_FLOWN = {}


def _loss_and_grad(B: int, compile, duration: float = 0.3):
    """A flight of geo on random primitives with latency (0 or 1 period), a force, motor and sensor noise,
    its gains requiring grad → (mean squared tracking error, its gradient in the gains, recording)."""
    p = QuadParams.large_quad(batch=B)
    d = Disturbances(force=0.3 * torch.randn(B, 3, generator=torch.Generator().manual_seed(2)),
                     latency_steps=torch.arange(B) % 2, motor_noise_std=5.0)
    sim = QuadSim(p, disturbances=d, generator=torch.Generator().manual_seed(3))
    ctrl = make_controller("geo")
    ctrl.gains.requires_grad_()
    traj = make_trajectory("random", B, generator=torch.Generator().manual_seed(0))
    rec = fly(sim, ctrl, traj, p, duration, sensor_noise=SensorNoise(accel=0.05, gyro=0.005, rotor=1.0),
              sensor_generator=torch.Generator().manual_seed(1), compile=compile)
    loss = ((rec.pos - rec.pos_des) ** 2).sum(-1).mean()
    loss.backward()
    return loss.detach(), torch.cat([g.grad for g in ctrl.gains.parameters()]), rec


def test_graph_flight_loss_and_gradient_match_eager(aot_eager):
    loss_e, g_e, rec_e = _loss_and_grad(4, False)
    loss_c, g_c, rec_c = _loss_and_grad(4, "graph")
    _FLOWN["graph"] = (loss_c, g_c)
    assert len(period_autograd._compiled) == 1  # the period really was exported and compiled
    assert not rec_e.diverged.any()
    assert 0 < (rec_c.pos - rec_e.pos).abs().max() < 1e-5
    assert float(loss_c) == pytest.approx(float(loss_e), rel=1e-5)
    assert float(g_e.abs().max()) > 0
    assert torch.allclose(g_c, g_e, rtol=1e-4, atol=1e-6 * float(g_e.abs().max())), (g_c, g_e)


def test_the_exported_period_is_loaded_from_disk_by_a_later_process(aot_eager, monkeypatch):
    if "graph" not in _FLOWN:
        pytest.skip("needs the previous test's saved period")
    assert list(period_autograd.graph_dir().glob("*.gm"))

    def no_trace(*a, **k):
        raise AssertionError("traced again instead of loading the saved period")

    monkeypatch.setattr(period_graph, "trace", no_trace)  # _compiled is empty, as a new process finds it
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to the eager loop would warn
        loss, g, _ = _loss_and_grad(4, "graph")
    assert float(loss) == float(_FLOWN["graph"][0])
    assert torch.equal(g, _FLOWN["graph"][1])


@pytest.mark.skipif(os.environ.get("DIFFQUAD_TEST_GRAPH") != "1", reason="DIFFQUAD_TEST_GRAPH=1 (minutes)")
def test_component_wise_inductor_graph_matches_eager(monkeypatch, tmp_path):
    monkeypatch.setenv("DIFFQUAD_CACHE", str(tmp_path))
    B = period_autograd.MIN_BATCH
    loss_e, g_e, rec_e = _loss_and_grad(B, False, duration=0.5)
    loss_c, g_c, rec_c = _loss_and_grad(B, "graph", duration=0.5)
    assert (rec_c.pos - rec_e.pos).abs().max() < 1e-4
    assert float(loss_c) == pytest.approx(float(loss_e), rel=1e-4)
    assert torch.allclose(g_c, g_e, rtol=1e-3, atol=1e-3 * float(g_e.abs().max())), (g_c, g_e)
