"""Claims of the docs, at the smallest size that separates right from wrong: `docs/reproduction.md`'s numbers
for this project (Table II's `paper` and `clean` columns, 20–25 trials per controller, and the ranking; every
row of the per-disturbance table; the delay margins of both settings), `aqb_quad` against the paper code's
vehicle file, the tuner lowering the RMSE of fresh trials (docs/tuning.md), and byte-identical result files
from one command in fresh processes on 1 or 2 threads (docs/eval.md)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest
from cli_scripts import ROOT, load_script


@pytest.fixture(scope="module")
def cli():
    return load_script("eval_run_reproduction", "eval/run.py")


def _run(cli, out, *argv) -> None:
    assert cli.main([*argv, "--no_progress", "--out", str(out)]) == 0


#: docs/reproduction.md, "No disturbance (Table II)", this project's `paper` column (100 trials, seed 42):
#: (RMSE mean m, RMSE std m, heading mean deg, heading std deg) over the trials; the stds from that run's
#: summary.json (`python eval/run.py --controller geo geo-a l1geo indi-a --num_trials 100`)
TABLE_II_PAPER = {
    "geo": (0.055, 0.0162, 0.319, 0.142),
    "geo-a": (0.052, 0.0162, 0.319, 0.122),
    "l1geo": (0.045, 0.0168, 0.216, 0.159),
    "indi-a": (0.028, 0.0079, 0.238, 0.163),
}


@pytest.mark.slow
def test_table_ii_paper_row_and_ranking(cli, tmp_path, capsys):
    """25 trials per controller (another draw than the 100 of the docs: the trials depend on the batch size)
    must land within 3 standard errors of the documented 100-trial mean, 3 σ₁₀₀ / √25 (RMSE ±0.005–0.010 m,
    heading ±0.07–0.10°); measured 0.059 / 0.056 / 0.048 / 0.029 m. Ranking of the docs, indi-a < l1geo < geo,
    checked on the paired trials (every controller flies the same trajectories): the mean per-trial difference
    must be negative by more than 3 of its standard errors (measured −0.019 ± 0.002 and −0.011 ± 0.001 m)."""
    n = 25
    _run(cli, tmp_path, "--controller", *TABLE_II_PAPER, "--experiment", "no", "--num_trials", str(n))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["setting"] == "paper" and summary["seed"] == 42 and summary["num_trials"] == n
    for name, (rmse, rmse_std, head, head_std) in TABLE_II_PAPER.items():
        s = summary["controllers"][name]
        assert s["success_rate"] == 1.0, name
        assert abs(s["pos_rmse_mean"] - rmse) < 3 * rmse_std / math.sqrt(n), (name, s["pos_rmse_mean"])
        assert abs(s["heading_err_mean_deg"] - head) < 3 * head_std / math.sqrt(n), (name, s["heading_err_mean_deg"])
    _assert_ranked(tmp_path, (("indi-a", "l1geo"), ("l1geo", "geo")))
    capsys.readouterr()


def _assert_ranked(folder, pairs) -> None:
    """For each (better, worse): on the paired trials of `folder`/trials.csv the mean per-trial RMSE
    difference better − worse is negative by more than 3 of its standard errors."""
    per: dict[str, list[float]] = {}
    lines = (folder / "trials.csv").read_text().splitlines()
    header = lines[0].split(",")
    ci, ri = header.index("controller"), header.index("pos_rmse")
    for line in lines[1:]:
        row = line.split(",")
        per.setdefault(row[ci], []).append(float(row[ri]))
    for better, worse in pairs:
        d = [a - b for a, b in zip(per[better], per[worse])]
        n = len(d)
        mean = sum(d) / n
        se = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1) / n)
        assert mean < -3 * se, (better, worse, mean, se)


#: the same column's MPC rows (`python eval/run.py --controller mpc l1mpc --num_trials 100 --workers 2`: 49 s)
TABLE_II_PAPER_MPC = {
    "mpc": (0.039, 0.0135, 0.751, 0.300),
    "l1mpc": (0.034, 0.0138, 0.244, 0.209),
}


#: flights shared between tests: stacked controllers fly the same trials as alone, to the last float (checked:
#: xadap's and the MPCs' summaries equal with and without the others in the stack), so the MPC rows and the
#: shipped xadap's `paper` line come from one 20-trial flight, the `clean` column and xadap's `clean` line from
#: another; the tests that read one flight share an xdist group (pyproject.toml: `--dist loadgroup`), so it is
#: flown once per run
SHARED = pytest.mark.xdist_group("reproduction_shared_flights")


def _shared_flight(cli, tmp_path_factory, setting: str, controllers) -> object:
    out = tmp_path_factory.mktemp(f"no_{setting}_20")
    _run(cli, out, "--setting", setting, "--controller", *controllers, "--experiment", "no", "--num_trials", "20")
    return out


@pytest.fixture(scope="module")
def paper_no_20(cli, tmp_path_factory):
    """mpc, l1mpc and xadap, `paper`, no disturbance, 20 trials: the run's folder."""
    return _shared_flight(cli, tmp_path_factory, "paper", (*TABLE_II_PAPER_MPC, "xadap"))


