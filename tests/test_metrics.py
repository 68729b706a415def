"""Metrics on hand-made time series [T,B,...]."""

import math

import pytest
import torch

from diffquad.evaluation.metrics import (
    delay_failed,
    delay_margin,
    failed,
    heading_error_deg,
    max_position_error,
    max_tilt_deg,
    position_rmse,
    summarize,
)


def test_rmse_constant_offset_and_max():
    T, B = 50, 3
    des = torch.randn(T, B, 3, generator=torch.Generator().manual_seed(0))
    pos = des + torch.tensor([0.3, 0.4, 0.0])  # constant 0.5 m offset
    torch.testing.assert_close(position_rmse(pos, des), torch.full((B,), 0.5))
    pos2 = pos.clone()
    pos2[10, 1] += torch.tensor([0.0, 0.0, 2.0])
    assert max_position_error(pos2, des)[1].item() == pytest.approx(math.sqrt(0.25 + 4.0), abs=1e-6)
    assert max_position_error(pos2, des)[0].item() == pytest.approx(0.5, abs=1e-6)
    # rmse of errors 0 and 2 over two steps = sqrt(2)
    p = torch.tensor([[[0.0, 0, 0]], [[2.0, 0, 0]]])
    assert position_rmse(p, torch.zeros_like(p)).item() == pytest.approx(math.sqrt(2.0))


def test_mask_restricts_time_steps():
    p = torch.tensor([[[1.0, 0, 0]], [[3.0, 0, 0]], [[float("nan"), 0, 0]]])
    mask = torch.tensor([[True], [True], [False]])
    assert position_rmse(p, torch.zeros_like(p), mask).item() == pytest.approx(math.sqrt(5.0))
    assert max_position_error(p, torch.zeros_like(p), mask).item() == pytest.approx(3.0)
    assert not failed(p, torch.zeros_like(p), mask=mask).item()
    assert failed(p, torch.zeros_like(p)).item()


def test_heading_error_wrapped():
    yaw = torch.deg2rad(torch.tensor([[179.0, 10.0], [179.0, 30.0]]))
    des = torch.deg2rad(torch.tensor([[-179.0, 0.0], [-179.0, 0.0]]))
    torch.testing.assert_close(heading_error_deg(yaw, des), torch.tensor([2.0, 20.0]), atol=1e-4, rtol=0)
    # a full turn is no error
    full_turn = heading_error_deg(torch.tensor([[2 * math.pi]]), torch.tensor([[0.0]]))
    assert full_turn.item() == pytest.approx(0, abs=1e-4)


def test_failed_rule():
    T, B = 20, 4
    des = torch.zeros(T, B, 3)
    pos = torch.zeros(T, B, 3)
    pos[:, 0, 0] = 4.9  # within 5 m: ok
    pos[7, 1, 1] = 5.1  # exceeds once
    pos[12, 2, 2] = float("nan")  # NaN state
    assert failed(pos, des).tolist() == [False, True, True, False]
    finite = torch.ones(T, B, dtype=torch.bool)
    finite[3, 3] = False  # e.g. the attitude went non-finite
    assert failed(pos, des, finite).tolist() == [False, True, True, True]
    assert failed(pos, des, None, e_max=4.0).tolist() == [True, True, True, False]


def test_summarize_excludes_failed():
    rmse = torch.tensor([0.1, 0.3, float("nan"), 9.0])
    heading = torch.tensor([1.0, 3.0, float("nan"), 50.0])
    fail = torch.tensor([False, False, True, True])
    s = summarize(rmse, heading, fail)
    assert s["pos_rmse_mean"] == pytest.approx(0.2)
    assert s["pos_rmse_std"] == pytest.approx(0.1)  # population std
    assert s["heading_err_mean_deg"] == pytest.approx(2.0)
    assert s["heading_err_std_deg"] == pytest.approx(1.0)
    assert s["success_rate"] == pytest.approx(0.5)
    assert s["n_trials"] == 4 and s["n_failed"] == 2
    s = summarize([1.0], [2.0], [True])
    assert s["pos_rmse_mean"] is None and s["heading_err_std_deg"] is None and s["success_rate"] == 0.0
    with pytest.raises(ValueError):
        summarize([1.0, 2.0], [1.0], [False])


