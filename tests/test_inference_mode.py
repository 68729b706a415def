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