@pytest.fixture(scope="module")
def clean_no_20(cli, tmp_path_factory):
    """The `clean` column's controllers and xadap, no disturbance, 20 trials: the run's folder."""
    return _shared_flight(cli, tmp_path_factory, "clean", (*TABLE_II_CLEAN, "xadap"))


@pytest.mark.slow
@SHARED
def test_table_ii_paper_mpc_rows_and_ranking(paper_no_20, capsys):
    """The MPC rows of the same column, 20 trials each (≈ 10 s): within 3 σ₁₀₀ / √20 of the documented
    100-trial means (RMSE ±0.009 m; heading ±0.20° / ±0.14°), 100 % success, and the order of the docs:
    l1mpc below mpc on the paired trials (100 trials: −0.0050 ± 0.0005 m), l1mpc's heading below mpc's, and
    both MPCs below geo's documented 0.055 m (the docs' indi-a < {l1mpc, mpc} < l1geo < geo; indi-a, l1geo
    and geo are ranked against each other above)."""
    n, tmp_path = 20, paper_no_20
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["setting"] == "paper" and summary["num_trials"] == n
    for name, (rmse, rmse_std, head, head_std) in TABLE_II_PAPER_MPC.items():
        s = summary["controllers"][name]
        assert s["success_rate"] == 1.0, name
        assert abs(s["pos_rmse_mean"] - rmse) < 3 * rmse_std / math.sqrt(n), (name, s["pos_rmse_mean"])
        assert abs(s["heading_err_mean_deg"] - head) < 3 * head_std / math.sqrt(n), (name, s["heading_err_mean_deg"])
        assert s["pos_rmse_mean"] < TABLE_II_PAPER["geo"][0] - 3 * TABLE_II_PAPER["geo"][1] / math.sqrt(n), name
    c = summary["controllers"]
    assert c["l1mpc"]["heading_err_mean_deg"] < c["mpc"]["heading_err_mean_deg"]  # 0.24° against 0.75°
    _assert_ranked(tmp_path, (("l1mpc", "mpc"),))
    capsys.readouterr()


#: the `clean` column of the same table (100 trials, seed 42; the stds from `python eval/run.py --setting clean
#: --controller geo geo-a l1geo indi-a mpc l1mpc --num_trials 100 --workers 2`, 74 s)
TABLE_II_CLEAN = {
    "geo": (0.008, 0.0030, 0.110, 0.140), "geo-a": (0.007, 0.0028, 0.140, 0.192),
    "l1geo": (0.008, 0.0030, 0.117, 0.150), "indi-a": (0.004, 0.0015, 0.089, 0.154),
    "mpc": (0.006, 0.0030, 1.072, 0.981), "l1mpc": (0.007, 0.0030, 1.078, 0.983),
}


