"""`train/tune_gains.py`: a tiny run writes gains.json (read back by `eval/run.py --gains`), gains.tune.json,
the loss PNG and TensorBoard events; bad input exits with status 2 and says what is allowed."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

from diffquad.optim import gains as tuning

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def tune():
    return _load("tune_gains", ROOT / "train" / "tune_gains.py")


@pytest.fixture(scope="module")
def evalrun():
    return _load("eval_run_for_tune", ROOT / "eval" / "run.py")


TINY = ["--iterations", "1", "--eval_every", "1", "--batch", "2", "--heldout_trials", "1", "--horizon", "0.5",
        "--heldout_duration", "0.5",
        "--trajectory", "circle", "--compare_trials", "1", "--no_progress", "--no_compile"]


def _exit(mod, argv, capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as e:
        mod.main(argv)
    return e.value.code, capsys.readouterr().err


def test_tiny_run_round_trips_through_eval_run(tune, evalrun, tmp_path, capsys):
    """One Adam step (lr 0.05 in log-gain units) from the `paper` gain set: Adam's first step is ±lr in every
    coordinate with a gradient (m̂/√v̂ = sign g), so each written gain is the start's × e^±0.05 when the step
    improved the held-out loss (it does here: 3.69e-5 → 3.38e-5 m²), else the start's; the charged budget is
    B·H·(1 + backward factor) = 2 · 0.5 s · (1 + f). `eval/run.py --gains` flies exactly the written gains:
    its record names them, and its RMSE differs from the same run with the start's gain set."""
    out = tmp_path / "g" / "gains.json"
    assert tune.main(["--controller", "geo", "--out", str(out), *TINY]) == 0
    capsys.readouterr()
    data = json.loads(out.read_text())
    assert list(data) == ["geo"] and set(data["geo"]) == {"kx", "kv", "kR", "kw"}
    rec = json.loads((tmp_path / "g" / "gains.tune.json").read_text())
    assert rec["best_gains"] == data["geo"] and rec["setting"]["resolved"]["controllers"] == ["geo"]
    paper = {"kx": [6.05327, 6.05327, 12.1065], "kv": [4.84262, 4.84262, 9.68523], "kR": [63.8298, 60.0, 40.5405],
             "kw": [6.38298, 6.0, 4.05405]}  # classical/gain_sets.py, the paper's code's absolute gains
    for k, v in paper.items():
        assert rec["start_gains"][k] == pytest.approx(v, rel=1e-5), k
    hist = rec["history"]
    assert [r["iteration"] for r in hist] == [0, 1]
    assert hist[1]["heldout_loss"] < hist[0]["heldout_loss"]
    for k, v in paper.items():
        ratios = [math.log(b / a) for a, b in zip(v, data["geo"][k])]
        assert all(abs(abs(r) - 0.05) < 1e-4 for r in ratios), (k, ratios)
    f = rec["budget"]["mean_backward_factor"]
    assert f > 0.2 and rec["budget"]["env_seconds_charged"] == pytest.approx(2 * 0.5 * (1 + f), rel=1e-9)
    assert (tmp_path / "g" / "gains.png").stat().st_size > 0
    assert any((tmp_path / "g" / "gains_tb").iterdir())
    back = tuning.parse_gains("geo", out).to_dict()
    assert all(back[k] == pytest.approx(v, rel=1e-6) for k, v in data["geo"].items())
    runs = {}
    for name, gains in (("tuned", str(out)), ("start", "paper")):
        res = tmp_path / name
        code = evalrun.main(["--controller", "geo", "--gains", gains, "--num_trials", "2", "--duration", "0.5",
                             "--trajectory", "circle", "--out", str(res), "--no_progress"])
        assert code == 0
        runs[name] = json.loads((res / "summary.json").read_text())
    used = runs["tuned"]["resolved"]["gains"]["geo"]
    for k, v in data["geo"].items():
        assert used[k] == pytest.approx(v, rel=1e-5), k
    rmse = {n: r["controllers"]["geo"]["pos_rmse_mean"] for n, r in runs.items()}
    assert rmse["tuned"] != pytest.approx(rmse["start"], rel=1e-4)
    capsys.readouterr()
    # never overwrites
    code, err = _exit(tune, ["--controller", "geo", "--out", str(out), *TINY], capsys)
    assert code == 2 and "exists" in err


def _gains_file(tmp_path: Path, content: str) -> str:
    p = tmp_path / "init.json"
    p.write_text(content)
    return str(p)


@pytest.mark.parametrize("content, message", [
    ('{"geo": {"kx": [1, 2, 3], "kq": 1}}', "unknown GeoGains gain(s) ['kq']"),
    ('{"geo": {"kx": [1, -2, 3]}}', "GeoGains.kx must be ≥ 0"),
    ('{"geo": {"kx": [1, 2, 3', "not valid JSON"),
    ('[1, 2]', "must be a JSON object"),
    ('{"l1geo": {}}', "not 'geo'"),
])
def test_bad_init_file_exits_2(tune, tmp_path, capsys, content, message):
    path = _gains_file(tmp_path, content)
    code, err = _exit(tune, ["--controller", "geo", "--init", path, "--out", str(tmp_path / "x.json"), *TINY],
                      capsys)
    assert code == 2 and message in err, err


@pytest.mark.parametrize("argv, message", [
    (["--controller", "pid"], "cannot be tuned; allowed: geo, geo-a, l1geo, indi-a, mpc, l1mpc"),
    (["--controller", "mpc"], "'mpc' cannot be differentiated: use --method cmaes or random"),
    (["--controller", "geo", "--init", "softest"], "neither a gain set (default, paper"),
    (["--controller", "geo", "--init", "missing.json"], "no such gains file"),
    (["--controller", "geo", "--tune", "kx", "kq"], "cannot tune ['kq'] of 'geo'"),
    (["--controller", "geo", "--init_scale", "-1"], "init_scale must be a finite number > 0"),
    (["--controller", "geo", "--batch", "0"], "batch must be an integer ≥ 1"),
    (["--controller", "geo", "--grad_decay", "2"], "gradient decay must be in (0, 1]"),
    (["--controller", "geo", "--method", "sgd"], "invalid choice: 'sgd'"),
    (["--controller", "geo", "--threads", "0"], "argument --threads: invalid integer ≥ 1 value: '0'"),
])
def test_bad_arguments_exit_2(tune, capsys, argv, message):
    code, err = _exit(tune, argv, capsys)
    assert code == 2 and message in err, err


@pytest.mark.parametrize("env, argv, want", [
    (None, [], [1]),  # torch is imported before main runs: OMP_NUM_THREADS set there would change nothing
    (None, ["--threads", "2"], [2]),
    ("2", [], []),  # the caller's OMP_NUM_THREADS, read by torch at its import, is kept
    ("2", ["--threads", "1"], [1]),
])
def test_thread_count_is_set_before_the_run(tune, monkeypatch, capsys, env, argv, want):
    if env is None:
        monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    else:
        monkeypatch.setenv("OMP_NUM_THREADS", env)
    calls = []
    monkeypatch.setattr(tune.torch, "set_num_threads", calls.append)
    code, err = _exit(tune, ["--controller", "pid", *argv], capsys)  # refused after the threads are set
    assert code == 2 and "cannot be tuned" in err and calls == want, (calls, err)
