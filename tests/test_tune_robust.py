"""The robust tuning objective and the start-vs-tuned comparison (docs/tuning.md).

* the robust trials' latency and model-uncertainty draws stay within the stated ranges, on top of exactly the
  nominal objective's trials;
* `robust=False` is the nominal objective (the same trials and loss as a hand-built nominal problem);
* the comparison of a tiny tuning run holds every normal-mode experiment and the delay margin for both gain
  sets, equal to independent `eval/run.py` runs of the written gains at the comparison's seed.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from diffquad.evaluation.resolve import resolve
from diffquad.evaluation.settings import SETTINGS
from diffquad.optim import Problem, TrialStream
from diffquad.optim import gains as tuning
from diffquad.optim.compare import NORMAL_EXPERIMENTS, report_seed
from diffquad.optim.robust import ROBUST_HEADING_WEIGHT, RobustConfig, RobustStream, loss_config
from diffquad.optim.rollout import LossConfig
from diffquad.optim.tune import TuneOptions, build_problem, check, initial_gains

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(batch=2, horizon=0.5, heldout_trials=2, heldout_duration=0.5, trajectory="circle", compile=False)


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("experiment", ["no", "latency", "rotoreff"])
def test_robust_draws_stay_in_their_ranges(experiment):
    cfg = RobustConfig(uncertainty_range=0.1, max_latency_steps=3, rotor_eff_range=0.3)
    args = (resolve("clean", experiment=experiment, trajectory="circle", seed=7, num_trials=32, duration=0.5), 64, 0.5)
    plain, rob = TrialStream(*args), RobustStream(*args, robust=cfg)
    for a, b in ((plain(3), rob(3)), (plain.heldout(), rob.heldout())):
        extra = b.sample.extra_latency
        assert extra.dtype == torch.long and int(extra.min()) >= 0 and int(extra.max()) <= 3
        assert len(set(extra.tolist())) == 4  # every value of {0, 1, 2, 3} is drawn among 64 envs
        base = a.disturbances().latency_steps
        base = torch.zeros_like(extra) if base is None else base
        assert torch.equal(b.disturbances().latency_steps, base + extra)
        # the experiment's own trials are untouched (same true vehicles but for their rotors, same trajectory);
        # each rotor's effectiveness × 1 + U(−0.3, 0.3), on the experiment's own (rotoreff: its own draw too)
        assert torch.equal(b.true_params.mass, a.true_params.mass)
        k = b.true_params.motor_eff / a.true_params.motor_eff
        assert float(k.min()) >= 0.7 - 1e-6 and float(k.max()) <= 1.3 + 1e-6 and float(k.max() - k.min()) > 0.4
        assert torch.equal(b.sample.true_params(b.nominal).motor_eff, b.true_params.motor_eff)
        t = torch.full((64,), 0.3)
        assert torch.equal(b.trajectory(t).pos, a.trajectory(t).pos)
        for f in ("mass", "arm_length", "k_thrust", "k_torque", "tau_motor", "omega_max"):
            ratio = getattr(b.reference_params, f) / getattr(a.reference_params, f)
            assert float(ratio.min()) >= 0.9 - 1e-6 and float(ratio.max()) <= 1.1 + 1e-6, f
            assert float(ratio.max() - ratio.min()) > 0.1, f  # really perturbed, env by env
        jr = torch.diagonal(b.reference_params.inertia, dim1=-2, dim2=-1) / torch.diagonal(
            a.reference_params.inertia, dim1=-2, dim2=-1)
        assert float(jr.min()) >= 0.9 - 1e-6 and float(jr.max()) <= 1.1 + 1e-6
    # fresh draws every iteration, fixed held-out
    assert not torch.equal(rob(3).sample.extra_latency, rob(4).sample.extra_latency)
    assert rob.heldout() is rob.heldout()


@pytest.mark.parametrize("bad, message", [
    (dict(uncertainty_range=1.0), "uncertainty_range"), (dict(max_latency_steps=-1), "max_latency_steps"),
    (dict(max_latency_steps=1.5), "max_latency_steps"), (dict(heading_weight=-1.0), "heading_weight"),
    (dict(rotor_eff_range=1.0), "rotor_eff_range"), (dict(rotor_eff_range=-0.1), "rotor_eff_range")])
def test_robust_config_refuses_bad_values(bad, message):
    with pytest.raises(ValueError, match=message):
        RobustConfig(**bad)


def test_robust_off_is_the_nominal_objective():
    off = TuneOptions.create("geo", robust=False, **TINY)
    assert loss_config(off) == LossConfig()
    assert loss_config(TuneOptions.create("geo", **TINY)).heading_weight == ROBUST_HEADING_WEIGHT
    assert loss_config(TuneOptions.create("geo", heading_weight=0.5, **TINY)).heading_weight == 0.5
    info = check(off)
    base, _ = initial_gains(off, info)
    problem, stream = build_problem(off, base, info)
    assert type(stream) is TrialStream
    z0 = problem.space.encode(base.as_dict())
    # a nominal problem built by hand, as tuning did before the robust objective
    r = resolve(None, ["geo"], experiment="no", trajectory="circle", seed=0, num_trials=2, duration=0.5)
    ref_stream = TrialStream(r, 2, 0.5)
    ref = Problem(problem.space, tuning.make_builder(info, base, **r.controller_options[info.name]), ref_stream,
                  ref_stream.heldout(), loss=LossConfig())
    got, want = problem.loss_grad(z0, stream(1)), ref.loss_grad(z0, ref_stream(1))
    assert got.loss == want.loss and torch.equal(got.grad, want.grad)
    # the robust objective flies other trials and weights the heading: another loss
    on = TuneOptions.create("geo", **TINY)
    rp, rs = build_problem(on, base, info)
    assert isinstance(rs, RobustStream) and rp.loss_cfg.heading_weight == ROBUST_HEADING_WEIGHT
    assert rp.losses([z0], rs(1))[0][0] != got.loss
    # and its gradient flows through the per-env latency ring (an in-place ring write used to break it)
    trials = rs(1)
    assert int(trials.sample.extra_latency.max()) > 0
    rg = rp.loss_grad(z0, trials)
    assert bool(torch.isfinite(rg.grad).all()) and float(rg.grad.abs().max()) > 0


def test_report_seed_is_held_out():
    seeds = {report_seed(s) for s in range(200)}
    assert seeds.isdisjoint(s.seed for s in SETTINGS.values()) and len(seeds) == 200


def test_comparison_matches_eval_run(tmp_path, capsys):
    tune = _load("tune_gains_robust", ROOT / "train" / "tune_gains.py")
    evalrun = _load("eval_run_for_robust", ROOT / "eval" / "run.py")
    out = tmp_path / "t" / "gains.json"
    argv = ["--controller", "geo", "--out", str(out), "--iterations", "1", "--eval_every", "1", "--batch", "2",
            "--heldout_trials", "1", "--horizon", "0.5", "--heldout_duration", "0.5", "--trajectory", "circle",
            "--init_scale", "0.7", "--lr", "0.3", "--compare_trials", "2", "--no_progress", "--no_tensorboard",
            "--no_compile"]
    assert tune.main(argv) == 0
    printed = capsys.readouterr().out
    rec = json.loads(out.with_name("gains.tune.json").read_text())
    comp = rec["comparison"]
    assert comp["labels"] == ["start", "tuned"] and list(comp["experiments"]) == list(NORMAL_EXPERIMENTS)
    assert comp["seed"] == report_seed(0) and comp["num_trials"] == 2
    assert rec["objective"]["robust"] and rec["objective"]["max_latency_steps"] == 5
    assert "held-out comparison" in printed and "delay margin" in printed
    files = {"start": tmp_path / "start.json", "tuned": out}
    files["start"].write_text(json.dumps({"geo": rec["start_gains"]}))
    assert json.loads(out.read_text())["geo"] == rec["best_gains"]
    common = ["--controller", "geo", "--seed", str(comp["seed"]), "--no_progress"]
    for label, path in files.items():
        for exp in NORMAL_EXPERIMENTS:
            res = tmp_path / f"{label}-{exp}"
            assert evalrun.main([*common, "--gains", str(path), "--experiment", exp, "--num_trials", "2",
                                 "--duration", "0.5", "--trajectory", "circle", "--out", str(res)]) == 0
            want = json.loads((res / "summary.json").read_text())["controllers"]["geo"]
            got = comp["experiments"][exp][label]
            for k in ("pos_rmse_mean", "heading_err_mean_deg", "success_rate", "n_failed"):
                assert got[k] == pytest.approx(want[k], rel=1e-4, abs=1e-7), (label, exp, k)
        res = tmp_path / f"{label}-dm"
        assert evalrun.main([*common, "--gains", str(path), "--delay_margin", "--duration", "0.5",
                             "--out", str(res)]) == 0
        want = json.loads((res / "delay_margin.json").read_text())["controllers"]["geo"]
        assert comp["delay_margin"]["margins"][label] == want["margins"]
        tilt = comp["delay_margin"]["max_tilt_at_margin_deg"][label]
        for t, deg in want["max_tilt_at_margin_deg"].items():  # the file's 0.1° resolution
            assert (tilt[t] is None) == (deg is None) and (deg is None or abs(tilt[t] - deg) <= 0.05 + 1e-3), t
    assert "largest tilt of the flight at the margin" in printed
    capsys.readouterr()


@pytest.mark.parametrize("argv, message", [
    (["--compare_trials", "-1"], "compare_trials must be an integer ≥ 0"),
    (["--robust_latency_steps", "-2"], "--robust_latency_steps must be an integer ≥ 0"),
    (["--robust_uncertainty", "1.5"], "--robust_uncertainty must be a number in [0, 1)"),
    (["--robust_rotor_eff", "1"], "--robust_rotor_eff must be a number in [0, 1)"),
    (["--robust", "maybe"], "invalid choice: 'maybe'"),
])
def test_bad_robust_arguments_exit_2(argv, message, capsys):
    tune = _load("tune_gains_robust_bad", ROOT / "train" / "tune_gains.py")
    with pytest.raises(SystemExit) as e:
        tune.main(["--controller", "geo", *argv])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_nominal_share_keeps_the_last_envs_unperturbed_and_the_others_draws():
    """`nominal_share` s: the last round(s·B) envs fly the experiment's own draw alone (no extra latency, the
    reference model and rotors unchanged); the other envs keep exactly the draws they get without the share."""
    args = (resolve("clean", experiment="no", trajectory="circle", seed=7, num_trials=8, duration=0.5), 16, 0.5)
    plain = TrialStream(*args)
    full = RobustStream(*args, robust=RobustConfig(max_latency_steps=3))
    share = RobustStream(*args, robust=RobustConfig(max_latency_steps=3, nominal_share=0.25))
    a, b, c = plain(2), full(2), share(2)
    nom = c.sample.nominal
    assert nom.tolist() == [False] * 12 + [True] * 4
    assert int(c.sample.extra_latency[nom].abs().max()) == 0
    assert torch.equal(c.sample.extra_latency[~nom], b.sample.extra_latency[~nom])
    assert int(b.sample.extra_latency[nom].max()) > 0  # without the share these envs were delayed
    for f in ("mass", "k_torque", "tau_motor"):
        assert torch.equal(getattr(c.reference_params, f)[nom], getattr(a.reference_params, f)[nom]), f
        assert torch.equal(getattr(c.reference_params, f)[~nom], getattr(b.reference_params, f)[~nom]), f
    assert torch.equal(c.true_params.motor_eff[nom], a.true_params.motor_eff[nom])
    assert torch.equal(c.true_params.motor_eff[~nom], b.true_params.motor_eff[~nom])
    with pytest.raises(ValueError, match="nominal_share must be a number in"):
        RobustConfig(nominal_share=1.0)


def test_nominal_share_weighs_the_heading_on_the_nominal_envs_alone():
    """With a nominal share the heading term is each nominal env's × 1 / share and 0 on the others: the loss
    is the position loss plus, on the nominal envs, heading_weight / share × the mean squared yaw error."""
    from diffquad.optim.problem import trial_losses
    from diffquad.optim.rollout import env_losses, fly_flight

    opts = TuneOptions.create("geo", robust_nominal_share=0.5, robust_latency_steps=2, **{**TINY, "batch": 4})
    info = tuning.check_controller("geo")
    base, _ = initial_gains(opts, info)
    problem, stream = build_problem(opts, base, info)
    trials = stream(1)
    z = problem.space.encode({n: getattr(base, n) for n in tuning.tuned_names(info, None)})
    with torch.no_grad():
        rec = fly_flight(problem.build(problem.values(z), trials))
    cfg = problem.loss_cfg
    assert cfg.heading_weight == ROBUST_HEADING_WEIGHT
    pos = env_losses(rec, trials.reference_params, LossConfig(heading_weight=0.0))
    head = env_losses(rec, trials.reference_params, LossConfig(heading_weight=1.0)) - pos
    nom = trials.sample.nominal
    assert nom.tolist() == [False, False, True, True] and float(head.min()) > 0
    got = trial_losses(rec, trials, cfg)
    want = pos + torch.where(nom, cfg.heading_weight / 0.5 * head, torch.zeros_like(head))
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-9)
    # the problem's own loss and held-out score are that loss
    assert problem.loss_grad(z, trials).loss == pytest.approx(float(got.mean()), rel=1e-5)


def test_a_controller_class_declares_its_own_robust_defaults(monkeypatch):
    """`robust_defaults` on a controller class sets the knobs left None (latency range, nominal share, heading
    weight); a value
    given explicitly wins; an unknown knob is refused naming the allowed ones."""
    from diffquad.control import registry
    from diffquad.optim.robust import robust_config

    plain = robust_config(TuneOptions.create("geo", **TINY))
    assert (plain.max_latency_steps, plain.nominal_share) == (5, 0.0)
    cls = registry.info("geo").cls
    monkeypatch.setattr(cls, "robust_defaults", {"robust_latency_steps": 2, "robust_nominal_share": 0.25,
                                                 "heading_weight": 16.0}, raising=False)
    own = robust_config(TuneOptions.create("geo", **TINY))
    assert (own.max_latency_steps, own.nominal_share) == (2, 0.25)
    assert loss_config(TuneOptions.create("geo", **TINY)).heading_weight == 16.0
    assert loss_config(TuneOptions.create("geo", heading_weight=1.0, **TINY)).heading_weight == 1.0
    assert loss_config(TuneOptions.create("geo", robust=False, **TINY)).heading_weight == 0.0
    given = robust_config(TuneOptions.create("geo", robust_latency_steps=4, robust_nominal_share=0.0, **TINY))
    assert (given.max_latency_steps, given.nominal_share) == (4, 0.0)
    monkeypatch.setattr(cls, "robust_defaults", {"robust_lr": 1.0})
    with pytest.raises(ValueError, match="robust_defaults for \\['robust_lr'\\]; allowed: robust_latency_steps"):
        robust_config(TuneOptions.create("geo", **TINY))


#: the robust objective each built-in controller's default run tunes with (latency N, nominal share S, heading
#: weight): geo and geo-a declare no robust_defaults (the objective's defaults), l1geo and indi-a their own,
#: chosen on the tuner's tune-validation stream (docs/tuning.md, "Other controllers")
BUILT_IN_OBJECTIVES = {"geo": (5, 0.0, ROBUST_HEADING_WEIGHT), "geo-a": (5, 0.0, ROBUST_HEADING_WEIGHT),
                       "l1geo": (2, 0.25, 32.0), "indi-a": (5, 0.1, ROBUST_HEADING_WEIGHT)}


@pytest.mark.parametrize("controller", sorted(BUILT_IN_OBJECTIVES))
def test_the_built_in_controllers_robust_defaults(controller):
    """The default command's objective per built-in controller: the documented robust_defaults, and none for
    geo and geo-a, whose runs must stay those of the objective's own defaults."""
    from diffquad.control import registry
    from diffquad.optim.robust import controller_defaults, robust_config

    opts = TuneOptions.create(controller, **TINY)
    rc = robust_config(opts)
    assert (rc.max_latency_steps, rc.nominal_share, loss_config(opts).heading_weight) == \
        BUILT_IN_OBJECTIVES[controller]
    if controller in ("geo", "geo-a"):
        assert controller_defaults(controller) == {}
        assert getattr(registry.info(controller).cls, "robust_defaults", None) is None


