"""Faults a hostile user can cause with `eval/run.py`, `train/xadap.py` and `train/tune_gains.py`: every bad input
exits 2 with one line naming the flag or file before any work (and leaves nothing behind), Ctrl-C / SIGTERM
exit 130 keeping what was finished, and a run folder belongs to one run. Most cases call `main(argv)` in
process; signals, locks and concurrency go through real subprocesses (tiny sizes)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from cli_scripts import ROOT, load_script

from diffquad.evaluation import run_guard

pytest.importorskip("diffquad.control.registry")

ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
       "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}


@pytest.fixture(scope="module")
def ev():
    return load_script("faults_eval_run", "eval/run.py")


@pytest.fixture(scope="module")
def xa():
    return load_script("faults_train_xadap", "train/xadap.py")


@pytest.fixture(scope="module")
def tg():
    return load_script("faults_tune_gains", "train/tune_gains.py")


def refused(mod, argv, capsys) -> str:
    """Run `mod.main(argv)`; it must exit 2 within 10 s with exactly one error line and no traceback. Returns
    that line."""
    t0 = time.perf_counter()
    with pytest.raises(SystemExit) as e:
        code = mod.main(argv)
        raise SystemExit(code)  # a main that returns its status
    wall = time.perf_counter() - t0
    err = capsys.readouterr().err
    assert e.value.code == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ": error:" in ln]
    assert len(lines) == 1, err
    assert wall < 10, f"{wall:.1f} s"
    return lines[0]


TINY_EVAL = ["--controller", "geo", "--num_trials", "1", "--duration", "0.2", "--trajectory", "circle",
             "--no_progress"]


# ====================================================================== eval/run.py
@pytest.mark.parametrize("argv, words", [
    (["--experiment", "wind", "--when2fail", "--intensity_step", "1e-9", "--max_intensity", "1"],
     ["--intensity_step", "MAX_INTENSITIES = 1000"]),
    (["--experiment", "wind", "--when2fail", "--intensity_step", "1", "--max_intensity", "1e12"],
     ["--max_intensity", "MAX_INTENSITIES"]),
    (["--num_trials", "1000000000"], ["--num_trials", "GiB", "available"]),
    (["--delay_margin", "--max_delay", "100000"], ["--max_delay", "GiB"]),
    (["--duration", "0.001"], ["--duration", "one control period"]),
    (["--duration", "nan"], ["--duration"]),
    (["--duration", "1e9"], ["--duration", "MAX_DURATION"]),
    (["--threads", "100000"], ["--threads", "cores"]),
    (["--intensity", "3", "--experiment", "no"], ["--intensity", "no effect"]),
    (["--when2fail"], ["--when2fail", "--experiment"]),
    (["--max_intensity", "3", "--experiment", "wind"], ["--max_intensity", "only applies to --when2fail"]),
    (["--e_th", "1"], ["--e_th", "--delay_margin"]),
    (["--max_delay", "0.2"], ["--max_delay", "--delay_margin"]),
    (["--delay_margin", "--trajectory", "circle"], ["--trajectory", "no effect"]),
    (["--experiment", "wind", "--when2fail", "--vis"], ["--vis"]),
    (["--serial", "--workers", "2"], ["--workers", "--serial"]),
    (["--out", ""], ["--out is empty"]),
    (["--out", "/proc/nonexistent/x"], ["--out", "cannot write"]),
    (["--device", "foo"], ["--device", "'foo'", "allowed: cpu"]),
], ids=lambda v: " ".join(v) if isinstance(v, list) and v and v[0].startswith("--") else None)
def test_eval_bad_input_is_refused_before_any_work(ev, capsys, tmp_path, monkeypatch, argv, words):
    monkeypatch.chdir(tmp_path)
    line = refused(ev, ["--controller", "geo", "--no_progress", *argv], capsys)
    for w in words:
        assert w in line
    assert not (tmp_path / "results").exists()


def test_eval_out_that_is_a_file(ev, capsys, tmp_path):
    f = tmp_path / "f"
    f.write_text("x")
    assert "exists and is not a folder" in refused(ev, [*TINY_EVAL, "--out", str(f)], capsys)
    assert f.read_text() == "x"


@pytest.fixture(scope="module")
def bad_checkpoints(tmp_path_factory):
    """A text file, a folder, the TorchScript export and a NaN-weights file, each as --checkpoint."""
    from policies.xadap.checkpoint import DEFAULT_CHECKPOINT
    from policies.xadap.controller import export_torchscript

    d = tmp_path_factory.mktemp("ckpt")
    (d / "notes.txt").write_text("101 reasons\n")
    (d / "folder").mkdir()
    export_torchscript(d / "xadap.ts")
    blob = torch.load(DEFAULT_CHECKPOINT, weights_only=True)
    k = next(k for k, v in blob["state_dict"].items() if v.is_floating_point())
    blob["state_dict"][k] = torch.full_like(blob["state_dict"][k], float("nan"))
    torch.save(blob, d / "nan.pt")
    return {"text": (d / "notes.txt", "not a readable torch file"), "folder": (d / "folder", "is a folder"),
            "torchscript": (d / "xadap.ts", "TorchScript export"), "nan": (d / "nan.pt", "non-finite")}


@pytest.mark.parametrize("kind", ["text", "folder", "torchscript", "nan"])
def test_eval_bad_checkpoint_is_named(ev, capsys, tmp_path, bad_checkpoints, kind):
    path, words = bad_checkpoints[kind]
    line = refused(ev, ["--controller", "xadap", "--num_trials", "1", "--checkpoint", str(path), "--out",
                        str(tmp_path / "o"), "--no_progress"], capsys)
    assert "--checkpoint" in line and words in line and str(path) in line
    assert "gains" not in line and "weights_only" not in line
    assert not (tmp_path / "o").exists()


def test_eval_gains_of_the_wrong_type(ev, capsys, tmp_path):
    g = tmp_path / "g.json"
    g.write_text('{"geo": {"kx": "abc"}}')
    line = refused(ev, [*TINY_EVAL, "--gains", str(g), "--out", str(tmp_path / "o")], capsys)
    assert "--gains" in line and "geo.kx" in line and "number" in line and "invalid data type" not in line


def test_eval_partial_gains_file_starts_from_the_setting_and_records_every_gain(ev, capsys, tmp_path):
    from classical.geo import GeoGains
    from diffquad.control.registry import info

    g = tmp_path / "g.json"
    g.write_text(json.dumps({"geo": {"kx": [9.0, 9.0, 9.0]}}))
    assert ev.main([*TINY_EVAL, "--gains", str(g), "--out", str(tmp_path / "o")]) == 0
    rec = json.loads((tmp_path / "o" / "summary.json").read_text())["resolved"]["gains"]["geo"]
    assert set(rec) == set(GeoGains().to_dict())  # every gain the controller used
    assert rec["kx"] == [9.0, 9.0, 9.0]
    paper = info("geo").gain_set("paper")
    for k in ("kv", "kR", "kw"):  # not the class defaults: the paper set of the default setting
        assert rec[k] == pytest.approx(paper[k], rel=1e-6) and rec[k] != pytest.approx(GeoGains().to_dict()[k])


def test_eval_rerun_into_a_finished_folder_is_refused_and_nothing_is_mixed(ev, capsys, tmp_path):
    out = tmp_path / "o"
    assert ev.main([*TINY_EVAL, "--save_trials", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert {"summary.json", "trials.csv", "trials.npz"} <= set(before)
    line = refused(ev, [*TINY_EVAL, "--seed", "7", "--out", str(out)], capsys)
    assert "already holds" in line and "trials.npz" in line
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_eval_never_writes_into_a_training_folder(ev, capsys, tmp_path):
    run = tmp_path / "run"
    (run / "phase1").mkdir(parents=True)
    summary = json.dumps({"config": {"num_envs": 16}, "phase1": {"iterations": 3}})
    (run / "summary.json").write_text(summary)
    line = refused(ev, [*TINY_EVAL, "--out", str(run)], capsys)
    assert "xadap training run" in line
    assert (run / "summary.json").read_text() == summary and sorted(p.name for p in run.iterdir()) == \
        ["phase1", "summary.json"]


def test_eval_into_a_folder_another_process_holds(ev, capsys, tmp_path):
    """Two processes, one folder: the second exits 2 while the first flies, the first's results are whole."""
    out = tmp_path / "o"
    first = subprocess.Popen([sys.executable, str(ROOT / "eval" / "run.py"), "--controller", "geo", "--num_trials",
                              "1", "--duration", "4", "--trajectory", "hover", "--out", str(out)],
                             cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(first, [], r"\d+/\d+")  # its progress bar: the folder is claimed, the flight under way
        line = refused(ev, [*TINY_EVAL, "--out", str(out)], capsys)
        assert "in use by another run" in line and f"pid {first.pid}" in line
    finally:
        _, stderr = first.communicate(timeout=120)
    assert first.returncode == 0, stderr
    d = json.loads((out / "summary.json").read_text())
    assert d["duration"] == 4 and d["num_trials"] == 1 and d["trajectory"] == "hover"


def _wait_for(proc, seen: list[str], pattern: str, timeout: float = 90) -> None:
    """Read `proc.stderr` (what was read is appended to `seen`) until it matches `pattern`."""
    import select

    deadline, buf, fd = time.time() + timeout, b"", proc.stderr.fileno()
    while time.time() < deadline:
        if select.select([fd], [], [], 0.1)[0]:
            chunk = os.read(fd, 65536)
            buf += chunk
            if re.search(pattern, buf.decode(errors="replace")):
                seen.append(buf.decode(errors="replace"))
                return
            if not chunk:
                break
        assert proc.poll() is None, buf
    raise AssertionError(f"no {pattern!r} in {buf!r}")


def _interrupt(proc, before: list[str], sig=signal.SIGINT) -> tuple[str, str]:
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    return out, "".join(before) + err


def test_when2fail_interrupt_keeps_the_intensities_flown(tmp_path):
    out = tmp_path / "w"
    p = subprocess.Popen([sys.executable, str(ROOT / "eval" / "run.py"), "--controller", "geo", "--setting", "clean",
                          "--experiment", "wind", "--when2fail", "--max_intensity", "999", "--intensity_step", "1",
                          "--fail_threshold", "0", "--num_trials", "1", "--duration", "0.2", "--trajectory", "hover",
                          "--out", str(out)],
                         cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen: list[str] = []
    _wait_for(p, seen, r"I=3\b")  # the progress bar names the intensity in flight
    _, err = _interrupt(p, seen)
    assert p.returncode == run_guard.EXIT_INTERRUPTED, err
    assert "Traceback" not in err
    (line,) = [ln for ln in err.splitlines() if "interrupted" in ln]
    assert line.startswith("eval/run.py: interrupted (SIGINT): kept the ") and "partial" in line
    d = json.loads((out / "when2fail.json").read_text())
    n = len(d["intensities"])
    assert d["partial"] is True and n >= 3 and d["intensities"] == [float(i) for i in range(n)]
    assert len(d["controllers"]["geo"]) == n
    rows = (out / "when2fail_trials.csv").read_text().splitlines()
    assert len(rows) == 1 + n  # one trial per intensity flown


def test_sigterm_before_anything_finished_leaves_no_folder(tmp_path):
    out = tmp_path / "n"
    p = subprocess.Popen([sys.executable, str(ROOT / "eval" / "run.py"), "--controller", "geo", "--num_trials", "1",
                          "--duration", "600", "--trajectory", "hover", "--out", str(out)],
                         cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen: list[str] = []
    _wait_for(p, seen, r"\d+/\d+")  # the bar is moving
    _, err = _interrupt(p, seen, signal.SIGTERM)
    assert p.returncode == 130 and "Traceback" not in err
    assert "interrupted (SIGTERM): nothing was finished" in err
    assert not out.exists()


# ====================================================================== train/xadap.py
def test_xadap_bad_input(xa, capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    (tmp_path / "empty").mkdir()
    ev_dir = tmp_path / "eval"
    ev_dir.mkdir()
    (ev_dir / "summary.json").write_text('{"experiment": "no"}')
    cases = [
        (["--out", str(f)], "exists and is not a folder"),
        (["--out", "/proc/nonexistent/run"], "cannot write"),
        (["--out", ""], "--out is empty"),
        (["--export_to", "/proc/nonexistent/xadap.pt", "--out", str(tmp_path / "a")], "--export_to"),
        (["--device", "foo", "--out", str(tmp_path / "b")], "--device: invalid device 'foo'"),
        (["--resume", "--out", str(tmp_path / "missing")], "does not exist"),
        (["--resume", "--out", str(tmp_path / "empty")], "is empty"),
        (["--resume", "--out", str(ev_dir)], "holds no xadap training run"),
        (["--out", str(ev_dir)], "already holds the files of an earlier run"),
        (["--phase", "2", "--out", str(tmp_path / "c")], "run phase 1 first"),
        (["--threads", "0", "--out", str(tmp_path / "d")], "--threads"),
    ]
    for argv, words in cases:
        assert words in refused(xa, argv, capsys), argv
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "eval", "file"]  # nothing created
    assert (ev_dir / "summary.json").read_text() == '{"experiment": "no"}'


SMALL = {"algo": "ppo", "num_envs": 16, "steps_per_env": 4, "adaptation_envs": 8, "adaptation_batch": 4,
         "seed": 5, "compile_sim": False}  # a PPO run: its rsl-rl checkpoints model_<i>.pt


def test_resume_past_a_truncated_checkpoint(tmp_path):
    pytest.importorskip("rsl_rl")
    from policies.xadap.training import TrainConfig, train

    logs: list[str] = []
    train(TrainConfig(iterations=2, save_interval=1, **SMALL), tmp_path, ("1",), log=logs.append)
    latest = tmp_path / "phase1" / "model_1.pt"
    latest.write_bytes(latest.read_bytes()[:100])  # a run killed while writing it
    s = train(TrainConfig(iterations=3, save_interval=1, **SMALL), tmp_path, ("1",), resume=True, log=logs.append)
    assert any("warning: cannot read" in m and str(latest) in m for m in logs)
    assert any("resumed model_0.pt at iteration 1" in m for m in logs)
    assert s["phase1"]["iterations"] == 2


def test_ppo_interrupt_saves_the_current_iteration_and_resume_loses_nothing(tmp_path):
    pytest.importorskip("rsl_rl")
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-u", str(ROOT / "train" / "xadap.py"), "--algo", "ppo", "--num_envs", "16",
                          "--iterations", "100000", "--phase", "1", "--no-compile_sim", "--threads", "1",
                          "--out", str(out)], cwd=tmp_path, env=ENV, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 90
    while not (out / "phase1" / "model_0.pt").is_file():
        assert p.poll() is None and time.time() < deadline, p.communicate()
        time.sleep(0.05)
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    stdout, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "Traceback" not in err
    (line,) = [ln for ln in err.splitlines() if "interrupted" in ln]
    m = re.search(r"phase 1 saved (\S+model_(\d+)\.pt) \(iteration (\d+) of 100000\); continue with --resume", line)
    assert m, line
    k = int(m.group(2))
    logged = [int(x) for x in re.findall(r"Learning iteration (\d+)/", stdout)]
    assert k == max(logged)  # the last iteration finished is the one saved: nothing lost
    from policies.xadap.training import TrainConfig, latest_runner_checkpoint, train

    assert latest_runner_checkpoint(out / "phase1").name == f"model_{k}.pt"
    logs: list[str] = []
    s = train(TrainConfig(algo="ppo", num_envs=16, iterations=k + 2, compile_sim=False), out, ("1",), resume=True,
              log=logs.append)
    assert f"phase 1: resumed model_{k}.pt at iteration {k + 1}" in logs and s["phase1"]["iterations"] == 1


def test_phase2_interrupt_saves_its_state(tmp_path):
    """A real SIGINT (sent to this process at phase 2's first log line) inside the CLI's signal handling: the
    step in flight ends, adaptation.pt holds it, `Interrupted` says where."""
    pytest.importorskip("rsl_rl")
    from policies.xadap.training import TrainConfig, train

    cfg = TrainConfig(iterations=1, adaptation_steps=400, **SMALL)
    train(cfg, tmp_path, ("1",), log=lambda *a: None)

    def log(msg):
        if msg.startswith("phase 2: step"):
            os.kill(os.getpid(), signal.SIGINT)

    with run_guard.handle_signals(), pytest.raises(run_guard.Interrupted, match=r"phase 2 saved .*step 1 of 400"):
        train(cfg, tmp_path, ("2",), log=log)
    st = torch.load(tmp_path / "phase2" / "adaptation.pt", weights_only=True)
    assert st["step"] == 1 and st["phase1_checkpoint"] == "model_0.pt"
    assert not (tmp_path / "xadap.pt").exists()


# ====================================================================== train/tune_gains.py
TINY_TUNE = ["--controller", "geo", "--iterations", "1", "--eval_every", "1", "--batch", "2", "--heldout_trials",
             "1", "--horizon", "0.3", "--heldout_duration", "0.3", "--trajectory", "circle", "--compare_trials", "0",
             "--no_progress", "--no_compile"]


def test_tune_bad_input(tg, capsys, tmp_path, monkeypatch):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)  # the default --out is a new folder under runs/ here
    (cwd / "neg.json").write_text('{"geo": {"kx": -1}}')
    assert "--init 'neg.json': GeoGains.kx must be" in refused(tg, [*TINY_TUNE, "--init", "neg.json"], capsys)
    assert sorted(p.name for p in cwd.iterdir()) == ["neg.json"]  # runs/<new folder> made and removed
    cwd.joinpath("neg.json").unlink()
    cwd.rmdir()
    cases = [
        (["--budget", "0"], "budget must be > 0"),
        (["--budget", "abc"], "--budget"),
        (["--out", ""], "--out is empty"),
        (["--out", str(tmp_path)], "is a folder"),
        (["--no_tensorboard", "--out", "/proc/nonexistent/g.json"], "cannot write"),
        (["--out", "/proc/nonexistent/g.json"], "cannot write"),
        (["--device", "foo", "--out", str(tmp_path / "g.json")], "--device: invalid device 'foo'"),
    ]
    for argv, words in cases:
        assert words in refused(tg, [*TINY_TUNE, *argv], capsys), argv
    assert list(tmp_path.iterdir()) == []


def test_tune_interrupt_keeps_the_best_gains_so_far(tmp_path):
    from diffquad.optim import gains as tuning

    out = tmp_path / "t" / "gains.json"
    argv = [a for a in TINY_TUNE if a != "--no_progress"]
    argv[argv.index("--iterations") + 1] = "100000"
    p = subprocess.Popen([sys.executable, str(ROOT / "train" / "tune_gains.py"), *argv, "--budget", "none",
                          "--no_tensorboard", "--out", str(out)], cwd=tmp_path, env=ENV, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    seen: list[str] = []
    _wait_for(p, seen, r"\| *[2-9]\d*/100000")  # two iterations done
    _, err = _interrupt(p, seen)
    assert p.returncode == 130 and "Traceback" not in err, err
    (line,) = [ln for ln in err.splitlines() if "interrupted" in ln]
    assert "kept the best gains of" in line and str(out) in line
    best = tuning.parse_gains("geo", str(out))  # the --gains format, every gain
    assert set(best.to_dict()) == set(tuning.gains_class("geo")().to_dict())
    rec = json.loads(out.with_name("gains.tune.json").read_text())
    assert rec["budget"]["stopped"] == "interrupted" and len(rec["history"]) >= 3
    assert not any(p.name.endswith(".lock") for p in out.parent.iterdir())


# ====================================================================== every flag, a bad value
def _bad_value(flag: str, action, tmp: Path) -> list[str]:
    """An out-of-range or wrong-typed value for `action` (argv after the flag)."""
    special = {"--controller": ["nope"], "--out": ["/proc/nonexistent/x"], "--gains": ["nope"],
               "--checkpoint": [str(tmp)], "--device": ["foo"], "--init": ["nope"], "--tune": ["nope"],
               "--export_to": [""], "--seed": ["-1"], "--motor_noise_gain": ["2", "1"]}
    if flag in special:
        return special[flag]
    if action.nargs == 0:
        return []  # a switch: given on its own where it has no effect (see the cases) or with a value below
    if action.choices is not None:
        return ["bogus"]
    if action.type is int:
        return ["-1"]
    return ["nan"]


def _cases():
    """(cli, flag, action) of every option of the three parsers but --help."""
    out = []
    for cli, name, path in (("eval", "faults_eval_run_p", "eval/run.py"), ("xadap", "faults_xadap_p", "train/xadap.py"),
                            ("tune", "faults_tune_gains_p", "train/tune_gains.py")):
        for a in load_script(name, path).build_parser()._actions:
            if a.option_strings and a.dest != "help":
                out.append((cli, a.option_strings[0], a))
    return out


CASES = _cases()
#: a switch's wrong use: with a value, or where it has no effect
SWITCH = {("eval", "--vis"): ["--experiment", "wind", "--when2fail"], ("eval", "--when2fail"): [],
          ("eval", "--delay_margin"): ["--experiment", "wind"], ("eval", "--save_trials"): ["--experiment", "wind",
                                                                                                "--when2fail"],
          ("eval", "--serial"): ["--workers", "3"], ("xadap", "--resume"): ["--out", "/nonexistent-run"],
          ("xadap", "--wind_gusts"): ["--wind_prob", "0"]}


@pytest.mark.parametrize("cli, flag, action", CASES, ids=[f"{c}{f}" for c, f, _ in CASES])
def test_every_flag_refuses_a_bad_value(ev, xa, tg, capsys, tmp_path, monkeypatch, cli, flag, action):
    monkeypatch.chdir(tmp_path)
    mod = {"eval": ev, "xadap": xa, "tune": tg}[cli]
    base = {"eval": ["--controller", "geo", "--num_trials", "1", "--duration", "0.1", "--no_progress"],
            # tiny sizes: a bad value that were accepted would end in seconds (and fail the test), not train
            "xadap": ["--num_envs", "16", "--iterations", "1", "--adaptation_steps", "1", "--adaptation_envs", "8",
                      "--no-compile_sim", "--out", str(tmp_path / "run")], "tune": [*TINY_TUNE, "--out", str(tmp_path / "g.json")]}[cli]
    if flag == "--controller" and cli == "eval":
        base = base[2:]
    if action.nargs == 0:  # a switch: where it has no effect, else with a value
        argv = [*base, *SWITCH[(cli, flag)], flag] if (cli, flag) in SWITCH else [*base, f"{flag}=1"]
    else:
        argv = [*base, flag, *_bad_value(flag, action, tmp_path)]
    line = refused(mod, argv, capsys)
    names = {s.lstrip("-") for s in action.option_strings} | {action.dest}
    assert any(n in line for n in names) or (cli, flag) in SWITCH, line
    assert not (tmp_path / "run").exists() and not (tmp_path / "results").exists()


def test_lock_dies_with_its_process(tmp_path):
    """A folder whose run was killed (SIGKILL: no clean-up at all) can be locked again at once."""
    folder = tmp_path / "o"
    folder.mkdir()
    code = ("import importlib.util as u, time; "  # run_guard alone (no torch import): a fast process
            f"s = u.spec_from_file_location('g', {str(ROOT / 'diffquad' / 'evaluation' / 'run_guard.py')!r}); "
            "g = u.module_from_spec(s); s.loader.exec_module(g); "
            f"g.RunLock({str(folder / run_guard.LOCK_NAME)!r}, 'x').acquire(); print('held', flush=True); "
            "time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=ENV)
    assert p.stdout.readline().strip() == "held"
    with pytest.raises(run_guard.GuardError, match=f"in use by another run \\(pid {p.pid}\\)"):
        run_guard.RunLock(folder / run_guard.LOCK_NAME, "x").acquire()
    p.kill()
    p.wait()
    run_guard.RunLock(folder / run_guard.LOCK_NAME, "x").acquire().release()


def test_tune_partial_init_file_starts_from_the_setting_gain_set(tmp_path):
    from diffquad.control.registry import info
    from diffquad.optim.tune import TuneOptions, initial_gains

    f = tmp_path / "init.json"
    f.write_text(json.dumps({"geo": {"kx": [9.0, 9.0, 9.0]}}))
    gains, source = initial_gains(TuneOptions.create("geo", init=str(f)))  # default setting: paper
    assert gains.kx.tolist() == [9.0, 9.0, 9.0] and "on gain set 'paper'" in source
    assert gains.kv.tolist() == pytest.approx(info("geo").gain_set("paper")["kv"])
