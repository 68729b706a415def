"""Checkpoint selection of a tuning run (`diffquad.optim.select`, docs/tuning.md "Which checkpoint is written").

* the admissibility conditions (success, heading, every trajectory's delay margin against min(start's, goal))
  and the choice (admissible and lowest loss; else fewest failed conditions);
* the selection seed is its own stream, never the report seed nor a setting's evaluation seed;
* a tiny tuning run with selection on writes the chosen checkpoint's gains and records every candidate's
  measurement; with selection off it writes the lowest-loss checkpoint, as before.
"""

from __future__ import annotations

import json
import math

import pytest

from diffquad.evaluation.settings import SETTINGS
from diffquad.optim.compare import report_seed
from diffquad.optim.select import SelectConfig, checks, choose, selection_seed
from diffquad.optim.streams import stream_seed
from diffquad.optim.tune import TuneOptions, run

TINY = {"batch": 2, "horizon": 0.5, "heldout_trials": 2, "heldout_duration": 0.5, "trajectory": "circle",
        "compile": False, "iterations": 2, "eval_every": 1, "compare_trials": 0, "progress": False,
        "tensorboard": False}


def _report(heading: dict, margins: dict, success: dict | None = None) -> dict:
    success = success or {k: 1.0 for k in heading}
    per = {k: {"pos_rmse_mean": 0.01, "heading_err_mean_deg": h, "success_rate": success[k]}
           for k, h in heading.items()}
    return {"experiments": {"no": per}, "delay_margin": {"margins": margins}}


def test_checks_hold_the_start_or_the_goal():
    cfg = SelectConfig()
    start_m = {"hover": 0.07, "circle": 0.03}
    rep = _report({"start": 0.30, "a": 0.29, "b": 0.31, "c": 0.30},
                  {"start": start_m, "a": {"hover": 0.05, "circle": 0.03},  # 0.05 ≥ min(0.07, goal 0.05)
                   "b": {"hover": 0.07, "circle": 0.03}, "c": {"hover": 0.07, "circle": 0.02}})
    assert checks(rep, "a", cfg) == {"success": True, "heading": True, "margin": True}
    assert checks(rep, "b", cfg) == {"success": True, "heading": False, "margin": True}
    assert checks(rep, "c", cfg) == {"success": True, "heading": True, "margin": False}  # below the start's 0.03
    assert checks(rep, "start", cfg) == {"success": True, "heading": True, "margin": True}
    lost = _report({"start": 0.3, "a": 0.2}, {"start": start_m, "a": start_m}, {"start": 1.0, "a": 0.99})
    assert not checks(lost, "a", cfg)["success"]
    assert not checks(_report({"start": 0.3, "a": math.nan}, {"start": start_m, "a": start_m}), "a", cfg)["heading"]


def test_choose_prefers_admissible_then_fewest_failures_then_loss():
    ok, head, both = ({"heading": True, "margin": True}, {"heading": False, "margin": True},
                      {"heading": False, "margin": False})
    assert choose([1.0, 2.0, 3.0], [head, ok, ok]) == (1, True)  # the loss-best is not admissible
    assert choose([1.0, 2.0], [ok, ok]) == (0, True)
    assert choose([3.0, 2.0, 1.0], [head, head, both]) == (1, False)  # none: fewest failures, then loss
    assert choose([math.nan, 5.0], [ok, ok]) == (1, True)


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_select_config_refuses_bad_trials(bad):
    with pytest.raises(ValueError, match="select_trials must be an integer ≥ 1"):
        SelectConfig(trials=bad)


def test_selection_seed_is_its_own_stream():
    seeds = {selection_seed(s) for s in range(200)}
    assert len(seeds) == 200
    assert seeds.isdisjoint(s.seed for s in SETTINGS.values())
    assert seeds.isdisjoint(report_seed(s) for s in range(200))
    assert seeds.isdisjoint(stream_seed(s, "heldout") for s in range(200))


def test_tiny_run_writes_the_chosen_checkpoint(tmp_path):
    on = run(TuneOptions.create("geo", out=str(tmp_path / "on" / "gains.json"), select_trials=2, **TINY))
    sel = on["selection"]
    assert sel is not None and sel["seed"] == selection_seed(0) and sel["trials"] == 2
    assert sel["iterations"] == [c["iteration"] for c in on["checkpoints"] if c["iteration"] > 0]
    assert len(sel["candidates"]) == 2 and set(sel["start"]["margins"]) == set(sel["candidates"][sel["index"]]["margins"])
    lowest = min(range(2), key=lambda i: sel["candidates"][i]["loss"])
    assert "checks" in sel["candidates"][lowest]  # flown first; the other only where it is not admissible
    assert ("checks" in sel["candidates"][1 - lowest]) == (not all(sel["candidates"][lowest]["checks"].values()))
    chosen = next(c for c in on["checkpoints"] if c["iteration"] == sel["iteration"])
    written = json.loads((tmp_path / "on" / "gains.json").read_text())["geo"]
    for k, v in chosen["gains"].items():
        assert written[k] == pytest.approx(v, rel=1e-6)
    assert on["heldout"]["best"]["loss"] == pytest.approx(chosen["heldout_loss"])
    off = run(TuneOptions.create("geo", out=str(tmp_path / "off" / "gains.json"), select=False, **TINY))
    assert off["selection"] is None
    flown = [c for c in off["checkpoints"] if c["flown"]]
    best = min(flown, key=lambda c: (-c["level"], c["heldout_loss"]))
    assert off["heldout"]["best"]["loss"] == pytest.approx(best["heldout_loss"])
