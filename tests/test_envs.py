"""RL environments: the task, the rsl-rl VecEnv and the torchrl adapter (tiny batches)."""

import pytest
import torch

from diffquad.envs import QuadTask, TaskConfig
from diffquad.envs.task import CRITIC_DIM, action_to_rotor_speeds, rotor_speeds_to_action
from policies.xadap.interface import OBS_DIM, PRIV_DIM
from policies.xadap.outer_loop import TiltPrioritizedLoop
from policies.xadap.step import CommandConfig, task_spec


def small_task(n=6, commands=None, **kw):
    return QuadTask(TaskConfig(num_envs=n, trajectory_pool=8, **kw), task_spec(TiltPrioritizedLoop(), commands))


def test_vec_env_steps_with_the_right_shapes():
    from diffquad.envs import RslRlVecEnv

    env = RslRlVecEnv(small_task())
    obs = env.get_observations()
    assert obs.batch_size == torch.Size([6])
    assert obs["policy"].shape == (6, OBS_DIM) and obs["priv"].shape == (6, PRIV_DIM)
    assert obs["critic"].shape == (6, CRITIC_DIM)
    obs, rew, done, extras = env.step(torch.zeros(6, env.num_actions))
    assert rew.shape == (6,) and done.shape == (6,) and done.dtype == torch.bool
    assert extras["time_outs"].shape == (6,)
    assert set(extras["log"]) >= {"reward/rate", "reward/position", "error/position_error"}
    assert env.episode_length_buf.tolist() == [1] * 6
    assert torch.isfinite(obs["policy"]).all()


def test_only_finished_envs_are_reset_and_re_randomised():
    task = small_task()
    for _ in range(3):
        task.step(task.prev_action)
    priv, steps, pos = task.priv.clone(), task.episode_length_buf.clone(), task.sim.state.pos.clone()
    mass = task.sim.params.mass.clone()
    # push env 2 far from its reference: the next step terminates and resets it
    s = task.sim.state
    s.pos[2] += 10.0
    _, _, terminated, _ = task.step(task.prev_action)
    assert terminated.tolist() == [False, False, True, False, False, False]
    keep = [0, 1, 3, 4, 5]
    assert task.episode_length_buf[2] == 0 and (task.episode_length_buf[keep] == steps[keep] + 1).all()
    torch.testing.assert_close(task.priv[keep], priv[keep])
    torch.testing.assert_close(task.sim.params.mass[keep], mass[keep])
    assert task.sim.params.mass[2] != mass[2] and not torch.equal(task.priv[2], priv[2])
    assert task.sim.state.pos[2].abs().max() < 1.0 and (task.sim.state.pos[keep] - pos[keep]).abs().max() < 0.5


def test_truncation_at_the_episode_length_and_history_layout():
    task = small_task(n=3, episode_s=0.05, history=16)
    hist = task.observations()["history"].view(3, 16, OBS_DIM)
    assert (hist[:, :-1] == 0).all() and torch.equal(hist[:, -1], task.observations()["policy"])
    truncated = None
    for _ in range(5):
        _, _, terminated, truncated = task.step(task.prev_action)
    assert (truncated | terminated).all() and (task.episode_length_buf == 0).all()


def test_action_mapping_is_thrust_linear_and_invertible():
    w_max = torch.tensor([1000.0, 2500.0])
    a = torch.tensor([[-1.0, 0.0, 0.5, 1.0], [-0.3, 0.2, 0.9, 2.0]])
    w = action_to_rotor_speeds(a, w_max)
    assert w[0].tolist() == pytest.approx([0.0, 1000 * 0.5**0.5, 1000 * 0.75**0.5, 1000.0])
    torch.testing.assert_close(rotor_speeds_to_action(w, w_max), a.clamp(-1, 1))


def test_torchrl_adapter_passes_check_env_specs():
    from torchrl.envs.utils import check_env_specs

    from diffquad.envs import TorchRLEnv

    env = TorchRLEnv(TaskConfig(num_envs=4, trajectory_pool=8), task_spec())
    check_env_specs(env)
    td = env.rollout(4, break_when_any_done=False)
    assert td["next", "policy"].shape == (4, 4, OBS_DIM) and td["next", "reward"].shape == (4, 4, 1)


