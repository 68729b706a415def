"""bench/wind_walltime.py: it reads the timers `eval/run.py` prints (checked on a real tiny run's stderr, in
process) and refuses flags that cannot work. Its full runs take minutes (a cold artifact build)."""

import pytest
from cli_scripts import load_script


@pytest.fixture(scope="module")
def bench():
    return load_script("wind_walltime", "bench/wind_walltime.py")


def test_it_reads_the_timers_the_command_prints(bench, capsys, tmp_path):
    cli = load_script("eval_run_for_bench", "eval/run.py")
    assert cli.main(["--controller", "geo", "--experiment", "wind", "--trajectory", "circle", "--num_trials", "2",
                     "--duration", "0.3", "--no_progress", "--timings", "--out", str(tmp_path / "o")]) == 0
    got = bench.own_timers(capsys.readouterr().err)
    assert got["own"] is not None and got["total"] is not None
    assert list(got["phases"]) == ["imports", "setup", "trials", "flight", "scoring", "writing", "process"]
    assert all(v >= 0 for v in got["phases"].values())
    assert bench.own_timers("no timers") == {"own": None, "total": None, "phases": {}}


@pytest.mark.parametrize("argv, msg", [(["--no_cold"], "--no_cold needs --cache"), (["--warm", "-1"], "--warm"),
                                       (["--baseline", "/nonexistent"], "not a checkout")])
def test_flags_that_cannot_work_exit_2(bench, capsys, argv, msg):
    with pytest.raises(SystemExit) as e:
        bench.main(argv)
    assert e.value.code == 2 and msg in capsys.readouterr().err