@pytest.mark.slow
@SHARED
def test_table_ii_clean_column(clean_no_20, capsys):
    """The `clean` column, 20 trials per controller: 100 % success and each mean within 3 σ₁₀₀ / √20 of the
    documented value, plus half its last printed digit (the docs round RMSE to 1 mm and heading to 0.001°)."""
    n = 20
    summary = json.loads((clean_no_20 / "summary.json").read_text())
    assert summary["setting"] == "clean" and summary["num_trials"] == n
    for name, (rmse, rmse_std, head, head_std) in TABLE_II_CLEAN.items():
        s = summary["controllers"][name]
        assert s["success_rate"] == 1.0, name
        assert abs(s["pos_rmse_mean"] - rmse) < 3 * rmse_std / math.sqrt(n) + 5e-4, (name, s["pos_rmse_mean"])
        assert abs(s["heading_err_mean_deg"] - head) < 3 * head_std / math.sqrt(n) + 5e-4, (name, s["heading_err_mean_deg"])
    capsys.readouterr()


#: docs/reproduction.md, the shipped xadap's line under Table II: setting → (RMSE mean m, RMSE std m, heading
#: mean deg, heading std deg) of 100 trials (`python eval/run.py [--setting clean] --controller xadap`)
TABLE_II_XADAP = {"paper": (0.018, 0.0027, 0.45, 0.182), "clean": (0.046, 0.0080, 1.73, 0.833)}


@pytest.mark.slow
@SHARED
@pytest.mark.parametrize("setting", list(TABLE_II_XADAP))
def test_table_ii_shipped_xadap(request, capsys, setting):
    """The shipped checkpoint's no-disturbance figures, 20 trials (flown in the stack of the same setting's
    shared flight): 100 % success and each mean within 3 σ₁₀₀ / √20 of the documented one plus half its last
    printed digit."""
    n = 20
    folder = request.getfixturevalue(f"{setting}_no_20")
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["setting"] == setting and summary["num_trials"] == n
    s = summary["controllers"]["xadap"]
    rmse, rmse_std, head, head_std = TABLE_II_XADAP[setting]
    assert s["success_rate"] == 1.0
    assert abs(s["pos_rmse_mean"] - rmse) < 3 * rmse_std / math.sqrt(n) + 5e-4, s["pos_rmse_mean"]
    assert abs(s["heading_err_mean_deg"] - head) < 3 * head_std / math.sqrt(n) + 5e-3, s["heading_err_mean_deg"]
    capsys.readouterr()


