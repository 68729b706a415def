"""The rate-jitter band read off a policy's own calm flights (policies.xadap.jitter_band, train/jitter_band.py)."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from diffquad import QuadParams, QuadSim
from diffquad.control.registry import make_controller
from diffquad.core.disturbance import Disturbances
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import make_trajectory
from policies.xadap import jitter_band as jb
from policies.xadap.checkpoint import DEFAULT_CHECKPOINT, load_policy

ROOT = Path(__file__).resolve().parent.parent


def test_jitter_of_a_recording_is_what_the_controller_measured_in_flight():
    """`jitter_series` on the harness's recorded body rates gives, at the last period the controller saw, the
    jitter the deployed controller computed from its own observations (two paths through the same flight)."""
    B, T = 3, 0.6
    p = QuadParams.preset("crazyflie", batch=B)
    ctrl = make_controller("xadap", jitter_schedule=True)  # the controller measures the jitter for its schedule
    sim = QuadSim(p, disturbances=Disturbances(motor_noise_std=50.0), generator=torch.Generator().manual_seed(1))
    rec = fly(sim, ctrl, make_trajectory("hover", B, duration=T), p, T)
    series = jb.jitter_series(rec.omega, 0.01, ctrl.outer.jitter_time_constant)
    assert series.shape == rec.omega.shape[:2] and float(series[:2].abs().max()) == 0.0
    torch.testing.assert_close(series[-2], ctrl.jitter.mean_square.sqrt())
    assert float(series[-2].min()) > 0.05  # the noise shows


def test_band_from_calm_is_the_percentile_plus_the_width():
    samples = torch.linspace(0.0, 1.0, 10001)
    lo, hi = jb.band_from_calm(samples)
    assert lo == round(jb.CALM_PERCENTILE / 100, 2) and hi == round(lo + jb.BAND_WIDTH, 2)
    with pytest.raises(ValueError, match="finite"):
        jb.band_from_calm(torch.tensor([0.1, float("nan")]))
    with pytest.raises(ValueError, match="finite"):
        jb.band_from_calm(torch.zeros(0))


def test_calm_jitter_of_the_shipped_policy_sits_at_its_band(tmp_path):
    """On 8 calm flights the shipped policy's jitter (with its rate damping) lies in the range measured on 100
    (p5-p99 0.32-0.47 rad/s); the scheduled copy keeps the weights and carries the band."""
    samples = jb.calm_jitter(num_trials=8)
    assert samples.numel() == 8 * 401  # 501 samples of a 5-s flight, the first second left out
    q = torch.quantile(samples.double(), torch.tensor([0.05, 0.95], dtype=torch.float64))
    assert 0.25 < float(q[0]) < float(q[1]) < 0.5, q
    out = jb.write_scheduled(DEFAULT_CHECKPOINT, tmp_path / "s.pt", (0.2, 0.28), 0.07, note="test")
    pol, outer, blob = load_policy(out)
    ref, _, _ = load_policy(DEFAULT_CHECKPOINT)
    assert outer.jitter_band == (0.2, 0.28) and outer.tau_rp_jittery == 0.07
    assert blob["meta"]["jitter_band"]["band"] == [0.2, 0.28] and blob["meta"]["jitter_band"]["note"] == "test"
    for k, v in ref.state_dict().items():
        torch.testing.assert_close(pol.state_dict()[k], v, rtol=0, atol=0)


def _cli(*args):
    return subprocess.run([sys.executable, str(ROOT / "train" / "jitter_band.py"), *args], check=False,
                          capture_output=True, text=True, cwd=ROOT)


def test_cli_refuses_bad_input(tmp_path):
    r = _cli("--checkpoint", str(tmp_path / "missing.pt"))
    assert r.returncode == 2 and "does not exist" in r.stderr
    r = _cli("--checkpoint", str(DEFAULT_CHECKPOINT), "--out", str(DEFAULT_CHECKPOINT))
    assert r.returncode == 2 and "must not overwrite" in r.stderr
    r = _cli("--num_trials", "0")
    assert r.returncode == 2 and "--num_trials" in r.stderr


def test_cli_writes_a_scheduled_copy(tmp_path):
    r = _cli("--num_trials", "4", "--out", str(tmp_path / "s.pt"))
    assert r.returncode == 0, r.stderr
    assert "band: (" in r.stdout and "p95" in r.stdout
    _, outer, blob = load_policy(tmp_path / "s.pt")
    lo, hi = outer.jitter_band
    assert outer.tau_rp_jittery == 0.08 and abs(hi - lo - jb.BAND_WIDTH) < 1e-9 and 0.1 < lo < 0.6
    assert "train/jitter_band.py" in blob["meta"]["jitter_band"]["note"]
