"""One iteration of the tuning problem, eager and through a compiled path (`tests/test_tune_backends.py`, the
opt-in `tests/test_tune_compiled.py`): geo on a tiny circle batch with the robust default objective."""

from __future__ import annotations

import pytest
import torch

from diffquad.optim import gains as tuning
from diffquad.optim.tune import TuneOptions, build_problem, check, initial_gains

TINY = {"batch": 2, "horizon": 0.3, "heldout_trials": 2, "heldout_duration": 0.3, "trajectory": "circle"}


def problems(compile):
    """((problem, sampler) eager, (problem, sampler) with `compile`, the initial gains encoded)."""
    eager = TuneOptions.create("geo", compile=False, **TINY)
    fast = TuneOptions.create("geo", compile=compile, **TINY)
    info = check(eager)
    base, _ = initial_gains(eager, info)
    pe, se = build_problem(eager, base, info)
    pc, sc = build_problem(fast, base, info)
    z0 = pe.space.encode({n: getattr(base, n) for n in tuning.tuned_names(info)})
    assert int(se(1).sample.extra_latency.max()) > 0  # the gradient flows through the latency ring too
    return (pe, se), (pc, sc), z0


def assert_same_gradient(ge, gc) -> None:
    """Two `loss_grad` results agree to float32 round-off, the gradient not zero."""
    assert gc.loss == pytest.approx(ge.loss, rel=1e-4)
    peak = float(ge.grad.abs().max())
    assert peak > 0
    assert torch.allclose(gc.grad, ge.grad, rtol=1e-3, atol=1e-3 * peak), (gc.grad, ge.grad)


def assert_same_score(held_e, held_c) -> None:
    """Two held-out `score` results agree to float32 round-off."""
    assert held_c.loss == pytest.approx(held_e.loss, rel=1e-4)
    assert held_c.rmse == pytest.approx(held_e.rmse, rel=1e-4) and held_c.success_rate == held_e.success_rate
    assert held_c.env_seconds == held_e.env_seconds