#: docs/reproduction.md, the per-disturbance table, both settings (100 trials, seed 42): (experiment, setting) →
#: controller → (RMSE mean m, RMSE std m, heading mean deg, heading std deg, success rate) with the means as the
#: docs print them and the stds from the same command's summary.json (`python eval/run.py [--setting clean]
#: --controller geo geo-a l1geo indi-a --experiment EXP --num_trials 100`); None: the controller fails every
#: trial
PER_DISTURBANCE = {
    ('wind', 'paper'): {"geo": (0.137, 0.0532, 0.38, 0.2, 1.0), "geo-a": (0.136, 0.0489, 0.38, 0.176, 1.0), "l1geo": (0.116, 0.0443, 0.28, 0.192, 1.0), "indi-a": (0.074, 0.0274, 0.3, 0.195, 1.0)},
    ('wind', 'clean'): {"geo": (0.084, 0.0418, 0.15, 0.14, 1.0), "geo-a": (0.021, 0.0078, 0.2, 0.186, 1.0), "l1geo": (0.081, 0.0398, 0.17, 0.156, 1.0), "indi-a": (0.006, 0.0021, 0.16, 0.261, 1.0)},
    ('payload', 'paper'): {"geo": (0.235, 0.1667, 0.62, 0.539, 1.0), "geo-a": (0.119, 0.0546, 0.4, 0.207, 1.0), "l1geo": (0.043, 0.0159, 0.21, 0.157, 1.0), "indi-a": (0.027, 0.0072, 0.24, 0.161, 1.0)},
    ('payload', 'clean'): {"geo": (0.103, 0.0637, 0.2, 0.174, 1.0), "geo-a": (0.048, 0.0261, 0.23, 0.211, 1.0), "l1geo": (0.02, 0.008, 0.15, 0.162, 1.0), "indi-a": (0.005, 0.002, 0.11, 0.137, 1.0)},
    ('force', 'paper'): {"geo": (0.133, 0.0519, 0.52, 0.247, 1.0), "geo-a": (0.148, 0.0648, 0.49, 0.219, 1.0), "l1geo": (0.135, 0.0582, 0.38, 0.232, 1.0), "indi-a": (0.09, 0.0376, 0.38, 0.216, 1.0)},
    ('force', 'clean'): {"geo": (0.025, 0.0145, 0.12, 0.161, 1.0), "geo-a": (0.013, 0.006, 0.16, 0.214, 1.0), "l1geo": (0.021, 0.0123, 0.13, 0.162, 1.0), "indi-a": (0.005, 0.0019, 0.12, 0.228, 1.0)},
    ('torque', 'paper'): {"geo": (0.218, 0.1047, 5.76, 5.172, 1.0), "geo-a": (0.083, 0.0231, 3.99, 5.677, 1.0), "l1geo": (0.044, 0.0164, 0.41, 1.197, 1.0), "indi-a": (0.028, 0.0076, 0.38, 1.218, 1.0)},
    ('torque', 'clean'): {"geo": (0.018, 0.0101, 1.25, 1.511, 1.0), "geo-a": (0.01, 0.0045, 0.97, 1.168, 1.0), "l1geo": (0.01, 0.0034, 0.51, 0.827, 1.0), "indi-a": (0.004, 0.0016, 0.19, 0.526, 1.0)},
    ('rotoreff', 'paper'): {"geo": (0.69, 0.4121, 3.37, 2.739, 0.98), "geo-a": (0.12, 0.0395, 0.53, 0.238, 1.0), "l1geo": (0.046, 0.0172, 0.22, 0.158, 1.0), "indi-a": (0.029, 0.0081, 0.24, 0.164, 1.0)},
    ('rotoreff', 'clean'): {"geo": (0.096, 0.0327, 0.97, 0.576, 1.0), "geo-a": (0.027, 0.0109, 0.51, 0.485, 1.0), "l1geo": (0.015, 0.0052, 0.22, 0.171, 1.0), "indi-a": (0.004, 0.0016, 0.09, 0.179, 1.0)},
    ('latency', 'paper'): {"geo": (0.055, 0.0162, 0.34, 0.14, 1.0), "geo-a": (0.052, 0.0162, 0.37, 0.119, 1.0), "l1geo": None, "indi-a": (0.028, 0.0078, 0.26, 0.161, 1.0)},
    ('latency', 'clean'): {"geo": (0.011, 0.004, 0.23, 0.413, 1.0), "geo-a": (0.012, 0.0197, 0.38, 1.081, 1.0), "l1geo": (0.011, 0.004, 0.23, 0.397, 1.0), "indi-a": (0.013, 0.0245, 0.5, 1.581, 1.0)},
    ('uncertainty', 'paper'): {"geo": (0.077, 0.0277, 0.33, 0.149, 1.0), "geo-a": (0.065, 0.0209, 0.32, 0.125, 1.0), "l1geo": (0.045, 0.0167, 0.22, 0.159, 1.0), "indi-a": (0.029, 0.0081, 0.24, 0.163, 1.0)},
    ('uncertainty', 'clean'): {"geo": (0.042, 0.0256, 0.14, 0.216, 1.0), "geo-a": (0.014, 0.0076, 0.19, 0.39, 1.0), "l1geo": (0.009, 0.0031, 0.13, 0.159, 1.0), "indi-a": (0.004, 0.0015, 0.09, 0.155, 1.0)},
}


PER_DISTURBANCE_TRIALS = 20