def test_delay_margin():
    delays = [0.0, 0.01, 0.02, 0.03, 0.04]
    assert delay_margin([0.1, 0.2, 0.4, 1.5, 0.2], delays, 1.0) == 0.02  # last ok before the first exceed
    assert delay_margin([0.1, 0.2, 0.4, 0.5, 0.6], delays, 1.0) == 0.04  # none fails: the largest delay
    assert delay_margin([2.0, 0.2, 0.4, 0.5, 0.6], delays, 1.0) == 0.0  # the no-delay run already fails
    assert delay_margin([0.1, float("nan"), 0.1, 0.1, 0.1], delays, 1.0) == 0.0  # NaN counts as exceeding
    assert delay_margin([0.1, 0.2, float("nan"), 0.1, 0.1], delays, 1.0) == 0.01
    with pytest.raises(ValueError):
        delay_margin([0.1], delays, 1.0)


def test_max_tilt_is_the_angle_between_body_and_world_z():
    """Against an independent Rodrigues rotation (numpy): a yaw ψ, then a tilt θ about a horizontal axis,
    leaves the body z axis θ from the world z whatever ψ; the largest over time per env; a mask hides an
    instant; upside down is 180°."""
    import numpy as np

    def quat(axis, angle):
        axis = np.asarray(axis, float) / np.linalg.norm(axis)
        return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])

    def qmul(p, q):
        w1, v1, w2, v2 = p[0], p[1:], q[0], q[1:]
        return np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])

    def body_z(q):  # Rodrigues: R e3 for the rotation of q
        w, v = q[0], q[1:]
        e3 = np.array([0.0, 0.0, 1.0])
        return e3 + 2 * w * np.cross(v, e3) + 2 * np.cross(v, np.cross(v, e3))

    rng = np.random.default_rng(0)
    T, B = 6, 4
    qs = np.zeros((T, B, 4))
    want = np.zeros((T, B))
    for t in range(T):
        for b in range(B):
            a, psi, theta = rng.uniform(0, 2 * math.pi), rng.uniform(-math.pi, math.pi), rng.uniform(0, math.pi)
            q = qmul(quat([0, 0, 1], psi), quat([math.cos(a), math.sin(a), 0], theta))
            qs[t, b] = q
            want[t, b] = math.degrees(math.acos(np.clip(body_z(q)[2], -1, 1)))
            assert want[t, b] == pytest.approx(math.degrees(theta), abs=1e-9)
    q = torch.tensor(qs, dtype=torch.float64)
    torch.testing.assert_close(max_tilt_deg(q), torch.tensor(want.max(0)), rtol=0, atol=1e-6)
    mask = torch.ones(T, B, dtype=torch.bool)
    top = want.argmax(0)
    mask[torch.tensor(top), torch.arange(B)] = False
    masked = np.where(mask.numpy(), want, 0.0).max(0)
    torch.testing.assert_close(max_tilt_deg(q, mask), torch.tensor(masked), rtol=0, atol=1e-6)
    flipped = torch.tensor([[[0.0, 1.0, 0.0, 0.0]], [[1.0, 0.0, 0.0, 0.0]]])  # 180° about x, then upright
    assert float(max_tilt_deg(flipped)[0]) == pytest.approx(180.0, abs=1e-3)
    assert float(max_tilt_deg(flipped[1:])[0]) == 0.0


def test_delay_failed_rule():
    """A flight fails beyond e_th or when not finite; with a tilt criterion also beyond max_tilt (or with
    no tilt); at exactly the thresholds it passes."""
    assert not delay_failed(1.0, 1.0) and delay_failed(1.0001, 1.0) and delay_failed(math.inf, 1.0)
    assert delay_failed(math.nan, 1.0)
    assert not delay_failed(0.5, 1.0, tilt=170.0)  # no criterion: the tilt is ignored
    assert not delay_failed(0.5, 1.0, tilt=90.0, max_tilt=90.0) and delay_failed(0.5, 1.0, 90.1, 90.0)
    assert delay_failed(0.5, 1.0, None, 90.0) and delay_failed(0.5, 1.0, math.nan, 90.0)
    assert delay_failed(2.0, 1.0, 0.0, 90.0)
