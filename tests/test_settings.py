"""Named settings and built-in gain sets resolve to their documented values."""

import dataclasses

import pytest
import torch

from diffquad.control.registry import controller_class, gain_set_names, info
from diffquad.core.vehicles import PRESETS
from diffquad.evaluation.resolve import ResolveError, resolve
from diffquad.evaluation.settings import DEFAULT_SETTING, SETTINGS, Setting, get_setting

CLASSICAL = ("geo", "geo-a", "l1geo", "indi-a", "mpc", "l1mpc")

# docs/eval.md, "Settings": every value of both settings
DOCUMENTED = {
    "paper": dict(vehicle="aqb_quad", reference_vehicle="aqb_quad", gains="paper", motor_noise=50.0,
                  motor_noise_clip=True, trajectory="primitive", initial_rotors="zero", seed=42,
                  when2fail_fresh_draws=True, when2fail_stop="at_or_below", fail_threshold=0.0, max_intensity=10.0,
                  intensity_step=1.0, e_th=1.0, hover_offset=0.0, circle_ramp_s=0.0,
                  delay_margin_motor_noise=True, options="paper",
                  scenario_options={"wind": {"variant": "aqb"}, "force": {"variant": "octant"},
                                    "torque": {"variant": "octant"}, "rotoreff": {"max_delta": 0.6},
                                    "payload": {"max_ratio": 2.0}},
                  when2fail_options={"uncertainty": {"mode": "scaled"}}),
    "clean": dict(vehicle="large_quad", reference_vehicle="large_quad", gains="default", motor_noise=0.0,
                  motor_noise_clip=False, trajectory="random", initial_rotors="hover", seed=42,
                  when2fail_fresh_draws=False, when2fail_stop="below", fail_threshold=0.1, max_intensity=None,
                  intensity_step=None, e_th=0.5, hover_offset=0.2, circle_ramp_s=1.5,
                  delay_margin_motor_noise=False, options="default", scenario_options={},
                  when2fail_options={}),
}


# docs/eval.md, "Settings": the controller options of the `paper` option set (declared by each class)
PAPER_OPTIONS = {"geo": {"heading": "projection", "feedback_derivatives": True},
                 "geo-a": {"force_along_thrust": True, "heading": "projection", "feedback_derivatives": True},
                 "l1geo": {"measured_input": False, "heading": "projection", "feedback_derivatives": True},
                 "indi-a": {"outer_loop": "se3", "filtered": "rotor_speeds", "heading": "projection"},
                 "mpc": {"solve_rate_hz": 20.0}, "l1mpc": {"solve_rate_hz": 20.0, "measured_input": False}}


@pytest.mark.parametrize("name", sorted(DOCUMENTED))
def test_setting_resolves_to_documented_values(name):
    d = get_setting(name).as_dict()
    for k, v in DOCUMENTED[name].items():
        assert d[k] == v, k
    assert d["vehicle"] in PRESETS and d["reference_vehicle"] in PRESETS and d["gains"] in gain_set_names()
    r = resolve(name, CLASSICAL)
    expected = PAPER_OPTIONS if name == "paper" else {n: {} for n in CLASSICAL}
    assert {n: dict(o) for n, o in r.controller_options.items()} == expected


def test_default_setting_and_lookup():
    assert DEFAULT_SETTING == "paper" and get_setting() is SETTINGS["paper"]
    assert get_setting(SETTINGS["clean"]) is SETTINGS["clean"]
    with pytest.raises(ValueError, match="allowed: paper, clean"):
        get_setting("bogus")


def test_explicit_values_override_the_setting():
    r = resolve("paper", vehicle="large_quad", motor_noise=0.0, trajectory=None)
    assert r.vehicle == "large_quad" and r.motor_noise == 0.0 and r.trajectory == "primitive"
    assert r.reference_vehicle == "large_quad" and r.seed == 42
    with pytest.raises(ResolveError, match="unknown override"):
        resolve("paper", bogus=1)
    with pytest.raises(ResolveError, match="unknown vehicle 'zeppelin'; allowed: "):
        resolve("paper", vehicle="zeppelin")
    with pytest.raises(ResolveError, match="allowed: paper, clean"):
        resolve("bogus")
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.seed = 3
    with pytest.raises(TypeError):
        r.scenario_options["variant"] = "x"


def test_setting_is_frozen_and_validated():
    s = get_setting("paper")
    with pytest.raises(Exception):
        s.vehicle = "x"
    with pytest.raises(TypeError):
        s.scenario_options["wind"]["variant"] = "uniform"
    with pytest.raises(TypeError):
        info("l1geo").option_sets["paper"]["measured_input"] = True
    with pytest.raises(ValueError, match="when2fail_stop must be one of"):
        Setting(**{**s.as_dict(), "when2fail_stop": "bogus"})
    assert s.scenario_options_for("uncertainty") == {}
    assert s.scenario_options_for("uncertainty", when2fail=True) == {"mode": "scaled"}


def test_gain_sets_load_for_every_controller():
    assert gain_set_names() == ["default", "paper"]
    for ctrl in CLASSICAL:
        i = info(ctrl)
        assert list(i.gain_sets) == ["default", "paper"] and i.gains_class is controller_class(ctrl).gains_class
        for set_name in i.gain_sets:
            g = i.gains_class.from_json(i.gain_set(set_name))
            if set_name == "default":
                for k, v in i.gains_class().items():
                    torch.testing.assert_close(getattr(g, k), v)
        assert i.gain_set("paper") and i.gain_set("paper") is not i.gain_sets["paper"]  # a copy
    with pytest.raises(ResolveError, match="allowed sets: default, paper"):
        resolve("paper", ["geo"], gains="bogus")


def test_paper_gains_are_the_original_absolute_gains():
    """kx·m, kv·m, kR·J_ii, kw·J_ii of the `paper` geo set are the original's (5,5,10), (4,4,8), 0.3, 0.03."""
    p = PRESETS["aqb_quad"]
    g = info("geo").gain_set("paper")
    m, J = p["mass"], p["inertia"]
    assert [round(k * m, 4) for k in g["kx"]] == [5.0, 5.0, 10.0]
    assert [round(k * m, 4) for k in g["kv"]] == [4.0, 4.0, 8.0]
    assert [round(k * j, 5) for k, j in zip(g["kR"], J)] == [0.3] * 3
    assert [round(k * j, 6) for k, j in zip(g["kw"], J)] == [0.03] * 3
    ga = info("geo-a").gain_set("paper")
    assert round(ga["gamma_x"][0] * m, 4) == 1.0 and round(ga["c_x"], 3) == 2.46 and round(ga["c_R"], 2) == 6.33


def test_one_record_and_one_default_per_value():
    import json

    from diffquad.envs.randomization import DisturbanceMix
    from diffquad.evaluation.resolve import Overrides, RunConfig
    from diffquad.optim.tune import TuneOptions

    assert resolve("paper", run_mode="delay_margin").motor_noise == 50.0  # paper flies the delay margin noisy
    assert resolve("clean", run_mode="delay_margin", motor_noise=None).motor_noise == 0.0
    assert resolve("paper", overrides=Overrides(seed=3, vehicle="large_quad"), seed=4).seed == 4  # kw wins
    assert resolve(overrides=Overrides(vehicle="large_quad")).setting is SETTINGS[DEFAULT_SETTING]
    with pytest.raises(ResolveError, match="unknown run mode 'bogus'"):
        resolve("paper", run_mode="bogus")
    # one default setting for the Python API and the CLIs: a record built from keywords alone is resolve()'s
    assert RunConfig.build() == resolve() and RunConfig.build().setting.name == DEFAULT_SETTING == "paper"
    with pytest.raises(TypeError):
        RunConfig()  # no second set of defaults: every record comes from resolve
    r = resolve("paper", ["geo"], experiment="wind")
    cfg = RunConfig.build(r, num_trials=3, duration=0.5, mean_speed=(0.0, 2.0))
    assert (cfg.vehicle, cfg.seed, cfg.motor_noise, cfg.initial_rotors, cfg.num_trials) == ("aqb_quad", 42, 50.0,
                                                                                           "zero", 3)
    assert dict(cfg.scenario_options) == {"variant": "aqb", "mean_speed": (0.0, 2.0)}
    assert resolve("paper", experiment="wind", scenario_options={"variant": "uniform"}).scenario_options == \
        {"variant": "uniform"}  # explicit options win over the setting's variants
    with pytest.raises(ResolveError, match="num_trials must be a positive integer"):
        r.replace(num_trials=0)  # every new record is validated again
    rec = json.loads(json.dumps(cfg.record()))
    assert rec["setting"] == "paper" and rec["setting_values"]["motor_noise"] == 50.0
    assert rec["resolved"]["num_trials"] == 3 and rec["resolved"]["device"] == "cpu"
    assert set(rec["resolved"]) == {f.name for f in dataclasses.fields(RunConfig)} - {"setting"}
    # tuning holds the same record, plus its own knobs only
    opts = TuneOptions.create("geo", setting="clean", experiment="wind", heldout_trials=8, batch=4)
    assert opts.run == resolve("clean", ["geo"], experiment="wind", seed=0, num_trials=8)
    assert (opts.controller, opts.heldout_trials, opts.batch) == ("geo", 8, 4) and "run" not in opts.knobs()
    with pytest.raises(ValueError, match="heldout_trials must be a positive integer"):
        TuneOptions.create("geo", heldout_trials=0)
    # the paper's motor noise is one number, shared by the setting and the training-time randomisation
    assert DisturbanceMix().motor_noise_std == SETTINGS["paper"].motor_noise
