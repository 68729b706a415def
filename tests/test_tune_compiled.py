"""Tuning through the compiled closed loop (`train/tune_gains.py`'s default; `--no_compile` the eager one):
one tuning iteration's loss and gradient, and the held-out score, equal the eager tuning's to float32
round-off (the robust default objective: latency draws in the ring buffer, model uncertainty, heading term),
and the held-out scoring reuses the training's compiled graphs (no second compile).

Opt-in (`DIFFQUAD_TEST_COMPILE_TUNE=1`): the forward and backward compiles take ≈ 5 CPU-minutes on one core,
more than the whole suite's budget allows; the compiled loop's gradient against the eager one is checked on
every run by tests/test_compiled_loop.py."""

from __future__ import annotations

import os

import pytest
import torch
from tuning_problems import TINY, assert_same_gradient, assert_same_score, problems

from diffquad.optim.tune import TuneOptions


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("DIFFQUAD_TEST_COMPILE_TUNE") != "1", reason="set DIFFQUAD_TEST_COMPILE_TUNE=1 (minutes)")
def test_compiled_tuning_iteration_matches_eager():
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    assert TuneOptions.create("geo", **TINY).compile is True  # compiled is the tuning default
    (pe, se), (pc, sc), z0 = problems(True)
    ge, gc = pe.loss_grad(z0, se(1)), pc.loss_grad(z0, sc(1))
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    assert graphs >= 2  # the controller's period and the simulator's substep really were compiled
    assert_same_gradient(ge, gc)
    assert_same_score(pe.score(z0), pc.score(z0))
    # the held-out batch has the training batch's size: scoring reuses the training's graphs
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs
