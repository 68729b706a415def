"""xadap phase 1 by analytic policy gradients (`train/xadap.py --algo apg`): it raises the validation return,
resumes, feeds phase 2 unchanged, and refuses bad input (exit 2)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from diffquad.optim.apg import APGConfig, APGTrainer, validate
from policies.xadap.checkpoint import load_policy

quiet = lambda *a: None


def test_a_short_apg_run_raises_the_validation_return():
    """12 windows of 64 envs (xadap's APG task and default APG settings with the 128 × 128 networks and T/W 2-5 of
    the previous default, fixed seeds) raise the deterministic return of the validation stream's flights well
    above the starting policy's. (The default 64-wide net learns more slowly: 64.8 -> 69.6 in these 12 windows;
    docs/benchmarks.md, "Why this size".)"""
    from diffquad.envs.task import QuadTask
    from policies.xadap.apg_training import (
        APG_DEFAULTS,
        _networks,
        apg_inputs,
        saturation_penalty,
        training_task_config,
        validation_task,
    )
    from policies.xadap.step import task_spec
    from policies.xadap.training import TrainConfig

    torch.manual_seed(0)
    cfg = TrainConfig(num_envs=64, seed=2, compile_sim=False, head_hidden=(128, 128), state_hidden=(128, 128),
                      thrust_to_weight=(2.0, 5.0))  # ΔΩ observed, penalty 1: the default recipe
    _, actor, critic = _networks(cfg)
    task = QuadTask(training_task_config(cfg), task_spec(cfg.outer_loop(), cfg.commands()))

    def observe(o):
        actor.update_normalization(o)
        critic.update_normalization(o)

    observe(task.observations())
    trainer = APGTrainer(task, actor, critic, APG_DEFAULTS, observe=observe, inputs=apg_inputs(cfg),
                         penalty=saturation_penalty(cfg.apg_saturation_penalty))

    def val():
        actor.eval()
        v = validate(validation_task(cfg, 32), actor, 150)
        actor.train()
        return v

    before = val()
    for _ in range(12):
        row = trainer.step(12)
        assert torch.isfinite(torch.tensor(row["actor_loss"])) and row["grad_norm"] > 0
    after = val()
    assert after["return"] > before["return"] + 10.0, (before, after)  # measured: 64.8 -> 79.0
    assert trainer.env_steps == 12 * 32 * 64


def test_apg_phase1_resumes_and_feeds_phase2(tmp_path):
    """--algo apg writes rsl-rl-format checkpoints that phase 2 reads unchanged; --resume continues the iteration
    count, optimiser state and networks; a PPO resume of an APG run is refused."""
    from policies.xadap.training import TrainConfig, train

    small = dict(num_envs=8, adaptation_envs=8, adaptation_batch=4, adaptation_steps=2, seed=4, compile_sim=False)
    apg = APGConfig(horizon=4)
    s = train(TrainConfig(iterations=2, **small), tmp_path, ("1",), log=quiet, apg=apg)  # apg: the default
    assert (s["algo"], s["phase1"]["iterations"], s["phase1"]["env_steps"]) == ("apg", 2, 2 * 4 * 8)
    saved = torch.load(tmp_path / "phase1" / "model_2.pt", weights_only=False)
    assert saved["apg"]["trainer"]["iteration"] == 2 and "actor_state_dict" in saved
    s = train(TrainConfig(iterations=3, **small), tmp_path, ("1", "2"), resume=True, log=quiet, apg=apg)
    assert (s["phase1"]["iterations"], s["phase1"]["total_iterations"]) == (1, 3)
    resumed = torch.load(tmp_path / "phase1" / "model_3.pt", weights_only=False)
    assert resumed["apg"]["trainer"]["env_steps"] == 3 * 4 * 8
    adam = resumed["apg"]["trainer"]["actor_optimizer"]["state"]
    assert adam and {float(v["step"]) for v in adam.values()} == {3.0}  # Adam went on, not afresh
    assert s["phase2"]["phase1_checkpoint"] == "model_3.pt"
    _, _, blob = load_policy(tmp_path / "xadap.pt")
    assert blob["meta"]["phase1"]["algo"] == "apg"
    with pytest.raises(ValueError, match="--algo apg"):
        train(TrainConfig(algo="ppo", iterations=4, **small), tmp_path, ("1",), resume=True, log=quiet)
    with pytest.raises(ValueError, match="model_3.pt of an earlier run"):
        train(TrainConfig(iterations=4, **small), tmp_path, ("1",), log=quiet)


def test_train_and_the_cli_share_one_default_algorithm_and_its_sizes(tmp_path):
    """`TrainConfig.algo` is the default of both `train()` and `train/xadap.py --algo`; envs and iterations left
    at None become that algorithm's `ALGO_DEFAULTS`, given ones stay; an unknown algorithm is refused; phase 2
    alone of a PPO run records the run's algorithm and sizes, not the default's."""
    import inspect

    from cli_scripts import load_script

    from policies.xadap.training import ALGO_DEFAULTS, TrainConfig, train

    assert "algo" not in inspect.signature(train).parameters  # the config alone names it
    cli = load_script("train_xadap_default", "train/xadap.py")
    parse = lambda *args: cli.config_from_args(cli.build_parser().parse_args(list(args)))
    d = TrainConfig()
    assert parse() == d and d.algo == "apg"
    ppo = parse("--algo", "ppo")
    assert ppo == TrainConfig(algo="ppo") and ppo.head_hidden == (128, 128) and d.head_hidden == (64,)
    for cfg in (d, ppo):
        assert {k: getattr(cfg, k) for k in ALGO_DEFAULTS[cfg.algo]} == ALGO_DEFAULTS[cfg.algo]
    assert (TrainConfig(algo="ppo", num_envs=7).num_envs, TrainConfig(iterations=3).iterations) == (7, 3)
    with pytest.raises(ValueError, match="unknown algo 'sgd'; allowed: apg, ppo"):
        TrainConfig(algo="sgd")
    from policies.xadap.training import task_config

    wide = parse("--thrust_to_weight", "1.8", "8")  # the training vehicles' range, in every phase's task
    assert task_config(wide, 4).vehicles.thrust_to_weight == wide.thrust_to_weight == (1.8, 8.0)
    small = {"num_envs": 8, "steps_per_env": 4, "adaptation_envs": 8, "adaptation_batch": 4, "adaptation_steps": 2,
             "seed": 4, "compile_sim": False}
    train(TrainConfig(algo="ppo", iterations=1, **small), tmp_path, ("1",), log=quiet)
    s = train(TrainConfig(adaptation_steps=2, adaptation_envs=8, adaptation_batch=4, seed=4), tmp_path, ("2",),
              log=quiet)
    _, _, blob = load_policy(tmp_path / "xadap.pt")
    assert s["algo"] == "ppo" and blob["meta"]["phase1"]["algo"] == "ppo"
    assert {k: blob["meta"]["config"][k] for k in ("algo", "num_envs", "iterations")} == \
        {"algo": "ppo", "num_envs": 8, "iterations": 1}


@pytest.mark.parametrize("argv, message", [
    (["--algo", "sgd"], "--algo must be ppo or apg, got 'sgd'"),
    (["--algo", "apg", "--horizon", "0"], "--horizon must be an integer ≥ 1, got 0"),
    (["--algo", "ppo", "--horizon", "16"], "--horizon is a setting of --algo apg"),
    (["--algo", "ppo", "--saturation_penalty", "1"], "--saturation_penalty is a setting of --algo apg"),
    (["--algo", "ppo", "--rate_change_grad", "0"], "--rate_change_grad is a setting of --algo apg"),
    (["--saturation_penalty", "-1"], "apg_saturation_penalty must be a finite number ≥ 0, got -1.0"),
    (["--rate_change_grad", "2"], "apg_rate_change_grad must be a number in [0, 1], got 2.0"),
    (["--head_hidden", "0"], "head_hidden must be a non-empty tuple of integer widths ≥ 1, got (0,)"),
    (["--channels", "0"], "adaptation_channels must be an integer ≥ 1, got 0"),
    (["--latent_every", "0"], "latent_every must be an integer ≥ 1, got 0"),
    (["--thrust_to_weight", "0.5", "2"], "--thrust_to_weight must stay above 1, got (0.5, 2.0)"),
])
def test_train_cli_refuses_bad_apg_input(argv, message, capsys, tmp_path):
    from cli_scripts import exit_code, load_script

    code, err = exit_code(load_script("train_xadap", "train/xadap.py"), [*argv, "--out", str(tmp_path / "r")], capsys)
    assert code == 2 and message in err
    assert not (tmp_path / "r").exists()


def test_the_task_is_differentiable_in_windows_and_finite_at_zero_thrust():
    """Gradients of the reward w.r.t. the actions flow through QuadTask.step (xadap's observer, commander,
    rewards), stay finite with the rotors cut (a = −1: the square root's infinite slope is bounded), and a
    second window after `detach_()` back-propagates on its own."""
    from diffquad.envs.task import SQRT_GRAD_FLOOR, QuadTask, action_to_rotor_speeds
    from policies.xadap.step import task_spec
    from policies.xadap.training import TrainConfig, task_config

    cfg = TrainConfig(num_envs=6, seed=1)
    task = QuadTask(task_config(cfg, 6), task_spec(cfg.outer_loop(), cfg.commands()))
    for window in range(2):
        task.detach_()
        u = torch.full((6, 4), 0.0, requires_grad=True)
        total = 0
        for k in range(5):
            cut = torch.tensor([-3.0, 0, 0, 0]) if k == 2 else torch.zeros(4)  # collective beyond a = −1
            _, r, _, _ = task.step(u + cut - 0.4)
            total = total + r.sum()
        (g,) = torch.autograd.grad(total, u)
        assert torch.isfinite(g).all() and g.abs().sum() > 0, window
    a = torch.tensor([[-1.0, -0.5, 0.0, 1.0]], requires_grad=True)
    (ga,) = torch.autograd.grad(action_to_rotor_speeds(a, torch.tensor([100.0])).sum(), a)
    x = 0.5 * (a.detach() + 1)
    exact = 100.0 * 0.25 / torch.sqrt(x.clamp_min(SQRT_GRAD_FLOOR))
    assert torch.allclose(ga, exact) and torch.isfinite(ga).all()


def test_learning_curve_command_writes_both_curves(tmp_path):
    """bench/apg_vs_ppo.py's work (tiny sizes): one row per validation of each algorithm, on the same validation
    flights, as CSV, PNG and TensorBoard files; where APG reaches PPO's final return is found from the rows."""
    import csv

    from policies.xadap.curves import compare, reach, write_curves
    from policies.xadap.training import TrainConfig

    ppo = TrainConfig(algo="ppo", num_envs=16, steps_per_env=4, iterations=2, seed=1, compile_sim=False)
    apg_cfg = dataclasses.replace(ppo, algo="apg", num_envs=8, iterations=2)
    with pytest.raises(ValueError, match="algo='apg'"):
        compare(ppo, ppo, APGConfig(horizon=4), log=quiet)  # each curve runs its own algorithm
    res = compare(ppo, apg_cfg, APGConfig(horizon=4), ppo_every=1, apg_every=1, val_envs=4, val_steps=5, log=quiet)
    rows = res["rows"]
    assert [(r["algo"], r["iteration"]) for r in rows] == [("ppo", 0), ("ppo", 1), ("ppo", 2), ("apg", 0), ("apg", 1),
                                                            ("apg", 2)]
    assert rows[0]["return"] == rows[3]["return"]  # both start from the same networks on the same flights
    assert rows[2]["env_steps"] == 2 * 4 * 16 and rows[5]["env_steps"] == 2 * 4 * 8
    files = write_curves(rows, tmp_path)
    assert all(f.exists() for f in files) and (tmp_path / "curves.png").stat().st_size > 1000
    with open(tmp_path / "curves.csv") as f:
        assert len(list(csv.DictReader(f))) == 6
    assert reach(rows[3:], float("inf")) is None and reach(rows[3:], -float("inf")) == rows[3]


def test_the_rate_change_inputs_keep_their_values_and_scale_their_gradient():
    """`rate_change_inputs(f)`: the ΔΩ columns (the "policy" group's last 3) pass their values unchanged and their
    gradient × f; the other columns and groups are untouched; a factor outside [0, 1] is refused by name."""
    from policies.xadap.apg_training import RATE_CHANGE_COLUMNS, rate_change_inputs

    a, b = RATE_CHANGE_COLUMNS
    assert (a, b) == (12, 15)
    for f in (0.0, 0.25, 1.0):
        x = torch.randn(3, 15, requires_grad=True)
        priv = torch.randn(3, 29)
        o = rate_change_inputs(f)({"policy": x, "priv": priv})
        assert torch.equal(o["policy"], x) and o["priv"] is priv
        (g,) = torch.autograd.grad((o["policy"] * torch.arange(15.0)).sum(), x)
        want = torch.arange(15.0).expand(3, 15).clone()
        want[:, a:b] *= f
        assert torch.allclose(g, want)
    with pytest.raises(ValueError, match="ΔΩ gradient factor.*1.5"):
        rate_change_inputs(1.5)


def test_the_saturation_penalty_is_zero_inside_the_rotor_range_and_pushes_back_outside():
    """`saturation_penalty(w)`: 0 (and no gradient) while every per-rotor action MIX u is in [−1, 1]; beyond, the
    cost is w Σ (|a| − 1)² and its gradient descent moves the collective back in; weight 0 is None, < 0 refused."""
    from policies.xadap.apg_training import saturation_penalty

    pen = saturation_penalty(2.0)
    inside = torch.tensor([[0.2, 0.3, -0.4, 0.1]], requires_grad=True)
    assert float(pen(inside).detach()) == 0.0
    cut = torch.tensor([[-1.5, 0.0, 0.0, 0.0]], requires_grad=True)  # every rotor at a = −1.5
    cost = pen(cut)
    assert float(cost.detach()) == pytest.approx(2.0 * 4 * 0.25)
    (g,) = torch.autograd.grad(cost.sum(), cut)
    assert float(g[0, 0]) < 0  # descending the cost raises the collective
    assert saturation_penalty(0.0) is None
    with pytest.raises(ValueError, match="saturation penalty weight must be ≥ 0, got -1"):
        saturation_penalty(-1.0)


def test_the_default_recipe_is_apg_with_dOmega_observed_and_the_saturation_penalty(tmp_path):
    """`python train/xadap.py` trains phase 1 by APG with ΔΩ observed, its state gradient held and the saturation
    penalty 1 (`TrainConfig` fields, stored in the file's meta and read by the trainer); `--algo ppo` is rsl-rl's
    PPO at its own sizes; the flags change the fields; the phase's summary records what the trainer used."""
    from cli_scripts import load_script

    from policies.xadap.apg_training import APG_ITERATIONS, APG_NUM_ENVS
    from policies.xadap.training import TrainConfig, train

    cli = load_script("train_xadap_recipe", "train/xadap.py")
    def args(*argv):
        return cli.build_parser().parse_args(list(argv))

    cfg, d = cli.config_from_args(args()), TrainConfig(algo="ppo")
    assert args().algo == "apg" and cli.algo_config(cli.build_parser(), args()) is not None
    assert (cfg.num_envs, cfg.iterations) == (APG_NUM_ENVS, APG_ITERATIONS)
    assert (cfg.rate_change_obs, cfg.apg_rate_change_grad, cfg.apg_saturation_penalty) == (True, 0.0, 1.0)
    assert cfg.commands().rate_change  # deployed as trained
    ppo = cli.config_from_args(args("--algo", "ppo"))
    assert (ppo.num_envs, ppo.iterations) == (d.num_envs, d.iterations)
    assert cli.algo_config(cli.build_parser(), args("--algo", "ppo")) is None
    c = cli.config_from_args(args("--saturation_penalty", "0.5", "--rate_change_grad", "0.25", "--no-rate_change_obs"))
    assert (c.apg_saturation_penalty, c.apg_rate_change_grad, c.rate_change_obs) == (0.5, 0.25, False)
    c = cli.config_from_args(args("--head_hidden", "32", "32", "--state_hidden", "16", "--channels", "4",
                                  "--latent_every", "3"))
    assert (c.head_hidden, c.state_hidden, c.adaptation_channels, c.latent_every) == ((32, 32), (16,), 4, 3)
    cfg = TrainConfig(num_envs=8, iterations=1, adaptation_envs=8, adaptation_batch=4, adaptation_steps=2, seed=4,
                      compile_sim=False, apg_saturation_penalty=0.5)
    s = train(cfg, tmp_path, log=quiet, apg=APGConfig(horizon=4))
    assert (s["phase1"]["saturation_penalty"], s["phase1"]["rate_change_grad"]) == (0.5, 0.0)
    _, _, blob = load_policy(tmp_path / "xadap.pt")
    assert blob["meta"]["config"]["apg_saturation_penalty"] == 0.5 and blob["rate_change"] is True
