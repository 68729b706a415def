"""The example policy (policies/example): a policy that is not xadap trains on QuadTask through the rsl-rl
runner and is evaluated by eval/run.py (registered at run time)."""

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from diffquad.control.registry import register, unregister
from diffquad.envs import QuadTask, TaskConfig

ROOT = Path(__file__).resolve().parent.parent


def _eval_main():
    spec = importlib.util.spec_from_file_location("eval_run_for_example_test", ROOT / "eval" / "run.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def test_example_task_has_the_example_groups_and_position_reward():
    from policies.example.policy import OBS_DIM, task_spec

    task = QuadTask(TaskConfig(num_envs=5, trajectory_pool=4), task_spec())
    obs = task.observations()
    assert set(obs) == {"policy", "critic"} and obs["policy"].shape == (5, OBS_DIM)
    _, reward, _, _ = task.step(torch.zeros(5, 4))
    assert set(task.last_reward_terms) == {"alive", "position", "smooth", "crash"} and reward.shape == (5,)


def test_example_policy_trains_and_evaluates_through_eval_run(tmp_path):
    pytest.importorskip("rsl_rl")
    from policies.example.train import train

    f = train(tmp_path / "mlp.pt", iterations=2, num_envs=64, seed=0)
    register("example-mlp", "policies.example.controller:ExampleMLPController")
    try:
        rc = _eval_main()(["--controller", "example-mlp", "--checkpoint", str(f), "--num_trials", "3",
                           "--duration", "0.3", "--trajectory", "hover", "--out", str(tmp_path / "eval"), "--no_progress"])
    finally:
        unregister("example-mlp")
    assert rc == 0
    row = json.loads((tmp_path / "eval" / "summary.json").read_text())["controllers"]["example-mlp"]
    assert row["n_trials"] == 3 and 0 <= row["pos_rmse_mean"] < float("inf")
    with pytest.raises(ValueError, match="checkpoint"):
        from policies.example.controller import ExampleMLPController

        ExampleMLPController()
