"""xadap: training smoke test, checkpoint round trip, TorchScript export, errors, and the shipped policy's flights."""

import os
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
from policies.xadap.interface import OBS_DIM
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
    obs, hist = torch.randn(5, OBS_DIM), torch.randn(5, 48, OBS_DIM)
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
    blob = torch.load(f, weights_only=True)
    blob["version"] = 1  # a file of the 12-observation format with deployment-only terms
    torch.save(blob, tmp_path / "v1.pt")
    with pytest.raises(ValueError, match=r"version 1.*12 observations.*retrain it with train/xadap\.py"):
        load_policy(tmp_path / "v1.pt")
    blob = torch.load(f, weights_only=True)
    blob["architecture"]["obs_dim"] = 12
    torch.save(blob, tmp_path / "shape.pt")
    with pytest.raises(ValueError, match="12 observations, this code 15"):
        load_policy(tmp_path / "shape.pt")
    for bad in ({"rate_damping": 4.0}, {"integral_gain": (0, 0, 0)}, {"jitter_schedule": True}):
        with pytest.raises(TypeError):  # no deployment-only overrides: the file's settings are the training's
            make_controller("xadap", checkpoint=f, **bad)


def test_exported_torchscript_equals_eager(tmp_path):
    from policies.xadap import XAdapController, export_torchscript

    from policies.xadap.interface import apply_mix

    f = save_policy(tmp_path / "x.pt", random_policy(1), TiltPrioritizedLoop(), 0.01, latent_every=3)
    ts = torch.jit.load(export_torchscript(tmp_path / "x.ts", f))
    pol, _, _ = load_policy(f)
    hist = torch.zeros(3, 48, OBS_DIM)
    for k in range(25):
        obs = torch.randn(3, OBS_DIM)
        hist = torch.cat((hist[:, 1:], obs[:, None]), 1)
        if k % 3 == 0:
            z = pol.latent(hist)
        torch.testing.assert_close(ts(obs), apply_mix(pol.output(obs, z), pol.mix), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(pol(obs, hist), apply_mix(pol.output(obs, pol.latent(hist)), pol.mix))
    assert isinstance(XAdapController(checkpoint=f), XAdapController)


def test_controller_history_matches_the_policy_on_the_full_history(tmp_path):
    """The controller's ring buffer of embeddings gives the latent of `XAdapPolicy.latent` on the plain
    history (oldest first, zeros before the start), through a partial reset of one env."""
    from diffquad.control.controller import Observation
    from diffquad.core.state import QuadState

    f = save_policy(tmp_path / "x.pt", random_policy(2), TiltPrioritizedLoop(), 0.01, latent_every=2)
    B = 3
    p = QuadParams.preset("large_quad", batch=B)
    ctrl = make_controller("xadap", checkpoint=f)
    ctrl.reset(p)
    pol = ctrl.policy
    seen = []  # the observations the step receives
    ctrl.step.register_forward_pre_hook(lambda module, args: seen.append(args[0].clone()))
    hist = torch.zeros(B, 48, OBS_DIM)
    traj = make_trajectory("circle", B, duration=2.0)
    g = torch.Generator().manual_seed(0)
    for k in range(60):
        if k == 30:
            ctrl.reset(p, env_ids=torch.tensor([1]))
            hist[1] = 0.0
        s = QuadState.hover(p)
        s = QuadState.unchecked(s.pos + 0.1 * torch.randn(B, 3, generator=g), s.vel, s.quat,
                                0.3 * torch.randn(B, 3, generator=g), s.rotor)
        t = torch.full((B,), 0.01 * k)
        obs = Observation(state=s, specific_force=torch.randn(B, 3, generator=g) + torch.tensor([0, 0, 9.8]),
                          rotor_speeds=s.rotor, t=t)
        ctrl(obs, traj(t))
        hist = torch.cat((hist[:, 1:], seen[-1][:, None]), 1)
        if k % 2 == 0:
            torch.testing.assert_close(ctrl.latent, pol.latent(hist), rtol=1e-5, atol=1e-5)


def test_the_observation_carries_the_rate_change_of_the_last_period():
    """ΔΩ (the last 3 observations) is Ω_k − Ω_k−1 of the body rates fed in, 0 on an env's first period after a
    reset (of every env or of one)."""
    from policies.xadap.step import XAdapObservation

    B = 3
    build = XAdapObservation(B, 0.01)
    g = torch.Generator().manual_seed(1)
    prev = None
    for k in range(8):
        omega = torch.randn(B, 3, generator=g)
        fresh = torch.tensor([k == 0, k in (0, 5), k == 0])
        x = build(omega, torch.tensor([[0.0, 0.0, 9.8]]).expand(B, 3), torch.full((B,), 9.8), torch.zeros(B, 3),
                  torch.zeros(B, 4), torch.full((B,), k), fresh)
        want = torch.zeros(B, 3) if prev is None else omega - prev
        want[fresh] = 0.0
        torch.testing.assert_close(x[:, 12:15], want)
        torch.testing.assert_close(x[:, :3], omega)
        prev = omega


def test_eval_cli_checkpoint_flag_errors(tmp_path):
    run = [sys.executable, str(ROOT / "eval" / "run.py"), "--num_trials", "2", "--duration", "0.1",
           "--out", str(tmp_path / "r"), "--no_progress"]
    bad = subprocess.run(run + ["--controller", "xadap", "--checkpoint", str(tmp_path / "nope.pt")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "does not exist" in bad.stderr
    geo = subprocess.run(run + ["--controller", "geo", "--checkpoint", str(DEFAULT_CHECKPOINT)],
                         capture_output=True, text=True)
    assert geo.returncode == 2 and "learned controller" in geo.stderr


@pytest.mark.slow
def test_short_training_is_deterministic_and_updates_the_policy():
    """Two short PPO runs with one seed with phase 1's simulator compiled (`compile_sim`) give the same weights, different from the initial ones. The first run compiles the
    substep (≈ 30 s of CPU with a cold inductor cache), the second reuses it. (A measurable rise of the mean
    reward needs ≈ 5 × 10⁵ samples on this task, minutes of CPU: see docs/xadap.md for the training curve;
    it is not checked here.)"""
    from diffquad.core.sim import control_period
    from policies.xadap.training import TrainConfig, _make_runner

    cfg = TrainConfig(algo="ppo", num_envs=16, iterations=2, steps_per_env=4, seed=3, compile_sim=True)

    def run():
        runner = _make_runner(cfg, None)
        assert runner.env.task.sim._period is not control_period  # the compiled period
        init = {k: v.clone() for k, v in runner.alg.actor.state_dict().items()}
        runner.learn(cfg.iterations)
        return init, runner.alg.actor.state_dict()

    init_a, a = run()
    init_b, b = run()
    for k in a:
        torch.testing.assert_close(init_a[k], init_b[k], rtol=0, atol=0)
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    assert any(not torch.equal(init_a[k], a[k]) for k in a if k.startswith("mlp"))


def test_short_training_raises_the_mean_reward():
    """40 PPO iterations (the default 3 epochs) of 128 envs × 16 steps (seed 0) on an easy variant of the task
    (hover from up to 0.5 rad of tilt and 1.5 rad/s, mid-size vehicles, no disturbance) raise the return of the
    deterministic policy on a fixed set of 256 evaluation episodes (2 s; the return of an episode stops at its
    termination). Measured with 128 × 128 networks: 37 → 77 (20 iterations: 37 → 52)."""
    from tensordict import TensorDict

    from diffquad.envs import QuadTask, TaskConfig
    from diffquad.envs.randomization import DisturbanceMix, VehicleFamily
    from policies.xadap.step import task_spec
    from policies.xadap.training import TrainConfig, _make_runner

    easy = dict(vehicles=VehicleFamily(mass=(0.5, 0.8), tau_motor=(0.02, 0.03)),
                disturbances=DisturbanceMix(payload_prob=0, wind_prob=0, force_prob=0, torque_prob=0,
                                            rotoreff_delta=0, latency_steps=(0, 0), motor_noise_std=0),
                hover_share=1.0, episode_s=2.0, init_tilt=0.5, init_rate=1.5,
                trajectory_pool=8)

    def mean_return(actor) -> float:
        task = QuadTask(TaskConfig(num_envs=256, seed=123, **easy), task_spec(), auto_reset=False)
        obs, total, alive = task.observations(), 0.0, torch.ones(256)
        for _ in range(200):
            with torch.no_grad():
                obs, r, term, _ = task.step(actor(TensorDict(dict(obs), batch_size=[256])))
            total += float((r * alive).sum())
            alive = alive * (~term).float()
        return total / 256

    cfg = TrainConfig(algo="ppo", num_envs=128, steps_per_env=16, seed=0, init_std=0.3, head_hidden=(128, 128),
                      state_hidden=(128, 128))
    runner = _make_runner(cfg, None, task=TaskConfig(num_envs=128, seed=0, **easy))
    before = mean_return(runner.alg.actor)
    runner.learn(40)
    after = mean_return(runner.alg.actor)
    assert after > 2.0 * before, (before, after)


@pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(), reason="no shipped checkpoint")
@pytest.mark.parametrize("vehicle, trajectory, rmse_max", [("large_quad", "hover", 0.03), ("aqb_quad", "hover", 0.03),
                                                            ("aqb_quad", "circle", 0.08), ("large_quad", "circle", 0.1)])
def test_shipped_checkpoint_flies_hover_and_circle(vehicle, trajectory, rmse_max):
    """Measured with the shipped file (2 m circle at 0.2 Hz from rest, no ramp; worst of the 4 envs): hover
    0.008 m (large_quad) and 0.006 m (aqb_quad), circle 0.023 m on the paper's vehicle, 0.028 m on large_quad."""
    B = 4
    p = QuadParams.preset(vehicle, batch=B)
    ctrl = make_controller("xadap")
    traj = make_trajectory(trajectory, B, duration=5.0)
    rec = fly(QuadSim(p), ctrl, traj, p, 5.0)
    err = (rec.pos - rec.pos_des).norm(dim=-1)
    assert not rec.diverged.any() and float(err.max()) < 0.5
    rmse = float(err.pow(2).mean(0).sqrt().max())
    assert rmse < rmse_max, rmse


def test_outer_loop_rate_feedforward_is_the_flatness_body_rate():
    """On the reference (state = reference position, velocity and desired attitude) the feedback terms vanish
    and the commanded rates are the reference's own body rates: their norm is the flatness result
    `thrust_and_body_rate` (an independent formula), and without feed-forward they are zero."""
    from diffquad.core.rotation import rotmat_to_quat
    from diffquad.core.state import QuadState
    from diffquad.trajectories.base import thrust_and_body_rate

    B = 5
    traj = make_trajectory("random", B, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    ref = traj(torch.linspace(0.5, 4.0, B, dtype=torch.float64))
    f = ref.acc + torch.tensor([0.0, 0.0, 9.81], dtype=torch.float64)
    z = f / f.norm(dim=-1, keepdim=True)
    xc = torch.stack((torch.cos(ref.yaw), torch.sin(ref.yaw), torch.zeros_like(ref.yaw)), -1)
    y = torch.linalg.cross(z, xc, dim=-1)
    y = y / y.norm(dim=-1, keepdim=True)
    x = torch.linalg.cross(y, z, dim=-1)
    q = rotmat_to_quat(torch.stack((x, y, z), -1))
    s = QuadState.unchecked(ref.pos, ref.vel, q, torch.zeros(B, 3, dtype=torch.float64),
                            torch.zeros(B, 4, dtype=torch.float64))
    thrust, rates = TiltPrioritizedLoop()(s, ref)
    t_ref, w_ref = thrust_and_body_rate(ref.acc, ref.jerk, ref.yaw_rate)
    torch.testing.assert_close(thrust, t_ref, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(rates.norm(dim=-1), w_ref, rtol=1e-6, atol=1e-9)
    assert float(w_ref.min()) > 0.05
    _, fb = TiltPrioritizedLoop(rate_feedforward=False)(s, ref)
    torch.testing.assert_close(fb, torch.zeros_like(fb), rtol=0, atol=1e-9)


def test_integral_action_removes_the_steady_offset_of_a_constant_force(tmp_path):
    """Hover against a constant sideways force of 0.1 weight with the shipped weights: the outer loop without
    integral action (and without drag compensation, which would cancel the force itself) leaves an offset;
    with the training's integral gain it is driven out (final error measured after 6 s)."""
    from dataclasses import replace

    from diffquad.core.disturbance import Disturbances

    B = 2
    p = QuadParams.preset("large_quad", batch=B)
    force = torch.tensor([[0.1, 0.0, 0.0]]).expand(B, 3) * float(p.mass[0]) * 9.81
    pol, loop, blob = load_policy()
    assert all(v > 0 for v in loop.integral_gain)

    def final_error(ki):
        f = save_policy(tmp_path / f"{ki[0]}.pt", pol, replace(loop, integral_gain=ki, drag_compensation=False),
                        blob["dt"], latent_every=blob["latent_every"])
        sim = QuadSim(p, disturbances=Disturbances(force=force.clone()))
        rec = fly(sim, make_controller("xadap", checkpoint=f), make_trajectory("hover", B, duration=6.0), p, 6.0)
        assert not rec.diverged.any()
        return float((rec.pos[-50:] - rec.pos_des[-50:]).norm(dim=-1).mean())

    without, with_ki = final_error((0.0, 0.0, 0.0)), final_error(loop.integral_gain)
    assert without > 0.05 and with_ki < 0.3 * without, (without, with_ki)
    with pytest.raises(ValueError, match="integral_gain"):
        TiltPrioritizedLoop(integral_gain=(1.0, -1.0, 0.0))


def test_heading_integral_removes_the_steady_heading_error_of_a_constant_yaw_torque(tmp_path):
    """Hover under a constant yaw torque with the shipped weights: without the outer loop's heading integral the
    learned rate loop holds a steady heading error; with it (k_ψ 2 1/s²) the error is driven out (mean |ψ_e| over
    the last 0.5 s of 6 s); bad gains are clear errors."""
    from dataclasses import replace

    from diffquad.core.disturbance import Disturbances
    from diffquad.evaluation.metrics import wrap_angle

    B = 2
    p = QuadParams.preset("large_quad", batch=B)
    torque = torch.tensor([[0.0, 0.0, 1.0]]).expand(B, 3) * float(p.mass[0]) * 9.81 * float(p.arm_length[0]) * 0.03
    pol, loop, blob = load_policy()

    def final_heading_error(k):
        f = save_policy(tmp_path / f"{k}.pt", pol, replace(loop, yaw_integral_gain=k), blob["dt"],
                        latent_every=blob["latent_every"])
        sim = QuadSim(p, disturbances=Disturbances(torque=torque.clone()))
        rec = fly(sim, make_controller("xadap", checkpoint=f), make_trajectory("hover", B, duration=6.0), p, 6.0)
        assert not rec.diverged.any()
        return float(wrap_angle(rec.yaw[-50:] - rec.yaw_des[-50:]).abs().mean())

    without, with_k = final_heading_error(0.0), final_heading_error(2.0)
    assert without > 0.02 and with_k < 0.3 * without, (without, with_k)
    for bad in (-1.0, float("nan"), True):
        with pytest.raises(ValueError, match="yaw_integral_gain"):
            TiltPrioritizedLoop(yaw_integral_gain=bad)


def test_a_continued_run_keeps_its_own_network_sizes_and_task():
    """--resume / phase 2 alone take the sizes and the motor-noise gain from the run's summary.json config
    (JSON lists); a run older than the gain (no key) trained without it and continues without it."""
    import dataclasses
    import json

    from policies.xadap.training import TrainConfig, continued_config

    cfg = TrainConfig()
    saved = json.loads(json.dumps(dataclasses.asdict(TrainConfig(head_hidden=(64, 64), motor_noise_gain=(0.2, 2.0),
                                                                 iterations=7))))
    got = continued_config(cfg, saved)
    assert (got.head_hidden, got.motor_noise_gain, got.state_hidden) == ((64, 64), (0.2, 2.0), cfg.state_hidden)
    assert got.iterations == cfg.iterations  # not a run field: the command line's
    del saved["motor_noise_gain"]
    assert continued_config(cfg, saved).motor_noise_gain == (1.0, 1.0)
    windy = json.loads(json.dumps(dataclasses.asdict(TrainConfig(wind_prob=0.3, wind_gusts=True))))
    got = continued_config(cfg, windy)
    assert (got.wind_prob, got.wind_gusts) == (0.3, True)
    assert got.disturbance_mix().wind_gusts and got.disturbance_mix().wind_prob == 0.3
    with pytest.raises(ValueError, match="wind_prob"):
        TrainConfig(wind_gusts=True)  # gusts without any wind
    del windy["wind_prob"], windy["wind_gusts"]  # a run older than the wind fields trained without wind
    assert (continued_config(cfg, windy).wind_prob, continued_config(cfg, windy).wind_gusts) == (0.0, False)
    assert continued_config(cfg, dataclasses.asdict(cfg)) == cfg


def test_train_cli_refuses_a_bad_ppo_size(capsys):
    """`python train/xadap.py --iterations 0` exits 2 naming the option and the allowed range, before any
    training; the removed deployment-only option is unknown."""
    from cli_scripts import exit_code, load_script

    cli = load_script("train_xadap", "train/xadap.py")
    code, err = exit_code(cli, ["--iterations", "0"], capsys)
    assert code == 2 and "iterations must be an integer ≥ 1" in err
    code, err = exit_code(cli, ["--rate_damping", "4"], capsys)
    assert code == 2 and "--rate_damping" in err


def test_the_heading_recipe_flags_reach_the_training_task_and_the_deployed_loop(capsys):
    """`--heading_integral K --yaw_rate_reward W SCALE` set the loop the task trains with and the file deploys
    and the task's yaw-rate reward; without them (PPO or APG) the loop has no heading integral and the reward is
    `RewardWeights`'; bad values exit 2 naming the option."""
    from cli_scripts import exit_code, load_script

    from diffquad.envs.task import RewardWeights
    from policies.xadap.training import task_config

    cli = load_script("train_xadap_heading", "train/xadap.py")
    parse = lambda *args: cli.config_from_args(cli.build_parser().parse_args(list(args)))  # noqa: E731
    for cfg in (parse(), parse("--algo", "apg")):
        assert cfg.outer_loop() == TiltPrioritizedLoop() and task_config(cfg, 8).rewards == RewardWeights()
    cfg = parse("--heading_integral", "2", "--yaw_rate_reward", "0.3", "0.25")
    assert cfg.outer_loop().yaw_integral_gain == 2.0 and cfg.rate_change_obs
    assert (task_config(cfg, 8).rewards.yaw_rate, task_config(cfg, 8).rewards.yaw_rate_scale) == (0.3, 0.25)
    code, err = exit_code(cli, ["--heading_integral", "-1"], capsys)
    assert code == 2 and "--heading_integral" in err
    code, err = exit_code(cli, ["--yaw_rate_reward", "0.3", "0"], capsys)
    assert code == 2 and "yaw_rate_reward_scale" in err


def test_resume_continues_each_phase_only_on_its_own_run(tmp_path):
    """Phase 2 resumes its encoder only when it regressed the latent of today's latest phase-1 checkpoint (after
    phase 1 went on it starts afresh); a fresh phase 1 into a folder with checkpoints is refused (phase 2 would
    take the other run's latest checkpoint)."""
    from policies.xadap.training import TrainConfig, train

    small = dict(algo="ppo", num_envs=16, steps_per_env=4, adaptation_envs=8, adaptation_batch=4, seed=5,
                 compile_sim=False)
    quiet = lambda *a: None
    s = train(TrainConfig(iterations=1, adaptation_steps=3, **small), tmp_path, log=quiet)
    assert (s["phase2"]["steps"], s["phase2"]["phase1_checkpoint"]) == (3, "model_0.pt")
    from policies.xadap.checkpoint import deployment_settings

    _, outer, blob = load_policy(tmp_path / "xadap.pt")  # deploys exactly what it trained with
    cfg = TrainConfig(algo="ppo")  # the run's
    assert outer == cfg.outer_loop() and blob["meta"]["config"]["latent_every"] == cfg.latent_every
    assert deployment_settings(blob) == {"latent_every": cfg.latent_every, "command_every": cfg.commands().command_every,
                                         "accel_cutoff_hz": cfg.commands().accel_cutoff_hz,
                                         "rate_change": cfg.commands().rate_change}
    assert blob["meta"]["torch"] == str(torch.__version__) and blob["meta"]["wall_s"] > 0
    st = torch.load(tmp_path / "phase2" / "adaptation.pt", weights_only=True)
    assert (st["step"], st["phase1_checkpoint"]) == (3, "model_0.pt")
    s = train(TrainConfig(iterations=2, adaptation_steps=5, **small), tmp_path, resume=True, log=quiet)
    assert s["phase1"]["iterations"] == 1
    assert (s["phase2"]["steps"], s["phase2"]["phase1_checkpoint"]) == (5, "model_1.pt")  # afresh, all 5 steps
    s = train(TrainConfig(iterations=2, adaptation_steps=7, **small), tmp_path, ("2",), resume=True, log=quiet)
    assert s["phase2"]["steps"] == 2  # the same phase-1 checkpoint: steps 5 and 6 only
    with pytest.raises(ValueError, match=r"model_1\.pt of an earlier run.*--resume"):
        train(TrainConfig(iterations=1, adaptation_steps=3, **small), tmp_path, ("1",), log=quiet)


def test_torchrun_processes_get_their_own_gpu_and_rank_zero_alone_writes(tmp_path, monkeypatch):
    """Under torchrun (WORLD_SIZE > 1) rsl-rl trains one CUDA device per process: --device cuda becomes
    cuda:<LOCAL_RANK>, a CPU device is a clear error (here, without a GPU, the CLI exits 2 before any work); a
    worker rank trains phase 1 and writes no summary or policy; loading the phase-1 actor (phase 2, rank 0 alone)
    does not join the process group."""
    from policies.xadap.training import TrainConfig, distributed_device, load_phase1_actor, train

    assert distributed_device("cpu", {}) == ("cpu", 0, 1)
    env = {"WORLD_SIZE": "4", "RANK": "5", "LOCAL_RANK": "1"}
    assert distributed_device("cuda", env) == ("cuda:1", 5, 4)
    assert distributed_device("cuda:1", env) == ("cuda:1", 5, 4)
    for bad in ("cpu", "cuda:0"):
        with pytest.raises(ValueError, match=r"torchrun \(WORLD_SIZE=4\).*cuda:1"):
            distributed_device(bad, env)
    cli = subprocess.run([sys.executable, str(ROOT / "train" / "xadap.py"), "--algo", "ppo", "--out",
                          str(tmp_path / "cli")], capture_output=True, text=True, env={**os.environ, "WORLD_SIZE": "2"},
                         check=False)
    assert cli.returncode == 2 and "--device 'cpu' under torchrun" in cli.stderr
    cli = subprocess.run([sys.executable, str(ROOT / "train" / "xadap.py"), "--out", str(tmp_path / "cli")],
                         capture_output=True, text=True, env={**os.environ, "WORLD_SIZE": "2"}, check=False)
    assert cli.returncode == 2 and "--algo apg trains in one process" in cli.stderr  # the default: run it alone
    assert not (tmp_path / "cli").exists()

    cfg = TrainConfig(algo="ppo", num_envs=16, steps_per_env=4, iterations=1, adaptation_steps=2, adaptation_envs=8,
                      adaptation_batch=4, seed=5, compile_sim=False)
    from policies.xadap.training import RANK_SEED_STRIDE, _make_runner

    seeds = [_make_runner(cfg, None, rank=r).env.task.cfg.seed for r in (0, 3)]
    assert seeds == [5, 5 + 3 * RANK_SEED_STRIDE]  # each rank draws its own vehicles and disturbances
    assert train(cfg, tmp_path / "w", rank=1, world_size=2, log=lambda *a: None) == {}
    assert not (tmp_path / "w" / "summary.json").exists() and not (tmp_path / "w" / "xadap.pt").exists()
    monkeypatch.setenv("WORLD_SIZE", "2")  # a CPU runner would refuse to join: the loader must stay alone
    actor, source = load_phase1_actor(cfg, tmp_path / "w")
    assert source.name == "model_0.pt" and not actor.training


@pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(), reason="no shipped checkpoint")
def test_shipped_checkpoint_flies_the_paper_simulators_crazyflie_circle_under_its_motor_noise():
    """The Crazyflie of the paper's simulator (5-ms motors) under that file's 100 rad/s motor noise, clipped to
    the motor range, circle: the shipped file stays within 0.15 m of the reference and its worst RMSE over these
    4 envs measured 0.081 m (geo: 0.256 m in 100 trials of `eval/run.py --vehicle aqb_crazyflie --trajectory
    circle --motor_noise 100`, docs/xadap.md)."""
    from diffquad.core.disturbance import Disturbances

    B = 4
    p = QuadParams.preset("aqb_crazyflie", batch=B)
    sim = QuadSim(p, disturbances=Disturbances(motor_noise_std=100.0, motor_noise_clip=True),
                  generator=torch.Generator().manual_seed(5))
    rec = fly(sim, make_controller("xadap"), make_trajectory("circle", B, duration=5.0), p, 5.0)
    err = (rec.pos - rec.pos_des).norm(dim=-1)
    assert not rec.diverged.any() and float(err.max()) < 0.15, float(err.max())
    rmse = float(err.pow(2).mean(0).sqrt().max())
    assert rmse < 0.09, rmse


def test_shipped_file_is_the_output_of_its_recorded_command():
    """The shipped file's meta records the command, the commit (a clean tree), torch's version and the wall time;
    the recorded command, parsed by train/xadap.py, resolves to the `TrainConfig` stored in the file, and the
    file deploys exactly that config's outer loop, hold, filter and refresh. The file is under 1 MiB."""
    import dataclasses
    import shlex

    from cli_scripts import load_script
    from policies.xadap.checkpoint import deployment_settings

    _, outer, blob = load_policy()
    meta = blob["meta"]
    argv = shlex.split(meta["command"])
    assert argv[:2] == ["python", "train/xadap.py"]
    assert len(meta["commit"]) == 40 and meta["torch"] and meta["wall_s"] > 0
    cli = load_script("train_xadap_recorded", "train/xadap.py")
    parsed = cli.build_parser().parse_args(argv[2:])
    cfg = cli.config_from_args(parsed)
    assert meta["phase1"]["algo"] == parsed.algo  # trained by the algorithm the command names
    # a field newer than the file is absent from its config; the run then flew that field's RUN_FIELDS value
    from policies.xadap.training import RUN_FIELDS

    newer = {k: v for k, v in RUN_FIELDS.items() if v is not None and k not in meta["config"]}
    if "algo" not in meta["config"]:  # a file older than TrainConfig.algo: its phase 1's
        newer["algo"] = meta["phase1"]["algo"]
    assert dataclasses.asdict(cfg) == {**meta["config"], **newer}
    c = cfg.commands()
    assert outer == cfg.outer_loop()
    assert deployment_settings(blob) == {"latent_every": cfg.latent_every, "command_every": c.command_every,
                                         "accel_cutoff_hz": c.accel_cutoff_hz, "rate_change": c.rate_change}
    assert DEFAULT_CHECKPOINT.stat().st_size < 1 << 20
