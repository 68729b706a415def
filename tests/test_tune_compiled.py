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

from diffquad.optim import gains as tuning
from diffquad.optim.tune import TuneOptions, build_problem, check, initial_gains

TINY = {"batch": 2, "horizon": 0.3, "heldout_trials": 2, "heldout_duration": 0.3, "trajectory": "circle"}


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("DIFFQUAD_TEST_COMPILE_TUNE") != "1", reason="set DIFFQUAD_TEST_COMPILE_TUNE=1 (minutes)")
def test_compiled_tuning_iteration_matches_eager():
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    eager = TuneOptions.create("geo", compile=False, **TINY)
    fast = TuneOptions.create("geo", **TINY)
    assert fast.compile and not eager.compile  # compiled is the tuning default
    info = check(eager)
    base, _ = initial_gains(eager, info)
    pe, se = build_problem(eager, base, info)
    pc, sc = build_problem(fast, base, info)
    z0 = pe.space.encode({n: getattr(base, n) for n in tuning.tuned_names(info)})
    assert int(se(1).sample.extra_latency.max()) > 0  # the gradient flows through the latency ring too
    ge, gc = pe.loss_grad(z0, se(1)), pc.loss_grad(z0, sc(1))
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    assert graphs >= 2  # the controller's period and the simulator's substep really were compiled
    assert gc.loss == pytest.approx(ge.loss, rel=1e-4)
    assert float(ge.grad.abs().max()) > 0
    assert torch.allclose(gc.grad, ge.grad, rtol=1e-3, atol=1e-3 * float(ge.grad.abs().max())), (gc.grad, ge.grad)
    held_e, held_c = pe.score(z0), pc.score(z0)
    assert held_c.loss == pytest.approx(held_e.loss, rel=1e-4)
    assert held_c.rmse == pytest.approx(held_e.rmse, rel=1e-4) and held_c.success_rate == held_e.success_rate
    assert held_c.env_seconds == held_e.env_seconds
    # the held-out batch has the training batch's size: scoring reuses the training's graphs
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs
