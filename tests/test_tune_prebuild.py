"""The tuner's after-search flights through the cached artifact (`diffquad.optim.prebuild`): a second process
flying the start gains in every slot builds the artifact the real flight (other gains) then only loads, and
that flight's numbers are the eager comparison's to float32 round-off."""

from __future__ import annotations

import dataclasses
import os

import pytest

from diffquad.control import registry
from diffquad.optim.compare import compare_gains
from diffquad.optim.prebuild import Prebuild, after_search_compile

KW = {"setting": "paper", "trajectory": "circle", "num_trials": 1, "seed": 11, "duration": 0.5, "max_delay": 0.03,
      "experiments": ("no", "force")}


def _artifacts(root) -> set[str]:
    return {p.name for p in (root / "aoti").glob("*.pt2")}


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("DIFFQUAD_TEST_AOTI") != "1", reason="set DIFFQUAD_TEST_AOTI=1 (minutes)")
def test_a_prebuilt_artifact_serves_the_real_flight_with_the_eager_numbers(tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFQUAD_CACHE", str(tmp_path))
    start = registry.info("geo").gain_set("paper")
    soft = {k: [0.7 * x for x in v] if isinstance(v, list) else v for k, v in start.items()}
    pre = Prebuild([dict(KW, controller="geo", gain_sets={"start": start, "tuned": start})])
    done = pre.wait()
    assert done["ok"] and done["built_s"] > 0
    built = _artifacts(tmp_path)
    assert len(built) == 1  # one flight: the experiments and the delay margin side by side
    got = compare_gains("geo", {"start": start, "tuned": soft}, compile=after_search_compile(True), **KW)
    assert _artifacts(tmp_path) == built  # loaded, not built again: the gains are inputs
    want = compare_gains("geo", {"start": start, "tuned": soft}, **KW)
    assert got["delay_margin"]["margins"] == want["delay_margin"]["margins"]
    for exp in KW["experiments"]:
        for label in ("start", "tuned"):
            g, w = got["experiments"][exp][label], want["experiments"][exp][label]
            for key in ("pos_rmse_mean", "heading_err_mean_deg", "success_rate"):
                assert g[key] == pytest.approx(w[key], rel=1e-5, abs=1e-7), (exp, label, key)
    # the soft gains fly differently: a comparison that ignored them would show equal columns
    assert got["experiments"]["no"]["tuned"]["pos_rmse_mean"] != got["experiments"]["no"]["start"]["pos_rmse_mean"]
    assert after_search_compile(False) is False


def test_a_failing_prebuild_reports_it_and_stop_ends_a_running_one(tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFQUAD_CACHE", str(tmp_path))
    bad = Prebuild([dict(KW, controller="no-such-controller", gain_sets={"start": {}})])
    assert bad.wait()["ok"] is False
    start = registry.info("geo").gain_set("paper")
    slow = Prebuild([dict(KW, controller="geo", gain_sets={"start": start, "tuned": start})])
    slow.stop()
    assert not slow.proc.is_alive()


def test_the_prebuilt_flight_is_the_comparison_s(monkeypatch):
    """The job flies what `compare_tuning` flies, argument for argument but the gains in its two slots: the
    artifact it builds has the real flight's key. No comparison, no job."""
    import diffquad.optim.compare as compare_mod
    from diffquad.evaluation.settings import get_setting
    from diffquad.optim.prebuild import jobs_of
    from diffquad.optim.tune import TuneOptions

    calls = []

    def fake(controller, gain_sets, **kw):
        calls.append(dict(kw, controller=getattr(controller, "name", controller), slots=list(gain_sets)))
        return {}

    monkeypatch.setattr(compare_mod, "compare_gains", fake)
    monkeypatch.setattr(compare_mod, "goals", lambda rep: {})
    opts = TuneOptions.create("geo", setting="clean", experiment="wind", trajectory="circle", seed=3,
                              heldout_duration=2.0, compare_trials=7)
    info = registry.info("geo")
    start = info.gain_set("paper")
    compare_mod.compare_tuning(opts, info, start, start)
    (call,), (job,) = calls, jobs_of(opts, info, start)
    assert call.pop("compile") == "aoti"
    assert isinstance(job["setting"], str)  # a built-in setting travels by name (a Setting does not pickle)
    job = dict(job, setting=get_setting(job["setting"]), slots=list(job.pop("gain_sets")))
    call["setting"] = get_setting(call["setting"])
    assert call == job
    assert jobs_of(dataclasses.replace(opts, compare_trials=0), info, start) == []
