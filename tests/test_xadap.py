"""xadap: training smoke test, checkpoint round trip, TorchScript export, errors, and the shipped policy's flights."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from diffquad import QuadParams, QuadSim
from diffquad.control.registry import make_controller
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import make_trajectory
from policies.xadap.checkpoint import DEFAULT_CHECKPOINT, load_policy, save_policy
from policies.xadap.network import XAdapPolicy
from policies.xadap.outer_loop import TiltPrioritizedLoop

ROOT = Path(__file__).resolve().parent.parent


def random_policy(seed=0, history=48):
    torch.manual_seed(seed)
    pol = XAdapPolicy(history=history)
    pol.normalizer.std.fill_(2.0)
    return pol.eval()


def test_checkpoint_round_trip_gives_identical_actions(tmp_path):
    pol = random_policy()
    f = save_policy(tmp_path / "x.pt", pol, TiltPrioritizedLoop(), 0.01, {"note": "test"})
    back, outer, blob = load_policy(f)
    obs, hist = torch.randn(5, 12), torch.randn(5, 48, 12)
    torch.testing.assert_close(back(obs, hist), pol(obs, hist), rtol=0, atol=0)
    assert outer == TiltPrioritizedLoop() and blob["meta"]["note"] == "test"


def test_wrong_checkpoints_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_policy(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_text("not a torch file")
    with pytest.raises(ValueError, match="not a readable torch file"):
        load_policy(tmp_path / "junk.pt")
    torch.save({"actor_state_dict": {}}, tmp_path / "runner.pt")
    with pytest.raises(ValueError, match="rsl-rl runner checkpoint"):
        load_policy(tmp_path / "runner.pt")
    f = save_policy(tmp_path / "x.pt", random_policy(), TiltPrioritizedLoop(), 0.01)
    blob = torch.load(f, weights_only=True)
    blob["architecture"]["head_hidden"] = [64, 64]
    torch.save(blob, tmp_path / "mismatch.pt")
    with pytest.raises(ValueError, match="does not match"):
        load_policy(tmp_path / "mismatch.pt")
    with pytest.raises(ValueError, match="control period"):
        make_controller("xadap", dt=0.02, checkpoint=f)


def test_exported_torchscript_equals_eager(tmp_path):
    from policies.xadap import XAdapController, export_torchscript

    from diffquad.envs.task import apply_mix

    f = save_policy(tmp_path / "x.pt", random_policy(1), TiltPrioritizedLoop(), 0.01, latent_every=3)
    ts = torch.jit.load(export_torchscript(tmp_path / "x.ts", f))
    pol, _, _ = load_policy(f)
    hist = torch.zeros(3, 48, 12)
    for k in range(25):
        obs = torch.randn(3, 12)
        hist = torch.cat((hist[:, 1:], obs[:, None]), 1)
        if k % 3 == 0:
            z = pol.latent(hist)
        torch.testing.assert_close(ts(obs), apply_mix(pol.output(obs, z), pol.mix), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(pol(obs, hist), apply_mix(pol.output(obs, pol.latent(hist)), pol.mix))
    assert isinstance(XAdapController(checkpoint=f), XAdapController)


def test_eval_cli_checkpoint_flag_errors(tmp_path):
    run = [sys.executable, str(ROOT / "eval" / "run.py"), "--num_trials", "2", "--duration", "0.1",
           "--out", str(tmp_path / "r"), "--no_progress"]
    bad = subprocess.run(run + ["--controller", "xadap", "--checkpoint", str(tmp_path / "nope.pt")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "does not exist" in bad.stderr
    geo = subprocess.run(run + ["--controller", "geo", "--checkpoint", str(DEFAULT_CHECKPOINT)],
                         capture_output=True, text=True)
    assert geo.returncode == 2 and "learned controller" in geo.stderr


def test_short_training_is_deterministic_and_updates_the_policy():
    """Two short PPO runs with one seed give the same weights, different from the initial ones. (A measurable
    rise of the mean reward needs ≈ 5 × 10⁵ samples on this task, minutes of CPU: see docs/xadap.md for the
    training curve; it is not checked here.)"""
    pytest.importorskip("rsl_rl")
    from policies.xadap.training import TrainConfig, _make_runner

    cfg = TrainConfig(num_envs=32, iterations=2, steps_per_env=8, seed=3)

    def run():
        runner = _make_runner(cfg, None)
        init = {k: v.clone() for k, v in runner.alg.actor.state_dict().items()}
        runner.learn(cfg.iterations)
        return init, runner.alg.actor.state_dict()

    init_a, a = run()
    init_b, b = run()
    for k in a:
        torch.testing.assert_close(init_a[k], init_b[k], rtol=0, atol=0)
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    assert any(not torch.equal(init_a[k], a[k]) for k in a if k.startswith("mlp"))


@pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(), reason="no shipped checkpoint")
@pytest.mark.parametrize("vehicle, trajectory, rmse_max", [("large_quad", "hover", 0.03), ("aqb_quad", "hover", 0.03),
                                                            ("aqb_quad", "circle", 0.08), ("large_quad", "circle", 0.1)])
def test_shipped_checkpoint_flies_hover_and_circle(vehicle, trajectory, rmse_max):
    """Measured (2 m circle at 0.2 Hz from rest, no ramp): circle 0.049 m on the paper's vehicle, 0.058 m on
    large_quad (0.23 m without the controller's drag compensation)."""
    B = 4
    p = QuadParams.preset(vehicle, batch=B)
    ctrl = make_controller("xadap")
    traj = make_trajectory(trajectory, B, duration=5.0)
    rec = fly(QuadSim(p), ctrl, traj, p, 5.0)
    err = (rec.pos - rec.pos_des).norm(dim=-1)
    assert not rec.diverged.any() and float(err.max()) < 0.5
    rmse = float(err.pow(2).mean(0).sqrt().max())
    assert rmse < rmse_max, rmse