def _per_disturbance(setting: str) -> dict:
    """Every experiment of the per-disturbance table in `setting`, 20 trials per controller, the runs
    `python eval/run.py --setting S --controller ... --experiment E --num_trials 20` resolves, flown as one
    batch (`evaluate_runs`: each run's trials and summaries as its own flight gives them, to float32
    rounding): experiment → controller → summary."""
    from diffquad.control.registry import make_controller
    from diffquad.evaluation.concat import evaluate_runs
    from diffquad.evaluation.resolve import resolve

    exps = [e for e, s in PER_DISTURBANCE if s == setting]
    names = list(PER_DISTURBANCE[(exps[0], setting)])
    runs = [resolve(setting, names, experiment=e, num_trials=PER_DISTURBANCE_TRIALS) for e in exps]
    r = runs[0]  # the controllers as eval/run.py builds them (`make_factories`)
    kw = {n: dict(gains=r.gains.get(n) or None, dt=r.dt, device=r.device, dtype=r.dtype, workers=r.workers,
                  **r.controller_options.get(n, {})) for n in names}
    results = evaluate_runs({n: (lambda n=n: make_controller(n, **kw[n])) for n in names}, runs)
    return {e: {n: dict(c.summary) for n, c in r.controllers.items()} for e, r in zip(exps, results)}


@pytest.fixture(scope="module")
def per_disturbance_paper():
    return _per_disturbance("paper")


@pytest.fixture(scope="module")
def per_disturbance_clean():
    return _per_disturbance("clean")


@pytest.mark.slow
@pytest.mark.parametrize("experiment, setting", [
    pytest.param(e, s, id=f"{e}-{s}", marks=pytest.mark.xdist_group(f"reproduction_per_disturbance_{s}"))
    for e, s in PER_DISTURBANCE])
def test_per_disturbance_rows(request, experiment, setting):
    """Every row of the per-disturbance table, 20 trials per controller: each mean within 3 standard errors of
    the 100-trial spread (3 σ₁₀₀ / √20) plus half the docs' last printed digit, the success rate within 3
    binomial standard errors of the documented one (100 %: every trial); in the `paper` latency experiment
    (0.02 s) l1geo fails every trial, as its 0.00-s delay margin predicts. One flight per setting serves its
    rows (the tests of a setting share an xdist group)."""
    n = PER_DISTURBANCE_TRIALS
    row = PER_DISTURBANCE[(experiment, setting)]
    summaries = request.getfixturevalue(f"per_disturbance_{setting}")[experiment]
    for name, expected in row.items():
        s = summaries[name]
        if expected is None:
            assert s["success_rate"] == 0.0 and s["pos_rmse_mean"] is None, (name, s)
            continue
        rmse, rmse_std, head, head_std, success = expected
        assert s["success_rate"] >= success - 3 * math.sqrt(success * (1 - success) / n) - 1e-9, (name, s)
        assert abs(s["pos_rmse_mean"] - rmse) < 3 * rmse_std / math.sqrt(n) + 5e-4, (name, s["pos_rmse_mean"])
        assert abs(s["heading_err_mean_deg"] - head) < 3 * head_std / math.sqrt(n) + 5e-3, (name, s["heading_err_mean_deg"])


#: docs/reproduction.md, "Delay margin", this project's `paper` row (e_th 1 m, motor noise 50 rad/s):
#: per controller the (lowest, highest) margin over the five trajectories, s
DELAY_MARGINS_PAPER = {"geo": (0.07, 0.07), "geo-a": (0.05, 0.05), "l1geo": (0.0, 0.0), "indi-a": (0.02, 0.03)}


@pytest.mark.slow
def test_delay_margins_paper(cli, tmp_path, capsys):
    """The delay margins of the docs, each within one control period (0.01 s): geo 0.07 s on the circle (the
    paper's Fig. 5: 0.06 s, so within a step of the paper too) and on every trajectory, geo-a 0.05 s, l1geo
    0.00 s, indi-a 0.02–0.03 s. Delays up to 0.09 s: the first unstable delay of each is in the sweep."""
    _run(cli, tmp_path, "--controller", *DELAY_MARGINS_PAPER, "--delay_margin", "--max_delay", "0.09")
    data = json.loads((tmp_path / "delay_margin.json").read_text())
    assert data["e_th"] == 1.0 and data["setting"] == "paper"
    for name, (lo, hi) in DELAY_MARGINS_PAPER.items():
        margins = data["controllers"][name]["margins"]
        assert set(margins) == {"hover", "circle", "random_easy", "random_medium", "random_hard"}
        for traj, m in margins.items():
            assert lo - 0.01 - 1e-9 <= m <= hi + 0.01 + 1e-9, (name, traj, m)
    assert data["controllers"]["geo"]["margins"]["circle"] == pytest.approx(0.07, abs=0.01 + 1e-9)
    assert data["controllers"]["l1geo"]["margins"]["circle"] == 0.0  # no delay survived at all
    assert max(data["controllers"]["l1geo"]["margins"].values()) <= 0.01
    capsys.readouterr()


