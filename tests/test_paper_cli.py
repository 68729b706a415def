"""`eval/run.py --setting`: the setting supplies every unset value, explicit flags win, bad names exit 2;
--serial equals the stacked batch (motor noise included); --save_trials; a regression band for geo in
`paper`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cli_scripts import exit_code, load_script


@pytest.fixture(scope="module")
def cli():
    return load_script("eval_run_paper", "eval/run.py")


_exit = exit_code


def _run(cli, tmp_path, name, *argv) -> dict:
    out = tmp_path / name
    assert cli.main([*argv, "--no_progress", "--out", str(out)]) == 0
    return json.loads((out / "summary.json").read_text())


@pytest.mark.parametrize("argv, msg", [
    (["--setting", "bogus"], "invalid choice: 'bogus' (choose from 'paper', 'clean')"),
    (["--gains", "bogus"], "no built-in gain set of that name; allowed sets: default, paper"),
])
def test_unknown_setting_or_gain_set_exits_2(cli, capsys, argv, msg):
    code, err = _exit(cli, ["--controller", "geo", *argv, "--no_progress"], capsys)
    assert code == 2 and msg in err and "Traceback" not in err


def test_setting_values_and_explicit_overrides(cli, tmp_path, capsys):
    short = ["--controller", "geo", "--num_trials", "2", "--duration", "0.3"]
    d = _run(cli, tmp_path, "paper", "--controller", "geo", "--num_trials", "2", "--duration", "2")
    r = d["resolved"]
    assert d["setting"] == "paper" and d["seed"] == 42 and d["vehicle"] == "aqb_quad"
    assert (r["vehicle"], r["reference_vehicle"], r["trajectory"], r["motor_noise"], r["gains_source"]) == \
        ("aqb_quad", "aqb_quad", "primitive", 50.0, "paper")
    assert r["controller_options"]["geo"] == {"heading": "projection", "feedback_derivatives": True}
    assert d["setting_values"]["gains"] == "paper"
    d = _run(cli, tmp_path, "over", *short, "--vehicle", "large_quad", "--motor_noise", "0", "--trajectory", "hover",
             "--seed", "3", "--gains", "default")
    r = d["resolved"]
    assert (r["vehicle"], r["reference_vehicle"], r["trajectory"], r["motor_noise"], r["seed"], r["gains_source"]) == \
        ("large_quad", "large_quad", "hover", 0.0, 3, "default")
    from classical.geo import GeoGains  # the record holds every gain used: here the class defaults

    assert r["gains"]["geo"] == GeoGains().to_dict() and d["trajectory"] == "hover"
    d = _run(cli, tmp_path, "clean", "--setting", "clean", "--controller", "geo", "--num_trials", "1")
    assert (d["vehicle"], d["trajectory"], d["resolved"]["motor_noise"], d["seed"]) == ("large_quad", "random", 0.0, 42)
    capsys.readouterr()


def test_serial_equals_stacked_with_motor_noise_and_save_trials(cli, tmp_path, capsys):
    args = ["--controller", "geo", "l1geo", "--num_trials", "3", "--duration", "0.5"]
    stacked = _run(cli, tmp_path, "stacked", *args, "--save_trials")
    serial = _run(cli, tmp_path, "serial", *args, "--serial")
    assert serial["resolved"]["stack"] is False and stacked["resolved"]["motor_noise"] == 50.0
    for n in ("geo", "l1geo"):
        a, b = stacked["controllers"][n], serial["controllers"][n]
        assert abs(a["pos_rmse_mean"] - b["pos_rmse_mean"]) < 1e-6 and a["pos_rmse_mean"] > 0
    z = np.load(tmp_path / "stacked" / "trials.npz")
    assert z["geo/pos"].shape == (51, 3, 3) and z["l1geo/rotor"].shape == (51, 3, 4) and z["geo/diverged"].dtype == bool
    assert z["geo/omega"].shape == (51, 3, 3) and np.isfinite(z["geo/omega"]).all() and np.abs(z["geo/omega"]).max() > 0
    capsys.readouterr()


def test_geo_paper_regression_band(cli, tmp_path, capsys):
    """geo in `paper`, no disturbance, 10 primitives of seed 42 (measured 0.058 m / 0.33 deg when written;
    100 trials: docs/reproduction.md). The band is ±20 %: a change of the setting's physics, gains or
    controller options moves it out (e.g. no motor noise: 0.04 m; ZYX heading: 0.2 deg)."""
    d = _run(cli, tmp_path, "geo10", "--controller", "geo", "--num_trials", "10")
    s = d["controllers"]["geo"]
    assert s["success_rate"] == 1.0
    assert 0.046 < s["pos_rmse_mean"] < 0.070
    assert 0.26 < s["heading_err_mean_deg"] < 0.40
    capsys.readouterr()