def test_torchrl_partial_reset_touches_only_masked_envs():
    from tensordict import TensorDict

    from diffquad.envs import TorchRLEnv

    env = TorchRLEnv(TaskConfig(num_envs=4, trajectory_pool=8), task_spec())
    env.reset()
    env.step(TensorDict({"action": torch.zeros(4, 4)}, batch_size=[4]))
    mass = env.task.sim.params.mass.clone()
    mask = torch.tensor([[True], [False], [False], [False]])
    env.reset(TensorDict({"_reset": mask}, batch_size=[4]))
    assert env.task.episode_length_buf.tolist() == [0, 1, 1, 1]
    torch.testing.assert_close(env.task.sim.params.mass[1:], mass[1:])


def test_torchrl_partial_reset_leaves_the_other_envs_observer_and_history_as_they_were():
    """After a partial reset (torchrl's "_reset" mask between steps) the envs not reset observe, remember and
    step exactly as a twin env without the reset: their observer state (outer-loop integral and filter,
    command hold, observation filter, ΔΩ) and history do not advance."""
    from tensordict import TensorDict

    from diffquad.envs import TorchRLEnv

    cfg = TaskConfig(num_envs=4, trajectory_pool=8, history=4, seed=2)
    a, b = TorchRLEnv(cfg, task_spec()), TorchRLEnv(cfg, task_spec())
    act = TensorDict({"action": 0.1 * torch.ones(4, 4)}, batch_size=[4])
    for env in (a, b):
        env.reset()
        for _ in range(3):
            env.step(act)
    before = {k: v.clone() for k, v in a.task.observations().items()}
    integral = a.task.observer.outer.integral.clone()
    a.reset(TensorDict({"_reset": torch.tensor([[True], [False], [False], [False]])}, batch_size=[4]))
    after = a.task.observations()
    for k in ("policy", "history"):
        assert torch.equal(after[k][1:], before[k][1:]), k
        assert not torch.equal(after[k][0], before[k][0]), k
    assert torch.equal(a.task.observer.outer.integral[1:], integral[1:])
    for _ in range(3):
        oa, ob = a.step(act), b.step(act)
        for k in ("policy", "history", "critic"):
            assert torch.equal(oa["next", k][1:], ob["next", k][1:]), k


def test_bad_task_config_is_a_clear_error():
    with pytest.raises(ValueError, match="num_envs"):
        TaskConfig(num_envs=0)
    with pytest.raises(ValueError, match="PolicySpec"):
        QuadTask(TaskConfig(num_envs=2, trajectory_pool=4), TiltPrioritizedLoop())
    with pytest.raises(ValueError, match="TiltPrioritizedLoop"):
        task_spec(loop=1.0)
    from diffquad.envs import VehicleFamily

    with pytest.raises(ValueError, match="thrust_to_weight"):
        VehicleFamily(thrust_to_weight=(0.5, 2.0))


def test_vehicle_family_ranges_and_the_vehicles_outside_them():
    """The family's draws lie inside its own ranges; the paper's vehicle and large_quad are inside; the
    Crazyflie lies outside the scaled laws (arm 0.75, inertia_xy 0.65 of the scaled base, T/W 1.95), as do the
    2-kg heavy_quad (mass only) and the Hummingbird (T/W ≈ 10, inertia 1.5×); a wider family takes the
    Crazyflie in."""
    from diffquad import QuadParams
    from diffquad.envs.randomization import VehicleFamily

    fam = VehicleFamily()
    drawn = fam.sample(512, torch.Generator().manual_seed(0), "cpu", torch.float64)
    assert fam.violations(drawn) == []
    for name in ("aqb_quad", "large_quad"):
        assert fam.violations(QuadParams.preset(name, dtype=torch.float64)) == [], name
    for name in ("crazyflie", "aqb_crazyflie"):  # the two differ in tau_m and drag only, inside the family
        cf = fam.violations(QuadParams.preset(name, dtype=torch.float64))
        assert [v.split(" ")[0] for v in cf] == ["arm", "inertia", "thrust-to-weight"], (name, cf)
    assert fam.violations(QuadParams.preset("heavy_quad", dtype=torch.float64)) == [
        "mass (kg) [2.0] outside [0.025, 1.2]"]
    hb = fam.violations(QuadParams.preset("hummingbird", dtype=torch.float64))
    assert any(v.startswith("thrust-to-weight") for v in hb) and any(v.startswith("inertia") for v in hb)
    wide = VehicleFamily(arm_noise=0.3, inertia_noise=0.4, thrust_to_weight=(1.8, 5.0))
    assert wide.violations(QuadParams.preset("crazyflie", dtype=torch.float64)) == []