def _eval_in_fresh_process(out, threads: int) -> tuple[bytes, bytes]:
    cmd = [sys.executable, str(ROOT / "eval" / "run.py"), "--controller", "geo", "indi-a", "--experiment", "wind",
           "--num_trials", "64", "--duration", "0.5", "--threads", str(threads), "--no_progress", "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("OMP_NUM_THREADS", None)
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    return (out / "summary.json").read_bytes(), (out / "trials.csv").read_bytes()


#: docs/reproduction.md, "Delay margin", this project's `clean` row (e_th 0.5 m, no motor noise): controller →
#: (lowest, highest) margin over the five trajectories, s
DELAY_MARGINS_CLEAN = {"geo": (0.04, 0.04), "geo-a": (0.04, 0.04), "l1geo": (0.04, 0.04), "indi-a": (0.02, 0.03)}


def test_delay_margins_clean(cli, tmp_path, capsys):
    """The `clean` row exactly as the docs state it (a grid of 0.01 s, no noise: the sweep is deterministic):
    0.04 s for geo, geo-a and l1geo on every trajectory, indi-a 0.02 s on hover and 0.03 s on the others."""
    _run(cli, tmp_path, "--setting", "clean", "--controller", *DELAY_MARGINS_CLEAN, "--delay_margin",
         "--max_delay", "0.06")
    data = json.loads((tmp_path / "delay_margin.json").read_text())
    assert data["e_th"] == 0.5 and data["setting"] == "clean"
    for name, (lo, hi) in DELAY_MARGINS_CLEAN.items():
        margins = data["controllers"][name]["margins"]
        assert min(margins.values()) == pytest.approx(lo, abs=1e-9), (name, margins)
        assert max(margins.values()) == pytest.approx(hi, abs=1e-9), (name, margins)
    assert data["controllers"]["indi-a"]["margins"]["hover"] == pytest.approx(0.02, abs=1e-9)
    capsys.readouterr()


@pytest.mark.slow
def test_same_command_byte_identical_across_processes_and_threads(tmp_path):
    """docs/eval.md: same seed → byte-identical JSON and CSV. The same command in two fresh processes (a new
    torch, new hash seeds), one on one thread and one on two, 64 trials of the paper's wind with motor noise."""
    runs = [_eval_in_fresh_process(tmp_path / f"run{k}", threads) for k, threads in enumerate((1, 2))]
    assert runs[0][0] == runs[1][0] and runs[0][1] == runs[1][1]
    summary = json.loads(runs[0][0])
    assert summary["num_trials"] == 64 and summary["resolved"]["motor_noise"] == 50.0
    assert runs[0][1].count(b"\n") == 1 + 2 * 64


def test_aqb_quad_is_the_paper_codes_vehicle():
    """`aqb_quad` against the vehicle file of the paper's code, github valmik/AdaptiveQuadBench at ee7df29,
    aqb/quad_param/quadrotor.py (values typed in from it): mass 0.826 kg; Ixx, Iyy, Izz 0.0047, 0.005,
    0.0074 kg m² (products 0); rotors at d = 0.166 m, ±45° (r1 front left, r2 front right, r3 back right, r4
    back left), directions (1, −1, 1, −1), efficiencies 1; k_eta 7.64e-6, k_m 7.64e-6 · 0.0140; k_d 1.19e-4,
    k_z 2.32e-4, k_flap 0; c_Dx/y/z 0; tau_m 0.005 s; rotor speeds [0, 1000] rad/s; motor_noise_std 50 rad/s
    (here the `paper` setting's motor noise). Its planar drag 0.62 sits under keys cd1x/y/z that the
    simulator fork does not read (it reads cd1_x), so none is applied: 0 here."""
    import torch

    from diffquad.core.params import QuadParams
    from diffquad.evaluation.settings import get_setting

    p = QuadParams.preset("aqb_quad", dtype=torch.float64)
    scalar = {"mass": 0.826, "arm_length": 0.166, "k_thrust": 7.64e-6, "k_torque": 7.64e-6 * 0.0140,
              "tau_motor": 0.005, "omega_min": 0.0, "omega_max": 1000.0, "k_flap": 0.0, "k_h": 0.0,
              "rotor_lift": 0.0}
    for name, v in scalar.items():
        assert float(getattr(p, name)[0]) == pytest.approx(v, rel=1e-12, abs=1e-15), name
    torch.testing.assert_close(p.inertia[0], torch.diag(torch.tensor([0.0047, 0.005, 0.0074], dtype=torch.float64)))
    torch.testing.assert_close(p.rotor_drag[0], torch.tensor([1.19e-4, 1.19e-4, 2.32e-4], dtype=torch.float64))
    for name in ("drag", "drag_quad", "com"):
        assert float(getattr(p, name).abs().max()) == 0.0, name
    assert p.motor_eff[0].tolist() == [1.0] * 4
    s = 0.166 * math.sin(math.pi / 4)
    hubs = torch.tensor([[s, s, 0.0], [s, -s, 0.0], [-s, -s, 0.0], [-s, s, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(p.rotor_positions()[0], hubs)
    # the yaw row of the allocation matrix: rotor_directions (1, −1, 1, −1) · k_m / k_eta
    G = p.allocation_matrix()[0]
    assert torch.sign(G[3]).tolist() == [1.0, -1.0, 1.0, -1.0]
    assert G[3, 0].item() == pytest.approx(0.0140, rel=1e-12)
    assert get_setting("paper").motor_noise == 50.0 and get_setting("paper").vehicle == "aqb_quad"


@pytest.mark.slow
def test_tuner_lowers_heldout_rmse_on_fresh_trials(tmp_path, capsys):
    """docs/tuning.md: tuning geo in `paper` lowers the RMSE of trials it never saw (default run: 0.058 →
    0.014 m at `eval/run.py --seed 1000`). Small: 3 Adam steps (lr 0.2) on 2 trials of 1 s, then 8 fresh
    trials of 2 s at seed 1000 with the written gains against the `paper` gains they started from
    (measured 0.070 → 0.035 m with 4 steps on 1.5 s): at least 25 % lower. On the robust objective without
    its rotor-effectiveness draw (`--robust_rotor_eff 0`): with it, 3 steps on 2 trials, where a trial with
    unequal rotors weighs heavily, gave 0.070 → 0.060 m."""
    tune = load_script("tune_gains_reproduction", "train/tune_gains.py")
    out = tmp_path / "gains.json"
    assert tune.main(["--controller", "geo", "--out", str(out), "--iterations", "3", "--eval_every", "3",
                      "--batch", "2", "--heldout_trials", "2", "--horizon", "1", "--heldout_duration", "1",
                      "--lr", "0.2", "--compare_trials", "0", "--no_progress", "--no_compile",
                      "--robust_rotor_eff", "0"]) == 0
    rec = json.loads((tmp_path / "gains.tune.json").read_text())
    assert rec["heldout"]["best"]["rmse"] < rec["heldout"]["start"]["rmse"]
    cli = load_script("eval_run_tuned", "eval/run.py")
    rmse = {}
    for name, gains in (("tuned", str(out)), ("paper", "paper")):
        _run(cli, tmp_path / name, "--controller", "geo", "--gains", gains, "--seed", "1000", "--num_trials", "8",
             "--duration", "2")
        rmse[name] = json.loads((tmp_path / name / "summary.json").read_text())["controllers"]["geo"]["pos_rmse_mean"]
    assert rmse["paper"] == pytest.approx(0.070, abs=0.005)  # the starting point, measured
    assert rmse["tuned"] < 0.75 * rmse["paper"], rmse
    capsys.readouterr()
