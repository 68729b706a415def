"""Gains machinery (validation, JSON, dtype/device, gradients) and the controller registry."""

import json

import pytest
import torch

from classical.gains import Gains
from classical.geo import GeoController, GeoGains
from classical.geo_adaptive import GeoAdaptiveController, GeoAdaptiveGains
from classical.l1geo import L1Config, L1GeoController, L1GeoGains
from diffquad.control.registry import available_controllers, make_controller, registered
from diffquad.core.params import QuadParams


@pytest.mark.parametrize("cls", [GeoGains, GeoAdaptiveGains, L1GeoGains, L1Config])
def test_defaults_valid_and_round_trip(cls, tmp_path):
    g = cls()
    assert isinstance(g, Gains)
    for name, t in g.items():
        assert tuple(t.shape) == cls.SHAPES[name]
        assert t.dtype == torch.float32
    path = tmp_path / "gains.json"
    text = g.to_json(path)
    assert json.loads(text)["type"] == cls.__name__
    for src in (path, str(path), text, json.loads(text), json.loads(text)["gains"]):
        back = cls.from_json(src)
        for name, t in g.items():
            assert torch.equal(getattr(back, name), t), name


def test_partial_json_takes_defaults_and_unknown_rejected():
    g = GeoGains.from_json({"kx": [1.0, 2.0, 3.0]})
    assert g.kx.tolist() == [1.0, 2.0, 3.0]
    assert torch.equal(g.kv, GeoGains().kv)
    with pytest.raises(ValueError, match="kq"):
        GeoGains.from_json({"kq": 1.0})
    with pytest.raises(ValueError, match="GeoAdaptiveGains"):
        GeoGains.from_json(GeoAdaptiveGains().to_json())


def test_scalar_broadcast_and_per_env():
    g = GeoGains(kx=4.0)
    assert g.kx.tolist() == [4.0, 4.0, 4.0]
    per_env = GeoGains(kx=torch.ones(5, 3))
    assert per_env.kx.shape == (5, 3)
    ctrl = GeoController(per_env)
    with pytest.raises(ValueError, match="kx.*batch has 4"):
        ctrl.reset(QuadParams.large_quad(batch=4))
    ctrl.reset(QuadParams.large_quad(batch=5))


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"kx": [1.0, -2.0, 3.0]}, r"GeoGains\.kx must be ≥ 0 .*\(3,\)"),
        ({"kR": [1.0, 2.0]}, r"GeoGains\.kR has shape \(2,\); expected \(3,\)"),
        ({"kw": [[1.0, 2.0, 3.0, 4.0]]}, r"GeoGains\.kw has shape \(1, 4\); expected \(3,\)"),
        ({"kv": [1.0, float("nan"), 1.0]}, r"GeoGains\.kv has non-finite"),
        ({"kv": "fast"}, r"GeoGains\.kv"),
    ],
)
def test_bad_gains_raise(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        GeoGains(**kwargs)


def test_bad_adaptive_and_l1_gains_raise():
    with pytest.raises(ValueError, match=r"c_x has shape \(2, 3\); expected \(\) \(or \(N,\) per env\)"):
        GeoAdaptiveGains(c_x=[[1.0, 2.0, 3.0]] * 2)
    with pytest.raises(ValueError, match=r"bound_R must be ≥ 0"):
        GeoAdaptiveGains(bound_R=-1.0)
    with pytest.raises(ValueError, match=r"w_thrust must be > 0"):
        L1Config(w_thrust=0.0)
    with pytest.raises(ValueError, match=r"as_v must be > 0"):
        L1GeoGains(as_v=[5.0, 0.0, 5.0])
    with pytest.raises(ValueError, match="kx"):
        make_controller("geo", gains={"kx": -1.0})


def test_to_dtype_keeps_graph():
    g = GeoGains().to(dtype=torch.float64).requires_grad_()
    assert g.kx.dtype == torch.float64 and g.kx.requires_grad and g.kx.is_leaf
    same = g.to(dtype=torch.float64)
    assert same.kx is g.kx  # no-op conversion: the very same leaf
    g32 = g.to(dtype=torch.float32)
    (g32.kx.sum() + 2 * g32.kR.sum()).backward()
    assert g.kx.grad.tolist() == [1.0, 1.0, 1.0] and g.kR.grad.tolist() == [2.0, 2.0, 2.0]
    assert g.detach().kx.requires_grad is False
    assert "kx" in repr(g)


def test_replace_validates():
    g = GeoGains()
    assert g.replace(kx=[1.0, 1.0, 1.0]).kx.tolist() == [1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="kx"):
        g.replace(kx=[-1.0, 1.0, 1.0])


def test_registry():
    assert {"geo", "geo-a", "l1geo", "indi-a", "mpc", "l1mpc"} <= set(registered())
    avail = available_controllers()
    assert {"geo", "geo-a", "l1geo"} <= set(avail)
    with pytest.raises(ValueError, match=r"unknown controller 'nope'.*geo-a.*l1geo"):
        make_controller("nope")
    for name, cls in (("geo", GeoController), ("geo-a", GeoAdaptiveController), ("l1geo", L1GeoController)):
        c = make_controller(name, dt=0.02, dtype=torch.float64)
        assert isinstance(c, cls) and c.name == name and c.dt == 0.02
        assert c.gains.kx.dtype == torch.float64
    c = make_controller("geo", gains={"kx": [2.0, 3.0, 4.0]})
    assert c.gains.kx.tolist() == [2.0, 3.0, 4.0]
    c = make_controller("geo-a", gains=GeoAdaptiveGains(c_x=1.0), saturation=False)
    assert c.gains.c_x.item() == 1.0 and c.saturation is False
