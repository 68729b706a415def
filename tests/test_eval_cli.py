"""`eval/run.py`: bad input exits with status 2 and a helpful message (never a traceback); good runs write their
files. Most cases call `main(argv)` in process (a subprocess costs a torch import); two go through a real
`python eval/run.py` subprocess."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from cli_scripts import ROOT, exit_code, load_script

RUN = ROOT / "eval" / "run.py"



@pytest.fixture(scope="module")
def cli():
    return load_script("eval_run", "eval/run.py")


_exit_code = exit_code


BAD = [
    (["--controller", "nope"], "unknown controller 'nope'; allowed: geo"),
    (["--controller", "geo", "--experiment", "gale"], "invalid choice: 'gale'"),
    (["--controller", "geo", "--trajectory", "spiral"], "invalid choice: 'spiral'"),
    (["--controller", "geo", "--vehicle", "blimp"], "invalid choice: 'blimp'"),
    (["--controller", "geo", "--num_trials", "0"], "--num_trials must be a positive integer"),
    (["--controller", "geo", "--num_trials", "many"], "invalid int value"),
    (["--controller", "geo", "--experiment", "wind", "--when2fail", "--intensity_step", "0"], "--intensity_step must be a finite number > 0"),
    (["--controller", "geo", "--experiment", "wind", "--when2fail", "--max_intensity", "-1"], "--max_intensity must be a finite number ≥ 0"),
    (["--controller", "geo", "--experiment", "latency", "--delay", "-0.1"], "--delay must satisfy 0.0 ≤ delay"),
    (["--controller", "geo", "--delay_margin", "--max_delay", "-1"], "--max_delay must be"),
    (["--controller", "geo", "--delay_margin", "--e_th", "0"], "--e_th must be"),
    (["--controller", "geo", "--delay_margin", "--max_tilt", "181"], "--max_tilt must be in (0, 180] degrees"),
    (["--controller", "geo", "--delay_margin", "--max_tilt", "0"], "--max_tilt must be a finite number > 0"),
    (["--controller", "geo", "--max_tilt", "90"], "--max_tilt only applies to --delay_margin"),
    (["--controller", "geo", "--experiment", "wind", "--intensity", "-2"], "--intensity must be"),
    (["--controller", "geo", "--experiment", "uncertainty", "--intensity", "1.5"], "I < 1"),
    (["--controller", "geo", "--experiment", "wind", "--when2fail", "--fail_threshold", "2"], "--fail_threshold"),
    (["--controller", "geo", "--uncertainty", "scaled"], "only applies to --experiment uncertainty"),
    (["--controller", "geo", "--experiment", "uncertainty", "--uncertainty", "gaussian"], "invalid choice"),
    (["--controller", "geo", "--when2fail", "--delay_margin"], "choose one"),
    (["--controller", "geo", "--delay_margin", "--experiment", "wind"], "--delay_margin"),
    (["--controller", "geo", "--device", "tpu:7"], "--device"),
    (["--controller", "geo", "--device", "cuda"], "--device"),
    (["--controller", "geo", "--workers", "0"], "--workers"),
]


@pytest.mark.parametrize("argv, msg", BAD, ids=[" ".join(a[2:]) or a[1] for a, _ in BAD])
def test_bad_input_exits_2_with_a_message(cli, capsys, argv, msg):
    import torch

    if "cuda" in argv and torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    code, err = _exit_code(cli, argv + ["--no_progress"], capsys)
    assert code == 2
    assert msg in err
    assert "Traceback" not in err


@pytest.mark.parametrize("content, msg", [
    (None, "no such file"),
    ("{not json", "not valid JSON"),
    ("[1, 2]", "must hold a JSON object"),
    ('{"zeppelin": {}}', "unknown controller 'zeppelin'"),
    ('{"geo": 3}', "must be a JSON object"),
    ('{"geo": {"bogus": 1.0}}', "bogus"),
    ('{"geo": {"kx": [1.0, 2.0]}}', "kx"),
])
def test_bad_gains_file(cli, capsys, tmp_path, content, msg):
    path = tmp_path / "gains.json"
    if content is not None:
        path.write_text(content)
    code, err = _exit_code(cli, ["--controller", "geo", "--gains", str(path), "--no_progress"], capsys)
    assert code == 2 and msg in err and "Traceback" not in err


def test_input_only_the_run_can_reject_exits_2(cli, capsys, tmp_path):
    # 0.3-s random chains are far beyond the vehicle's thrust: the trajectory sampler gives up
    out = tmp_path / "never"
    code, err = _exit_code(cli, ["--setting", "clean", "--controller", "geo", "--duration", "0.3", "--num_trials",
                                 "2", "--out", str(out), "--no_progress"], capsys)
    assert code == 2 and "cannot sample 'random' trajectories" in err and "Traceback" not in err
    assert not out.exists()  # the folder this run created is removed again


def test_all_means_every_available_controller(cli):
    from diffquad.control.registry import available_controllers

    assert cli.resolve_controllers(cli.build_parser(), ["all"]) == available_controllers()
    assert cli.resolve_controllers(cli.build_parser(), ["geo", "geo"]) == ["geo"]


def test_normal_run_default_folder_and_gains(cli, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    gains = tmp_path / "g.json"
    gains.write_text(json.dumps({"geo": {"kx": 10.0}, "l1geo": {}}))
    assert cli.main(["--controller", "geo", "--experiment", "torque", "--trajectory", "circle", "--num_trials", "2",
                     "--duration", "0.3",
                     "--gains", str(gains), "--no_progress"]) == 0
    out = capsys.readouterr().out
    assert "position RMSE [m]" in out and "geo" in out
    (folder,) = (tmp_path / "results").iterdir()
    assert folder.name.endswith("_torque")
    data = json.loads((folder / "summary.json").read_text())
    assert list(data["controllers"]) == ["geo"] and data["num_trials"] == 2


def test_when2fail_and_delay_margin_runs(cli, capsys, tmp_path):
    out = tmp_path / "w2f"
    assert cli.main(["--setting", "clean", "--controller", "geo", "--experiment", "force", "--when2fail",
                     "--max_intensity", "2",
                     "--intensity_step", "1", "--trajectory", "hover", "--num_trials", "2", "--duration", "0.3",
                     "--out", str(out),
                     "--no_progress"]) == 0
    data = json.loads((out / "when2fail.json").read_text())
    assert data["experiment"] == "force" and data["intensities"] == [0.0, 1.0, 2.0]
    assert [p["intensity"] for p in data["controllers"]["geo"]] == [0.0, 1.0, 2.0]
    assert (out / "when2fail_force.png").stat().st_size > 0 and (out / "when2fail_trials.csv").exists()
    out = tmp_path / "dm"
    assert cli.main(["--setting", "clean", "--controller", "geo", "--delay_margin", "--max_delay", "0.02",
                     "--duration", "1.0",
                     "--out", str(out), "--no_progress"]) == 0
    data = json.loads((out / "delay_margin.json").read_text())
    assert data["e_th"] == 0.5
    m = data["controllers"]["geo"]
    assert set(m["margins"]) == {"hover", "circle", "random_easy", "random_medium", "random_hard"}
    assert m["min"] == min(m["margins"].values())
    assert (out / "delay_margin.png").stat().st_size > 0 and (out / "delay_traces_geo.png").stat().st_size > 0
    capsys.readouterr()


def _run(args, cwd):
    env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    return subprocess.run([sys.executable, str(RUN), *args], cwd=cwd, env=env, capture_output=True, text=True, check=False,
                          timeout=300)


def test_subprocess_vis_run_and_bad_input(tmp_path):
    out = tmp_path / "vis"
    p = _run(["--controller", "geo", "geo-a", "--experiment", "wind", "--trajectory", "circle", "--num_trials", "3",
              "--duration", "0.5", "--vis", "--out", str(out)], cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "success rate" in p.stdout
    data = json.loads((out / "summary.json").read_text())
    assert set(data["controllers"]) == {"geo", "geo-a"} and data["trajectory"] == "circle"
    assert len((out / "trials.csv").read_text().splitlines()) == 1 + 2 * 3
    assert (out / "rollout_wind.png").stat().st_size > 10_000
    p = _run(["--controller", "geo", "--experiment", "gale"], cwd=tmp_path)
    assert p.returncode == 2 and "invalid choice" in p.stderr and "Traceback" not in p.stderr


def test_a_run_imports_only_what_it_uses_and_times_its_phases(tmp_path):
    """Named controllers import their own modules only (not the MPC's casadi and code generation nor the
    learned policies), a run without --vis no plotting, without --compile no compiler; --timings prints
    every phase."""
    argv = ["--controller", "geo", "l1geo", "--experiment", "wind", "--trajectory", "circle", "--num_trials", "2",
            "--duration", "0.3", "--no_progress", "--timings", "--out", str(tmp_path / "o")]
    code = ("import runpy, sys\n"
            f"assert runpy.run_path({str(RUN)!r}, run_name='eval_run')['main']({argv!r}) == 0\n"
            "print('LOADED', sorted(m for m in ('casadi', 'classical.mpc', 'policies.xadap', 'matplotlib', "
            "'torch._dynamo', 'torch._inductor') if m in sys.modules))\n")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=300, check=False)
    assert p.returncode == 0, p.stderr
    assert "LOADED []" in p.stdout, p.stdout
    timed = [line.split()[1] for line in p.stderr.splitlines() if line.startswith("timing ")]
    assert timed == ["imports", "setup", "trials", "flight", "scoring", "writing", "process"], p.stderr
