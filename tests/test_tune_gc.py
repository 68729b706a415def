"""The tuning problem flies with Python's cyclic garbage collector paused (`diffquad.optim.problem.gc_paused`):
its collections, triggered by the flight's tensor wrappers, cost a compiled training forward ≈ 14 % of its
time and change no value."""

from __future__ import annotations

import contextlib
import gc

import pytest

from diffquad.optim.problem import gc_paused
from tuning_problems import problems


@pytest.fixture
def collector_on():
    was = gc.isenabled()
    gc.enable()
    yield
    if not was:
        gc.disable()


def test_gc_paused_restores_the_collector_as_it_was(collector_on):
    with gc_paused():
        assert not gc.isenabled()
    assert gc.isenabled()
    with pytest.raises(RuntimeError), gc_paused():
        raise RuntimeError("a flight that fails")
    assert gc.isenabled()  # on again after an error too
    gc.disable()
    with gc_paused():
        pass
    assert not gc.isenabled()  # a caller that had it off keeps it off


def test_training_step_and_scoring_fly_with_the_collector_off(collector_on):
    (problem, stream), _, z0 = problems(False)
    seen = []
    build = problem.build

    def watched(values, trials):
        seen.append(gc.isenabled())
        return build(values, trials)

    problem.build = watched
    paused = problem.loss_grad(z0, stream(1))
    assert seen == [False] and gc.isenabled()
    problem.score(z0)
    problem.losses([z0, z0], stream(1))
    assert seen == [False] * 4 and gc.isenabled()
    # the pause changes no value: the same step with the collector left on
    problem.build = build
    import diffquad.optim.problem as mod

    original = mod.gc_paused
    try:
        mod.gc_paused = contextlib.nullcontext
        on = problem.loss_grad(z0, stream(1))
    finally:
        mod.gc_paused = original
    assert on.loss == paused.loss and on.grad.tolist() == paused.grad.tolist()

