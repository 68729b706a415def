"""`train/tune_pareto.py`: a tiny sweep tunes one point per robustness weight, measures every point and the
reference gain sets on the report seed (the same numbers as `compare_gains` of the written gains), writes
pareto.json / pareto.png; the non-dominated set is right; bad points exit 2."""

from __future__ import annotations

import json

import pytest
from cli_scripts import load_script

from diffquad.control import registry
from diffquad.optim import gains as tuning
from diffquad.optim.compare import compare_gains, report_seed

TINY = ["--iterations", "1", "--eval_every", "1", "--batch", "2", "--heldout_trials", "1", "--horizon", "0.3",
        "--heldout_duration", "0.5", "--trajectory", "circle", "--report_trials", "2", "--no_progress",
        "--no_compile"]


@pytest.fixture(scope="module")
def pareto():
    return load_script("tune_pareto", "train/tune_pareto.py")


def test_tiny_sweep_measures_every_point(pareto, tmp_path, capsys):
    out = tmp_path / "p"
    assert pareto.main(["--controller", "geo", "--points", "off", "2", "--out", str(out), *TINY]) == 0
    printed = capsys.readouterr().out
    rec = json.loads((out / "pareto.json").read_text())
    assert (out / "pareto.png").stat().st_size > 0 and "non-dominated" in printed
    assert [p["label"] for p in rec["points"]] == ["off", "N=2"] and list(rec["references"]) == ["start", "paper",
                                                                                                   "default"]
    assert rec["report_seed"] == report_seed(0) and rec["points"][0]["robust"] is False
    tuned = json.loads((out / "N=2" / "gains.tune.json").read_text())
    assert tuned["objective"]["max_latency_steps"] == 2 and tuned["comparison"] is None
    assert json.loads((out / "N=2" / "gains.json").read_text())["geo"] == rec["points"][1]["gains"]
    # the numbers are those of the evaluation at the report seed (2 of the sets, flown on their own)
    info = registry.info("geo")
    sets = {"N=2": rec["points"][1]["gains"], "default": info.gain_set("default")}
    want = compare_gains(info, sets, trajectory="circle", num_trials=2, seed=report_seed(0), duration=0.5,
                         experiments=("no",))
    for label, got in (("N=2", rec["points"][1]), ("default", rec["references"]["default"])):
        assert got["rmse"] == pytest.approx(want["experiments"]["no"][label]["pos_rmse_mean"], rel=1e-4)
        assert got["delay_margin"] == want["delay_margin"]["margins"][label]
        assert got["delay_margin_min"] == min(got["delay_margin"].values())
    assert set(rec["pareto"]) <= {"off", "N=2", "start", "paper", "default"} and rec["pareto"]
    assert set(tuning.tuned_names("geo")) <= set(rec["points"][0]["gains"])


def test_pareto_labels_keep_the_non_dominated(pareto):
    pts = {"a": {"rmse": 0.02, "delay_margin_min": 0.03}, "b": {"rmse": 0.03, "delay_margin_min": 0.06},
           "c": {"rmse": 0.04, "delay_margin_min": 0.05}, "d": {"rmse": 0.02, "delay_margin_min": 0.03},
           "e": {"rmse": None, "delay_margin_min": 0.0}}
    assert pareto.pareto_labels(pts) == ["a", "d", "b"]  # c is dominated by b; equal points both kept


@pytest.mark.parametrize("argv, message", [
    (["--points", "maybe"], "robustness point 'maybe' is neither 'off' nor an integer N ≥ 0"),
    (["--points", "-1"], "robustness point '-1'"),
    (["--points", "2", "2"], "names a weight twice"),
    (["--controller", "nope"], "cannot be tuned"),
])
def test_bad_points_exit_2(pareto, tmp_path, capsys, argv, message):
    base = ["--controller", "geo", "--out", str(tmp_path / "bad"), *TINY]
    with pytest.raises(SystemExit) as e:
        pareto.main([*base, *argv])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_pareto_labels_weigh_lost_trials(pareto):
    # the RMSE is over successful trials: a point that loses trials does not dominate one that loses none
    pts = {"lossy": {"rmse": 0.01, "delay_margin_min": 0.05, "success_rate": 0.5},
           "safe": {"rmse": 0.02, "delay_margin_min": 0.04, "success_rate": 1.0},
           "worse": {"rmse": 0.03, "delay_margin_min": 0.04, "success_rate": 1.0}}
    assert pareto.pareto_labels(pts) == ["safe", "lossy"]


def test_an_existing_point_file_is_refused_before_any_tuning(pareto, tmp_path, capsys):
    out = tmp_path / "p"
    (out / "N=2").mkdir(parents=True)
    (out / "N=2" / "gains.json").write_text("{}")
    with pytest.raises(SystemExit) as e:
        pareto.main(["--controller", "geo", "--points", "off", "2", "--out", str(out), *TINY])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "N=2" in err and "never overwrites a gains file" in err
    assert not (out / "off").exists()  # the first point was not tuned only to fail at the second


def test_plot_leaves_out_a_set_without_a_successful_trial(pareto, tmp_path):
    def point(label, rmse, margin, success=1.0):
        return {"label": label, "rmse": rmse, "delay_margin_min": margin, "success_rate": success}
    refs = {"start": point("start", 0.05, 0.07), "paper": point("paper", 0.05, 0.07),
            "default": point("default", None, 0.0, 0.0)}
    pts = [point("off", 0.02, 0.02, 0.97), point("N=2", 0.03, 0.04)]
    record = {"controller": "geo", "setting": "paper", "report_seed": 1, "report_trials": 2, "points": pts,
              "references": refs, "pareto": pareto.pareto_labels({**{p["label"]: p for p in pts}, **refs})}
    assert "default" not in record["pareto"]
    pareto.plot(record, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 0


def test_an_interrupt_names_the_points_already_tuned(pareto, tmp_path, capsys, monkeypatch):
    from diffquad.evaluation import run_guard

    calls = []

    def fake_run(opts):  # the first point finishes, the second is interrupted after keeping its best gains
        calls.append(opts.out)
        if len(calls) == 2:
            raise run_guard.Interrupted(f"kept the best gains of 3 iterations in {opts.out}")
        return {"best_gains": {}, "paths": {"gains": opts.out}, "heldout": {}, "budget": {}}

    monkeypatch.setattr(pareto, "run", fake_run)
    out = tmp_path / "p"
    assert pareto.main(["--controller", "geo", "--points", "off", "2", "--out", str(out), *TINY]) == 130
    err = capsys.readouterr().err
    assert len(calls) == 2 and f"the tuned points off are under {out}" in err
    assert "kept the best gains of 3 iterations" in err and "no pareto.json written" in err
    assert not (out / "pareto.json").exists()
