"""Butterworth / first-order low-pass: frequency response, step response, batching, resets, gradients."""

import math

import pytest
import torch

from diffquad.control.filters import ButterworthLowPass, FirstOrderLowPass, butterworth2_coefficients

D = torch.float64


def run(f, x):
    """Filter a [T, B, ...] sequence sample by sample."""
    return torch.stack([f(x[k]) for k in range(x.shape[0])])


def sine_gain(fc, freq, dt, seconds=None):
    """Steady-state amplitude of a unit sinusoid at `freq` through the filter (second half of the run)."""
    seconds = seconds or max(40.0 / freq, 2.0)
    t = torch.arange(0.0, seconds, dt, dtype=D)
    f = ButterworthLowPass(fc, dt, dtype=D)
    f.reset(value=torch.zeros(1, dtype=D))
    y = run(f, torch.sin(2 * math.pi * freq * t)[:, None])
    return y[len(t) // 2 :].abs().max().item()


@pytest.mark.parametrize("fc,dt", [(20.0, 1e-3), (20.0, 0.01), (5.0, 0.01)])
def test_minus_3db_at_cutoff(fc, dt):
    g = sine_gain(fc, fc, dt)
    assert abs(g - 1 / math.sqrt(2)) < 0.02 / math.sqrt(2)


def test_dc_gain_and_step_overshoot():
    f = ButterworthLowPass(10.0, 1e-3, dtype=D)
    assert sum(f.b) / sum(f.a) == pytest.approx(1.0, abs=1e-12)
    f.reset(value=torch.zeros(2, dtype=D))
    y = run(f, torch.ones(3000, 2, dtype=D))
    assert y[-1].tolist() == pytest.approx([1.0, 1.0], abs=1e-9)
    # 2nd-order Butterworth (ζ = 1/√2): overshoot exp(−π) = 4.32 %
    assert y.max().item() - 1 == pytest.approx(math.exp(-math.pi), abs=0.003)


def test_rolloff_12db_per_octave():
    fc, dt = 20.0, 1e-4  # 4 fc far below Nyquist: close to the analogue −24.1 dB
    g4 = 20 * math.log10(sine_gain(fc, 4 * fc, dt))
    assert g4 == pytest.approx(-24.0, abs=2.0)
    g8 = 20 * math.log10(sine_gain(fc, 8 * fc, dt))
    assert g8 - g4 == pytest.approx(-12.0, abs=1.0)


def test_prewarped_response_near_nyquist():
    """At 100 Hz with f_c = 10 Hz, 40 Hz maps to the analogue frequency tan(π·40·T)/tan(π·10·T)·ω_c."""
    fc, dt, f = 10.0, 0.01, 40.0
    r = math.tan(math.pi * f * dt) / math.tan(math.pi * fc * dt)
    want = 1 / math.sqrt(1 + r**4)
    assert 20 * math.log10(sine_gain(fc, f, dt, seconds=4.0)) == pytest.approx(20 * math.log10(want), abs=0.3)


def test_first_order():
    f = FirstOrderLowPass(5.0, 1e-3, dtype=D)
    f.reset(value=torch.zeros(1, dtype=D))
    t = torch.arange(0.0, 4.0, 1e-3, dtype=D)
    y = run(f, torch.sin(2 * math.pi * 5.0 * t)[:, None])
    assert y[2000:].abs().max().item() == pytest.approx(1 / math.sqrt(2), rel=0.02)
    f.reset(value=torch.zeros(1, dtype=D))
    y = run(f, torch.ones(500, 1, dtype=D))
    assert y.max().item() <= 1.0 + 1e-12  # no overshoot
    assert y[-1].item() == pytest.approx(1.0, abs=1e-6)


def test_steady_start_batched_shapes_and_env_reset():
    f = ButterworthLowPass(10.0, 0.01)
    x = torch.randn(4, 2, 3)
    assert torch.allclose(f(x), x)  # fresh filter: steady state at the first input
    for _ in range(3):
        f(torch.zeros(4, 2, 3))
    before = f.state.clone()
    f.reset(torch.tensor([1, 3]), value=torch.ones(2, 2, 3))
    assert torch.equal(f.state[0], before[0]) and torch.equal(f.state[2], before[2])
    y = f(torch.ones(4, 2, 3))
    assert torch.allclose(y[1], torch.ones(2, 3)) and torch.allclose(y[3], torch.ones(2, 3))
    assert not torch.allclose(y[0], torch.ones(2, 3))
    # reset without a value: those envs re-start at steady state on their next input
    f.reset(torch.tensor([0]))
    y = f(torch.full((4, 2, 3), 5.0))
    assert torch.allclose(y[0], torch.full((2, 3), 5.0)) and not torch.allclose(y[2], torch.full((2, 3), 5.0))
    # bool-mask reset with a scalar value
    f.reset(torch.tensor([False, False, True, False]), value=2.0)
    assert torch.allclose(f(torch.full((4, 2, 3), 2.0))[2], torch.full((2, 3), 2.0))


def test_differentiable_matches_impulse_response():
    b, a = butterworth2_coefficients(10.0, 0.01)
    f = ButterworthLowPass(10.0, 0.01, dtype=D)
    f.reset(value=torch.zeros(1, dtype=D))
    x = torch.zeros(20, 1, dtype=D, requires_grad=True)
    y = run(f, x)
    (g,) = torch.autograd.grad(y[-1].sum(), x)
    # d y_19 / d x_k is the impulse response h[19 − k]
    h = [b[0]]
    h.append(b[1] - a[1] * h[0])
    for n in range(2, 20):
        h.append((b[2] if n == 2 else 0.0) - a[1] * h[n - 1] - a[2] * h[n - 2])
    assert torch.allclose(g[:, 0].flip(0), torch.tensor(h, dtype=D), atol=1e-12)


def test_invalid_cutoff():
    with pytest.raises(ValueError):
        ButterworthLowPass(60.0, 0.01)
    with pytest.raises(ValueError):
        ButterworthLowPass(-1.0, 0.01)