def test_goals_against_a_start_that_fails_every_trial():
    """A start with no successful trial under an experiment has no mean (summary None): a tuned set that
    flies it meets the RMSE and heading goals there; one that fails too meets none; the means compare
    otherwise."""
    from diffquad.optim.compare import goals

    def row(rmse, head, success):
        return {"pos_rmse_mean": rmse, "heading_err_mean_deg": head, "success_rate": success}

    rep = {"experiments": {"no": {"start": row(0.05, 0.3, 1.0), "tuned": row(0.02, 0.29, 1.0)},
                           "latency": {"start": row(None, None, 0.0), "tuned": row(0.012, 1.1, 1.0)},
                           "wind": {"start": row(0.10, 0.4, 1.0), "tuned": row(0.11, 0.4, 1.0)}},
           "delay_margin": {"margins": {"tuned": {"hover": 0.06}}}}
    g = goals(rep)
    assert g["latency_rmse_le_start"] and g["latency_heading_le_1.25x"] and g["latency_success_100"]
    assert g["no_rmse_2x_lower"] and g["no_heading_no_worse"] and not g["wind_rmse_le_start"]
    assert g["wind_heading_le_1.25x"] and not g["all"]
    rep["experiments"]["latency"]["tuned"] = row(None, None, 0.0)
    g = goals(rep)
    assert not (g["latency_rmse_le_start"] or g["latency_heading_le_1.25x"] or g["latency_success_100"])
