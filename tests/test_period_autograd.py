"""The whole period as one graph with autograd (`fly(..., compile="graph")`, `train/tune_gains.py --compile
graph`): the same flight, loss and gains' gradient as the eager loop, the exported period reused from disk,
and the option's plumbing (the tuning default stays the per-period loop; bad combinations exit 2).

The fast tests run the exported period's ATen graph under eager autograd (`COMPILER` = the module itself:
the export, the layout of inputs and outputs, the draws and the chain of periods are what is checked); the
`slow` one compiles it with AOT autograd (`aot_eager`: the front end inductor uses, without the C++
compile); inductor's component-wise graph of a tuning batch (minutes per graph on one core) is opt-in
(`DIFFQUAD_TEST_GRAPH=1`). One RK4 substep and a few periods keep the export short.
"""

from __future__ import annotations

import importlib.util
import os
import warnings
from pathlib import Path

import pytest
import torch

from diffquad import Disturbances, QuadParams, QuadSim
from diffquad.control.registry import make_controller
from diffquad.control.sensors import SensorNoise
from diffquad.evaluation import period_autograd, period_graph
from diffquad.evaluation.closed_loop import fly
from diffquad.optim import problem as problem_mod
from diffquad.optim.rollout import GradConfig, check_compile
from diffquad.trajectories import make_trajectory

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def graph_cache(tmp_path_factory):
    """One cache folder for the module's tests (the second loads what the first saved)."""
    return tmp_path_factory.mktemp("diffquad_cache")


class _Counting:
    """A `COMPILER` that runs the flat module as it is (eager autograd through its ATen ops), counting the
    periods it runs."""

    def __init__(self) -> None:
        self.compiles, self.calls = 0, 0

    def __call__(self, gm, inputs):
        self.compiles += 1

        def run(*flat):
            self.calls += 1
            return gm(*flat)

        return run


@pytest.fixture
def compiler(monkeypatch, graph_cache):
    c = _Counting()
    monkeypatch.setattr(period_autograd, "COMPILER", c)
    monkeypatch.setenv("DIFFQUAD_CACHE", str(graph_cache))
    period_autograd._compiled.clear()
    period_autograd._failed.clear()
    yield c
    period_autograd._compiled.clear()


_FLOWN = {}
PERIODS = 6


def _loss_and_grad(B: int, compile, periods: int = PERIODS, substeps: int | None = 1):
    """A flight of geo on random primitives with latency (0 or 1 period), a force, motor and sensor noise,
    its gains requiring grad → (mean squared tracking error, its gradient in the gains, recording)."""
    p = QuadParams.large_quad(batch=B)
    d = Disturbances(force=0.3 * torch.randn(B, 3, generator=torch.Generator().manual_seed(2)),
                     latency_steps=torch.arange(B) % 2, motor_noise_std=5.0)
    sim = QuadSim(p, substeps=substeps, disturbances=d, generator=torch.Generator().manual_seed(3))
    ctrl = make_controller("geo")
    ctrl.gains.requires_grad_()
    traj = make_trajectory("random", B, generator=torch.Generator().manual_seed(0))
    noise = SensorNoise(accel=0.05, gyro=0.005, rotor=1.0)
    rec = fly(sim, ctrl, traj, p, periods * sim.dt, sensor_noise=noise,
              sensor_generator=torch.Generator().manual_seed(1), compile=compile)
    loss = ((rec.pos - rec.pos_des) ** 2).sum(-1).mean()
    loss.backward()
    return loss.detach(), torch.cat([g.grad for g in ctrl.gains.parameters()]), rec


def _assert_matches(eager, graph, rtol: float) -> None:
    (loss_e, g_e, rec_e), (loss_c, g_c, rec_c) = eager, graph
    assert not rec_e.diverged.any()
    assert (rec_c.pos - rec_e.pos).abs().max() < 1e-5
    assert float(loss_c) == pytest.approx(float(loss_e), rel=rtol)
    assert float(g_e.abs().max()) > 0
    assert torch.allclose(g_c, g_e, rtol=10 * rtol, atol=10 * rtol * float(g_e.abs().max())), (g_c, g_e)


def test_graph_flight_loss_and_gradient_match_eager(compiler):
    eager = _loss_and_grad(4, False)
    graph = _loss_and_grad(4, "graph")
    _FLOWN["graph"] = graph[:2]
    assert len(period_autograd._compiled) == 1 and compiler.compiles == 1
    assert compiler.calls == PERIODS - 1  # every period after the eager first one ran through the graph
    _assert_matches(eager, graph, 1e-5)


def test_the_exported_period_is_loaded_from_disk_by_a_later_process(compiler, monkeypatch):
    if "graph" not in _FLOWN:
        pytest.skip("needs the previous test's saved period")
    assert list(period_autograd.graph_dir().glob("*.gm"))

    def no_trace(*a, **k):
        raise AssertionError("traced again instead of loading the saved period")

    monkeypatch.setattr(period_graph, "trace", no_trace)  # _compiled is empty, as a new process finds it
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to the eager loop would warn
        loss, g, _ = _loss_and_grad(4, "graph")
    assert compiler.calls == PERIODS - 1
    assert float(loss) == float(_FLOWN["graph"][0])
    assert torch.equal(g, _FLOWN["graph"][1])


