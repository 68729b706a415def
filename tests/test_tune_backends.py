"""Tuning through each compiled path with a cheap backend: one iteration of the tuning problem
(`diffquad.optim.tune.build_problem`, the robust default objective: latency draws, model uncertainty, rotor
effectiveness, heading term) gives the eager tuning's loss, gradient and held-out score to float32 round-off.

The suite does not compile a tuning batch with inductor (minutes per graph on one core: the opt-in tests of
`tests/test_tune_compiled.py` and `tests/test_period_autograd.py`), so each `--compile` choice of
`train/tune_gains.py` is checked here with the graph capture it uses and a backend without the C++ compile:
`--compile loop` with dynamo's graphs run by `aot_eager` (the same functionalised graphs inductor gets),
`--compile graph` with the exported period's flat module (the one inductor compiles) run under eager
autograd: the export, its inputs and outputs, the draws and the chain of periods of a tuning flight; the same
module through AOT autograd (`aot_eager`) is `tests/test_period_autograd.py`'s flight test.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from tuning_problems import assert_same_gradient, assert_same_score, problems

from diffquad.evaluation import closed_loop, period_autograd


def _assert_same_iteration(eager, fast, z0) -> None:
    (pe, se), (pc, sc) = eager, fast
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to the eager loop warns
        ge, gc = pe.loss_grad(z0, se(1)), pc.loss_grad(z0, sc(1))
        held_e, held_c = pe.score(z0), pc.score(z0)
    assert_same_gradient(ge, gc)
    assert_same_score(held_e, held_c)


@pytest.fixture
def fresh_dynamo():
    torch._dynamo.reset()
    closed_loop._compiled.clear()
    yield
    torch._dynamo.reset()
    closed_loop._compiled.clear()  # the patched backend's functions are not kept for later tests


@pytest.mark.slow  # a dynamo trace or an export of the tuning flight
def test_loop_tuning_iteration_through_aot_eager_matches_eager(monkeypatch, fresh_dynamo):
    compile_ = torch.compile
    seen = []

    def aot_eager(fn=None, **kw):  # every torch.compile of the loop (simulator substep, controller period)
        seen.append(kw.get("backend", "inductor"))
        return compile_(fn, **{**kw, "backend": "aot_eager"})

    monkeypatch.setattr(torch, "compile", aot_eager)
    torch._dynamo.utils.counters.clear()
    eager, fast, z0 = problems(True)
    _assert_same_iteration(eager, fast, z0)
    assert seen  # the per-period loop really went through torch.compile
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] >= 2  # controller period and substep


@pytest.mark.slow  # a dynamo trace or an export of the tuning flight
def test_graph_tuning_iteration_through_the_exported_period_matches_eager(monkeypatch, tmp_path):
    calls = []

    def counting(gm, inputs):  # the flat module as it is: eager autograd through its ATen ops
        calls.append(len(inputs))
        return gm

    monkeypatch.setattr(period_autograd, "COMPILER", counting)
    monkeypatch.setenv("DIFFQUAD_CACHE", str(tmp_path))
    monkeypatch.setattr(period_autograd, "_compiled", {})
    monkeypatch.setattr(period_autograd, "_failed", set())
    eager, fast, z0 = problems("graph")
    _assert_same_iteration(eager, fast, z0)
    # one period graph, compiled once: the held-out batch (the training batch's size) reuses it
    assert len(period_autograd._compiled) == 1 and len(calls) == 1
