"""xadap phase 1 by analytic policy gradients (`train/xadap.py --algo apg`): it raises the validation return,
resumes, feeds phase 2 unchanged, and refuses bad input (exit 2)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from diffquad.optim.apg import APGConfig, APGTrainer, validate
from policies.xadap.checkpoint import load_policy

quiet = lambda *a: None  # noqa: E731


def test_a_short_apg_run_raises_the_validation_return():
    """12 windows of 64 envs (fixed seeds) raise the deterministic return of the validation stream's flights above
    the starting policy's."""
    from diffquad.envs.task import QuadTask
    from policies.xadap.apg_training import _networks, validation_task
    from policies.xadap.outer_loop import TiltPrioritizedLoop
    from policies.xadap.step import task_spec
    from policies.xadap.training import TrainConfig, task_config

    torch.manual_seed(0)
    cfg = TrainConfig(num_envs=64, seed=2, compile_sim=False)
    _, actor, critic = _networks(cfg)
    task = QuadTask(task_config(cfg, 64), task_spec(TiltPrioritizedLoop()))

    def observe(o):
        actor.update_normalization(o)
        critic.update_normalization(o)

    observe(task.observations())
    trainer = APGTrainer(task, actor, critic, APGConfig(actor_lr=5e-3), observe=observe)

    def val():
        actor.eval()
        v = validate(validation_task(cfg, 32), actor, 150)
        actor.train()
        return v

    before = val()
    for _ in range(12):
        row = trainer.step()
        assert torch.isfinite(torch.tensor(row["actor_loss"])) and row["grad_norm"] > 0
    after = val()
    assert after["return"] > before["return"] + 5.0, (before, after)
    assert trainer.env_steps == 12 * 32 * 64


def test_apg_phase1_resumes_and_feeds_phase2(tmp_path):
    """--algo apg writes rsl-rl-format checkpoints that phase 2 reads unchanged; --resume continues the iteration
    count, optimiser state and networks; a PPO resume of an APG run is refused."""
    from policies.xadap.training import TrainConfig, train

    small = dict(num_envs=8, adaptation_envs=8, adaptation_batch=4, adaptation_steps=2, seed=4, compile_sim=False)
    apg = APGConfig(horizon=4)
    s = train(TrainConfig(iterations=2, **small), tmp_path, ("1",), log=quiet, algo="apg", apg=apg)
    assert (s["algo"], s["phase1"]["iterations"], s["phase1"]["env_steps"]) == ("apg", 2, 2 * 4 * 8)
    saved = torch.load(tmp_path / "phase1" / "model_2.pt", weights_only=False)
    assert saved["apg"]["trainer"]["iteration"] == 2 and "actor_state_dict" in saved
    s = train(TrainConfig(iterations=3, **small), tmp_path, ("1", "2"), resume=True, log=quiet, algo="apg", apg=apg)
    assert (s["phase1"]["iterations"], s["phase1"]["total_iterations"]) == (1, 3)
    resumed = torch.load(tmp_path / "phase1" / "model_3.pt", weights_only=False)
    assert resumed["apg"]["trainer"]["env_steps"] == 3 * 4 * 8
    adam = resumed["apg"]["trainer"]["actor_optimizer"]["state"]
    assert adam and {float(v["step"]) for v in adam.values()} == {3.0}  # Adam went on, not afresh
    assert s["phase2"]["phase1_checkpoint"] == "model_3.pt"
    policy, _, blob = load_policy(tmp_path / "xadap.pt")
    assert blob["meta"]["phase1"]["algo"] == "apg"
    with pytest.raises(ValueError, match="--algo apg"):
        train(TrainConfig(iterations=4, **small), tmp_path, ("1",), resume=True, log=quiet)
    with pytest.raises(ValueError, match="model_3.pt of an earlier run"):
        train(TrainConfig(iterations=4, **small), tmp_path, ("1",), log=quiet, algo="apg")


@pytest.mark.parametrize("argv, message", [
    (["--algo", "sgd"], "--algo must be ppo or apg, got 'sgd'"),
    (["--algo", "apg", "--horizon", "0"], "--horizon must be an integer ≥ 1, got 0"),
    (["--horizon", "16"], "--horizon is a setting of --algo apg"),
])
def test_train_cli_refuses_bad_apg_input(argv, message, capsys, tmp_path):
    from cli_scripts import exit_code, load_script

    code, err = exit_code(load_script("train_xadap", "train/xadap.py"), [*argv, "--out", str(tmp_path / "r")], capsys)
    assert code == 2 and message in err
    assert not (tmp_path / "r").exists()