@pytest.mark.slow
def test_aot_autograd_compiled_period_matches_eager(monkeypatch, tmp_path):
    from torch._dynamo.backends.debugging import aot_eager

    monkeypatch.setattr(period_autograd, "COMPILER", aot_eager)
    monkeypatch.setenv("DIFFQUAD_CACHE", str(tmp_path))
    monkeypatch.setattr(period_autograd, "_compiled", {})
    monkeypatch.setattr(period_autograd, "_failed", set())
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        graph = _loss_and_grad(4, "graph")
    assert len(period_autograd._compiled) == 1
    _assert_matches(_loss_and_grad(4, False), graph, 1e-5)


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("DIFFQUAD_TEST_GRAPH") != "1", reason="DIFFQUAD_TEST_GRAPH=1 (minutes)")
def test_component_wise_inductor_graph_matches_eager(monkeypatch, tmp_path):
    monkeypatch.setenv("DIFFQUAD_CACHE", str(tmp_path))
    monkeypatch.setattr(period_autograd, "_compiled", {})
    B = period_autograd.MIN_BATCH
    graph = _loss_and_grad(B, "graph", periods=50, substeps=None)
    assert len(period_autograd._compiled) == 1
    _assert_matches(_loss_and_grad(B, False, periods=50, substeps=None), graph, 1e-4)


# ---------------------------------------------------------------------- the option's plumbing
def test_check_compile_names_the_allowed_values():
    for ok in (False, True, "graph"):
        check_compile(ok, GradConfig())
    with pytest.raises(ValueError, match="'graph'.*got 'aoti'"):
        check_compile("aoti")
    with pytest.raises(ValueError, match="got 1"):
        check_compile(1)
    with pytest.raises(ValueError, match="without gradient shaping.*decay 0.9"):
        check_compile("graph", GradConfig(decay=0.9))


@pytest.fixture(scope="module")
def tune():
    spec = importlib.util.spec_from_file_location("tune_gains_graph", ROOT / "train" / "tune_gains.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_tune_gains_compile_flag(tune, capsys, tmp_path):
    """The default stays the per-period loop (True); --compile graph asks for the graph; --no_compile alone
    the eager loop; a combination the graph cannot fly exits 2 before anything runs."""
    parse = tune.build_parser().parse_args
    base = ["--controller", "geo"]
    assert tune.options(parse(base)).compile is True
    assert tune.options(parse([*base, "--compile", "graph"])).compile == "graph"
    assert tune.options(parse([*base, "--no_compile"])).compile is False
    for extra, message in ((["--no_compile", "--compile", "graph"], "takes no --compile graph"),
                           (["--compile", "graph", "--grad_decay", "0.9"], "without gradient shaping"),
                           (["--compile", "graph", "--window", "1"], "without gradient shaping")):
        with pytest.raises(SystemExit) as e:
            tune.main([*base, *extra, "--out", str(tmp_path / "x.json")])
        assert e.value.code == 2
        assert message in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_problem_flies_training_and_heldout_through_the_graph(monkeypatch):
    """`Problem(compile="graph")`: the differentiable step and the held-out score (the same batch size: one
    graph) fly "graph"; the gradient-free recordings the per-period loop."""
    seen = []

    def fake(flight, grad=None, compile=False):
        seen.append(compile)
        raise _Stop

    class _Stop(Exception):
        pass

    monkeypatch.setattr(problem_mod, "fly_flight", fake)
    prob = problem_mod.Problem(None, lambda v, t: _FakeFlight(), None, None, compile="graph")
    prob.values = lambda z: {}
    for call in (lambda: prob.loss_grad(torch.zeros(1), None), lambda: prob.score(torch.zeros(1), _Trials()),
                 lambda: prob.recordings([torch.zeros(1)], None)):
        with pytest.raises(_Stop):
            call()
    assert seen == ["graph", "graph", True]
    with pytest.raises(ValueError, match="without gradient shaping"):
        problem_mod.Problem(None, None, None, None, grad=GradConfig(window=1.0), compile="graph")


class _FakeFlight:
    disturbances, horizon, env_seconds = None, 1.0, 1.0


class _Trials:
    pass


def test_a_long_build_is_announced_and_a_short_one_is_not(monkeypatch):
    """`announced`: a block still running after NOTICE_AFTER_S says so (and its time at the end); a block
    that ends before says nothing."""
    lines, seen = [], __import__("threading").Event()

    def notice(line):
        lines.append(line)
        seen.set()

    monkeypatch.setattr(period_autograd, "NOTICE", notice)
    monkeypatch.setattr(period_autograd, "NOTICE_AFTER_S", 60.0)
    with period_autograd.announced("building the compiled period of geo for 64 envs"):
        pass
    assert lines == []
    monkeypatch.setattr(period_autograd, "NOTICE_AFTER_S", 0.01)
    with period_autograd.announced("building the compiled period of geo for 64 envs"):
        assert seen.wait(30)  # the block is still running when the notice comes
    assert lines[0] == "building the compiled period of geo for 64 envs..."
    assert lines[1].startswith("building the compiled period of geo for 64 envs: done in ") and len(lines) == 2