def test_episode_wind_gusts_have_the_dryden_spread_and_correlation_and_follow_resets():
    """Stationary Dryden gusts on the windy envs only: per-axis std = σ (σ_w/σ_u from the spec's ratio), one-step
    correlation of u = exp(−dt V / L_u) (first-order filter, exact discretisation), re-drawn rows only."""
    import math

    from diffquad.envs.randomization import EpisodeWind
    from diffquad.scenarios import dryden_low_altitude

    B, dt = 4000, 0.01
    w = EpisodeWind(B, 0.5, torch.Generator().manual_seed(3), "cpu", torch.float64, mean_speed=(2.0, 2.0),
                    gusts=True, dt=dt, gust_generator=torch.Generator().manual_seed(4))
    windy = w.velocity.norm(dim=-1) > 0
    assert 0.45 < float(windy.double().mean()) < 0.55
    L_u, _, _, ratio_w = dryden_low_altitude(2.0)
    psi = torch.atan2(w.velocity[:, 1], w.velocity[:, 0])
    along = torch.stack((torch.cos(psi), torch.sin(psi), torch.zeros_like(psi)), -1)
    steps = [w.step(dt) - w.velocity for _ in range(60)]
    g = torch.stack(steps)  # [T,B,3] gusts, world
    assert g[:, ~windy].abs().max() == 0  # no mean wind, no gusts
    sigma = w._sigma[windy, 0]
    assert float(sigma.min()) >= 0.25 and float(sigma.max()) <= 0.5  # the wind scenario's gust_std range
    u = (g[:, windy] * along[windy]).sum(-1) / sigma  # normalised along-wind gust
    wz = g[:, windy, 2] / (sigma * ratio_w)
    assert abs(float(u.pow(2).mean()) - 1) < 0.05 and abs(float(wz.pow(2).mean()) - 1) < 0.05
    rho = float((u[1:] * u[:-1]).mean() / u.pow(2).mean())
    assert abs(rho - math.exp(-dt * 2.0 / L_u)) < 0.01
    before = {k: getattr(w, k).clone() for k in ("velocity", "_sigma", "_zu", "_z2", "_c0")}
    w.reset(torch.tensor([5, 9]))
    keep = torch.ones(B, dtype=torch.bool)
    keep[[5, 9]] = False
    for k, v in before.items():
        assert torch.equal(getattr(w, k)[keep], v[keep]), k
    with pytest.raises(ValueError, match="dt"):
        EpisodeWind(4, 1.0, torch.Generator(), "cpu", torch.float32, gusts=True)
    with pytest.raises(ValueError, match="dt"):
        EpisodeWind(4, 1.0, torch.Generator(), "cpu", torch.float32, gusts=True, dt=0.01).step(0.02)


def test_task_wind_gusts_reach_the_simulator_and_the_privileged_vector_keeps_the_mean():
    from diffquad.envs.randomization import DisturbanceMix

    task = small_task(disturbances=DisturbanceMix(wind_prob=1.0, wind_gusts=True))
    task.step(task.prev_action)
    gust = task.sim.wind - task.wind.velocity
    assert float(gust.norm(dim=-1).min()) > 0  # every env windy, every env gusty
    torch.testing.assert_close(task.priv[:, -3:], task.wind.velocity)
    first = task.sim.wind.clone()
    task.step(task.prev_action)
    assert not torch.equal(task.sim.wind, first)  # the gusts move from one period to the next


