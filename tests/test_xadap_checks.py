"""The configuration checks of policies/xadap name the field, the bad value and what is allowed."""
import math

import pytest

from policies.xadap.checks import require_int, require_number, require_numbers, require_widths
from policies.xadap.outer_loop import TiltPrioritizedLoop
from policies.xadap.training import TrainConfig


@pytest.mark.parametrize("v", [0, -3, 1.0, True, "2", None])
def test_require_int_rejects(v):
    with pytest.raises(ValueError, match=r"n must be an integer ≥ 1, got"):
        require_int("n", v)


def test_require_int_accepts_its_range():
    require_int("n", 1)
    require_int("seed", 0, low=0)


@pytest.mark.parametrize("v,kw,allowed", [(-0.1, {}, "a finite number ≥ 0"), (math.inf, {}, "a finite number ≥ 0"),
                                          (math.nan, {}, "a finite number ≥ 0"), (False, {}, "a finite number ≥ 0"),
                                          (1.5, {"high": 1.0}, r"a number in \[0, 1\]"),
                                          (0.0, {"positive": True}, "a positive number")])
def test_require_number_rejects(v, kw, allowed):
    with pytest.raises(ValueError, match=f"x must be {allowed}"):
        require_number("x", v, **kw)


def test_require_number_accepts_its_range():
    for v, kw in [(0, {}), (2.5, {}), (1.0, {"high": 1.0}), (1e-9, {"positive": True})]:
        require_number("x", v, **kw)


def test_require_numbers_and_widths():
    require_numbers("k", (0, 1.5, 2), 3)
    require_widths("h", (64, 32))
    for bad in [(1, 2), (1, -1, 0), (1, math.nan, 0), "abc"]:
        with pytest.raises(ValueError, match="k must be 3 numbers ≥ 0"):
            require_numbers("k", bad, 3)
    for bad in [(), (64, 0), [64], (64, True)]:
        with pytest.raises(ValueError, match="h must be a non-empty tuple of integer widths ≥ 1"):
            require_widths("h", bad)


@pytest.mark.parametrize("kw,name", [({"seed": -1}, "seed"), ({"head_hidden": ()}, "head_hidden"),
                                     ({"apg_rate_change_grad": 2.0}, "apg_rate_change_grad"),
                                     ({"apg_saturation_penalty": math.nan}, "apg_saturation_penalty"),
                                     ({"yaw_rate_reward_scale": 0.0}, "yaw_rate_reward_scale"),
                                     ({"adaptation_channels": 0}, "adaptation_channels")])
def test_train_config_names_the_bad_field(kw, name):
    with pytest.raises(ValueError, match=f"^{name} must be"):
        TrainConfig(**kw)


def test_outer_loop_names_the_bad_field():
    with pytest.raises(ValueError, match="TiltPrioritizedLoop.tau_rp must be a positive number"):
        TiltPrioritizedLoop(tau_rp=0.0)
    with pytest.raises(ValueError, match="TiltPrioritizedLoop.kd must be 3 numbers ≥ 0"):
        TiltPrioritizedLoop(kd=(1.0, 1.0))
