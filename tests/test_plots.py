"""Plots are produced headless (Agg canvas, no pyplot) and non-empty for every --vis experiment, when2fail and
delay margin."""

from __future__ import annotations

import pytest
from test_harness import PD  # pytest puts tests/ on sys.path

from diffquad.evaluation import harness, plots
from diffquad.scenarios import SCENARIOS

PNG = b"\x89PNG\r\n\x1a\n"


def _is_png(path) -> bool:
    data = path.read_bytes()
    return data[:8] == PNG and len(data) > 10_000


@pytest.mark.parametrize("experiment", SCENARIOS)
def test_rollout_plot_for_every_experiment(experiment, tmp_path):
    ctrls = {"pd": PD, "pd-soft": lambda: PD(kp=3.0, kd=3.0)}
    res = harness.evaluate(ctrls, setting="clean", experiment=experiment, trajectory="circle", num_trials=2, seed=0, duration=0.8,
                           **({"switch": {"window": (0.1, 0.6), "count": (1, 2), "min_gap": 0.2}}
                              if experiment in ("force", "torque", "payload") else {}))
    paths = plots.plot_rollout(res, tmp_path)
    assert [p.name for p in paths] == [f"rollout_{experiment}.png"]
    assert all(_is_png(p) for p in paths)
    assert not list(tmp_path.glob(".*.tmp"))  # atomic write left no temp file


def test_rollout_plot_needs_recordings(tmp_path):
    res = harness.evaluate({"pd": PD}, setting="clean", experiment="no", trajectory="hover", num_trials=1, duration=0.1, keep_recordings=False)
    with pytest.raises(ValueError, match="recordings"):
        plots.plot_rollout(res, tmp_path)


def test_when2fail_plot(tmp_path):
    pts = lambda s: [{"intensity": x, "success_rate": r, "pos_rmse_mean": None if r == 0 else 0.1 * (1 + x),
                      "pos_rmse_std": None if r == 0 else 0.01, "heading_err_mean_deg": None if r == 0 else 1.0 + x,
                      "heading_err_std_deg": None if r == 0 else 0.1} for x, r in s]
    res = harness.When2FailResult(experiment="wind", trajectory="random", num_trials=10, seed=0, fail_threshold=0.1,
                                  intensities=[0.0, 1.0, 2.0],
                                  curves={"a": pts([(0.0, 1.0), (1.0, 0.9), (2.0, 0.0)]), "b": pts([(0.0, 1.0), (1.0, 1.0), (2.0, 0.8)])},
                                  runs=[])
    paths = plots.plot_when2fail(res, tmp_path)
    assert [p.name for p in paths] == ["when2fail_wind.png"] and _is_png(paths[0])


def test_delay_margin_plots(tmp_path):
    res = harness.delay_margin({"pd": PD, "pd/soft": lambda: PD(kp=3.0, kd=3.0)}, setting="clean", max_delay=0.3, duration=1.0,
                               trajectories=("hover", "circle"))
    paths = plots.plot_delay_margin(res, tmp_path)
    assert [p.name for p in paths] == ["delay_margin.png", "delay_traces_pd.png", "delay_traces_pd_soft.png"]
    assert all(_is_png(p) for p in paths)
    cases = plots._delay_cases(res, "pd", "hover")
    assert cases[0][0] == 0 and len(cases) >= 2