def test_episode_wind_is_redrawn_for_reset_envs_only_and_reaches_the_simulator():
    from diffquad.envs.randomization import DisturbanceMix, EpisodeWind

    g = torch.Generator().manual_seed(0)
    w = EpisodeWind(2000, 0.5, g, "cpu", torch.float32)
    speed = w.velocity.norm(dim=-1)
    assert w.velocity[:, 2].abs().max() == 0 and float(speed.max()) <= 3.0 + 1e-5  # the wind scenario's range
    assert 0.4 < float((speed > 0).float().mean()) < 0.6
    before = w.velocity.clone()
    w.reset(torch.tensor([3, 7]))
    keep = torch.ones(2000, dtype=torch.bool)
    keep[[3, 7]] = False
    assert torch.equal(w.velocity[keep], before[keep])
    mask = torch.zeros(2000, dtype=torch.bool)
    mask[:1000] = True
    w.reset(mask)
    assert torch.equal(w.velocity[1000:], before[1000:]) and not torch.equal(w.velocity[:1000], before[:1000])
    with pytest.raises(ValueError, match="prob"):
        EpisodeWind(4, 1.5, g, "cpu", torch.float32)

    task = small_task(disturbances=DisturbanceMix(wind_prob=1.0))
    task.step(task.prev_action)
    torch.testing.assert_close(task.sim.wind, task.wind.velocity)
    torch.testing.assert_close(task.priv[:, -3:], task.wind.velocity)  # the privileged vector carries it
    wind = task.wind.velocity.clone()
    task.sim.state.pos[2] += 10.0  # terminates env 2: only its wind is re-drawn
    task.step(task.prev_action)
    keep = [0, 1, 3, 4, 5]
    torch.testing.assert_close(task.wind.velocity[keep], wind[keep])
    assert not torch.equal(task.wind.velocity[2], wind[2])
    torch.testing.assert_close(task.priv[:, -3:], task.wind.velocity)


def test_per_episode_motor_noise_gain_is_redrawn_for_reset_envs_only():
    from diffquad.envs.randomization import DisturbanceMix

    fixed = small_task(disturbances=DisturbanceMix(motor_noise_gain=(1.0, 1.0)))
    assert fixed.noise_gain is None and fixed.sim.motor_noise_gain is None  # (1, 1): nothing drawn
    assert DisturbanceMix().motor_noise_gain == (0.5, 1.6)  # the training default
    task = small_task(n=400)
    gain = task.noise_gain.clone()
    assert task.sim.motor_noise_gain is task.noise_gain
    assert 0.5 <= float(gain.min()) and float(gain.max()) <= 1.6 and float(gain.max() - gain.min()) > 0.9
    task.step(task.prev_action)
    task.sim.state.pos[2] += 10.0  # terminates env 2: only its gain is re-drawn
    task.step(task.prev_action)
    keep = torch.ones(400, dtype=torch.bool)
    keep[2] = False
    done = ~torch.isclose(task.noise_gain, gain)
    assert bool(done[2]) and not bool(done[keep & (task.episode_length_buf > 0)].any())
    assert task.sim.motor_noise_gain is task.noise_gain
    with pytest.raises(ValueError, match="motor_noise_gain"):
        DisturbanceMix(motor_noise_gain=(1.0, 0.5))


def test_random_rate_commands_replace_the_outer_loop_at_the_episode_start():
    task = small_task(n=64, commands=CommandConfig(rate_command_share=0.5, rate_command_s=0.05))
    obs = task.observer
    on = obs.random_command.clone()
    assert 0 < int(on.sum()) < 64
    torch.testing.assert_close(obs.rate_cmd[on], obs.random_rates[on])
    torch.testing.assert_close(obs.thrust_cmd[on], obs.random_thrust[on])
    lim = 2.0 * torch.tensor(CommandConfig().rate_command_std)
    assert (obs.random_rates.abs() <= lim + 1e-6).all()
    assert not torch.isclose(obs.rate_cmd[~on], obs.random_rates[~on]).all(-1).any()
    for _ in range(6):  # past 0.05 s every env flies the outer loop's command
        task.step(task.prev_action)
    assert not torch.isclose(obs.rate_cmd, obs.random_rates).all(-1).any()
