"""Constants cached while flying under `torch.inference_mode` stay usable by a later flight with gradients."""

import torch

from diffquad import QuadParams, QuadSim, step
from diffquad.core import rotation
from diffquad.core.state import QuadState


def test_constants_cached_under_inference_mode_serve_a_backward(monkeypatch):
    monkeypatch.setattr(rotation, "_CONST_CACHE", {})  # empty: the inference-mode flight fills it
    p = QuadParams.hummingbird(batch=3)  # rotor aerodynamics on: cross products, rotation matrices, q̇
    with torch.inference_mode():
        sim = QuadSim(p)
        for _ in range(2):
            sim.step(p.hover_rotor_speeds() * 1.01)
    assert rotation._CONST_CACHE and not any(t.is_inference() for t in rotation._CONST_CACHE.values())
    cmd = (p.hover_rotor_speeds() * 1.01).requires_grad_(True)
    s = step(p, QuadState.hover(p), cmd, 0.01, wind=torch.ones(3, 3))
    (s.pos.square().sum() + s.quat.square().sum()).backward()
    assert cmd.grad is not None and bool(torch.isfinite(cmd.grad).all()) and bool((cmd.grad != 0).any())


def test_worst_case_search_after_its_inference_mode_draws(monkeypatch):
    """The K draws fly under inference mode before the gradient search (`adversary.fly_stack`): with an empty
    constant cache they fill it, and the search's backward still runs and keeps every trial ≥ its draws."""
    import pytest

    pytest.importorskip("classical")
    from diffquad.control.registry import make_controller
    from diffquad.optim.adversary import WorstCaseConfig, worst_case

    monkeypatch.setattr(rotation, "_CONST_CACHE", {})
    r = worst_case({"geo": lambda: make_controller("geo")}, setting="clean", experiment="force", num_trials=2,
                   duration=0.6, seed=0, worst=WorstCaseConfig(intensity=0.8, iterations=1, draws=2, knot_dt=0.25))
    c = r.controllers["geo"]
    assert c.method == "adam" and c.backward_factor is not None and c.backward_factor > 0
    assert bool((c.worst["pos_rmse"] >= c.draws["pos_rmse"].amax(0) * (1 - 1e-5)).all())
