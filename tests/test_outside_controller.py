"""A controller from outside the repository: the package `toyctl` (tests/toy_controller/) with one entry point,
declared by a `.dist-info` on sys.path as `pip install` would write it. With no edit to the repository it is
registered, evaluated by `eval/run.py` (its gain and option sets resolved by the setting), part of
`--controller all`, and tuned by `train/tune_gains.py` (its declared tuned gains)."""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import pytest
from cli_scripts import ROOT, load_script

from diffquad.control import registry


@pytest.fixture
def toy_installed(tmp_path, monkeypatch):
    dist = tmp_path / "site" / "toyctl-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: toyctl\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[diffquad.controllers]\ntoy = toyctl:ToyController\n")
    monkeypatch.syspath_prepend(str(ROOT / "tests" / "toy_controller"))
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    importlib.invalidate_caches()
    assert registry.registered()["toy"] == "toyctl:ToyController"
    return tmp_path


def test_the_registry_reads_what_the_class_declares(toy_installed):
    i = registry.info("toy")
    assert i.gains_class.__name__ == "ToyGains" and i.tuned_gains == ("kp", "kd") and i.differentiable
    assert list(i.gain_sets) == ["default", "paper", "stiff"] and i.options("paper") == {"max_tilt": 0.5}
    assert i.options("default") == {} and not i.accepts_workers and not i.accepts_checkpoint
    assert "toy" in registry.tunable_controllers() and registry.gain_set_names(["toy"])[-1] == "stiff"


def test_eval_run_flies_it_in_a_setting_and_in_all(toy_installed, capsys):
    cli = load_script("eval_run_toy", "eval/run.py")
    assert cli.resolve_controllers(cli.build_parser(), ["all"])[-1] == "toy"  # registry_order 900
    out = toy_installed / "eval"
    assert cli.main(["--controller", "geo", "toy", "--num_trials", "2", "--duration", "0.5", "--trajectory",
                     "hover", "--gains", "stiff", "--out", str(out), "--no_progress"]) == 0
    d = json.loads((out / "summary.json").read_text())
    r = d["resolved"]
    assert r["controller_options"] == {"geo": {"heading": "projection", "feedback_derivatives": True},
                                       "toy": {"max_tilt": 0.5}}  # the `paper` option sets
    # the record holds every gain flown: the "stiff" set's kp over the toy's defaults; geo lacks "stiff" and
    # flies its gains class's defaults
    assert r["gains"]["toy"] == {"kp": [12.0, 12.0, 14.0], "kd": [4.0, 4.0, 5.0], "katt": 120.0, "krate": 16.0}
    from classical.geo import GeoGains

    assert r["gains"]["geo"] == GeoGains().to_dict()  # exact in float32: 16, 7, 200, 80, 20, 12
    s = d["controllers"]["toy"]
    assert s["success_rate"] == 1.0 and 0 < s["pos_rmse_mean"] < 0.2
    capsys.readouterr()


def test_tune_gains_tunes_it(toy_installed, capsys):
    tune = load_script("tune_gains_toy", "train/tune_gains.py")
    out = toy_installed / "tuned" / "gains.json"
    assert tune.main(["--controller", "toy", "--out", str(out), "--iterations", "1", "--eval_every", "1",
                      "--batch", "2", "--heldout_trials", "1", "--horizon", "0.5", "--heldout_duration", "0.5",
                      "--trajectory", "circle", "--compare_trials", "1", "--no_progress", "--no_tensorboard",
                      "--no_compile"]) == 0
    rec = json.loads((out.parent / "gains.tune.json").read_text())
    assert [p["name"] for p in rec["space"]] == ["kp", "kd"] and rec["init_source"] == "gain set 'paper'"
    assert rec["start_gains"]["kp"] == [5.0, 5.0, 7.0] and rec["start_gains"]["katt"] == 120.0
    best = json.loads(out.read_text())["toy"]
    assert set(best) == {"kp", "kd", "katt", "krate"} and best["katt"] == 120.0
    assert rec["best_gains"] == best and rec["setting"]["resolved"]["controller_options"]["toy"] == {"max_tilt": 0.5}
    capsys.readouterr()


def test_it_is_gone_without_its_dist_info():
    assert "toy" not in registry.registered()
    assert not Path(ROOT / "pyproject.toml").read_text().count("toyctl")
