"""Wall time of the wind command through the cached artifact: one cold run and N warm runs per setting.

    python bench/wind_walltime.py                        # fresh cache: 1 cold + 5 warm, paper and clean
    python bench/wind_walltime.py --cache DIR --no_cold  # warm runs only, on an artifact already in DIR
    python bench/wind_walltime.py --baseline OTHER_CHECKOUT --cache DIR
                                                         # alternate each run with the same command of another
                                                         # checkout of this repository (before/after tables)

Each run is a new process, `python eval/run.py --setting S --controller geo geo-a l1geo indi-a --experiment wind
--num_trials 1000 --compile aoti --out TMP` (plus `--extra` flags; the progress bar on and the thread count
the command's default, as a user runs it), with `DIFFQUAD_CACHE` set to `--cache` (default: a new empty folder,
so the first run builds the artifact: the cold time). Reported per run: wall time of the whole process (torch
import included), its CPU time (user + system of the child), the command's own timers from its stderr (`(… s)`:
sampling, flying and scoring; `total … s`: from the results folder to the end) and, for this checkout, the
phases it prints with `--timings` (a baseline checkout may not have the flag). Every warm run's summary.json metrics must equal the first
run's of its checkout (else the script exits 1). Prints a markdown table and the medians of the warm runs.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
COMMAND = ["eval/run.py", "--controller", "geo", "geo-a", "l1geo", "indi-a", "--experiment", "wind",
           "--num_trials", "1000", "--compile", "aoti"]
METRICS = ("pos_rmse_mean", "pos_rmse_std", "heading_err_mean_deg", "heading_err_std_deg", "success_rate")


def run_once(repo: Path, setting: str, cache: Path, out: Path, extra: list[str], timings: bool) -> dict:
    """One process of the command in checkout `repo` → wall, CPU, own timers, phases, metrics."""
    env = dict(os.environ, DIFFQUAD_CACHE=str(cache), PYTHONPATH=str(repo))
    env.pop("OMP_NUM_THREADS", None)  # the command's own thread default (threads: --extra --threads N)
    cmd = [sys.executable, *COMMAND, "--setting", setting, "--out", str(out), *extra]
    if timings:
        cmd.append("--timings")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {p.returncode}:\n{p.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    summary = json.loads((out / "summary.json").read_text())
    metrics = {n: [c[m] for m in METRICS] for n, c in summary["controllers"].items()}
    return {"wall": wall, "cpu": cpu, **own_timers(p.stderr), "metrics": metrics, "load": os.getloadavg()[0]}


def own_timers(stderr: str) -> dict:
    """The command's own timers in its stderr: `(… s)` → own, `total … s` → total (None where absent), the
    `--timings` lines → phases."""
    own = re.findall(r"^\(([\d.]+) s\)$", stderr, re.MULTILINE)
    total = re.findall(r"^total ([\d.]+) s$", stderr, re.MULTILINE)
    phases = re.findall(r"^timing ([\w-]+) ([\d.]+) s$", stderr, re.MULTILINE)
    return {"own": float(own[-1]) if own else None, "total": float(total[-1]) if total else None,
            "phases": {k: float(v) for k, v in phases}}


def _row(label: str, setting: str, kind: str, r: dict) -> str:
    phases = ", ".join(f"{k} {v:.2f}" for k, v in r["phases"].items()) or "–"
    own, total = ("–" if r[k] is None else f"{r[k]:.2f}" for k in ("own", "total"))
    return (f"| {label} | {setting} | {kind} | {r['wall']:.2f} | {r['cpu']:.2f} | {own} | {total} | "
            f"{r['load']:.1f} | {phases} |")


def bench(args) -> int:
    """Run the cold and warm runs of every setting (alternating the checkouts), print the table."""
    checkouts = [("this", REPO)] + ([("baseline", Path(args.baseline).resolve())] if args.baseline else [])
    scratch = Path(tempfile.mkdtemp(prefix="wind_walltime_"))
    cache = Path(args.cache) if args.cache else scratch / "cache"
    print("| checkout | setting | run | wall s | CPU s | own `(… s)` | own `total` | load | phases (s) |")
    print("|---|---|---|---:|---:|---:|---:|---:|---|")
    results: dict[tuple[str, str], list[dict]] = {}
    bad = 0
    for setting in args.settings:
        runs = ([("cold", 0)] if not args.no_cold else []) + [("warm", i + 1) for i in range(args.warm)]
        for kind, i in runs:
            for label, repo in checkouts:
                out = scratch / f"{label}_{setting}_{i}"
                r = run_once(repo, setting, cache, out, args.extra, timings=label == "this")
                print(_row(label, setting, kind, r), flush=True)
                first = results.setdefault((label, setting), [])
                if first and r["metrics"] != first[0]["metrics"]:
                    print(f"  metrics of {label} {setting} run {i} differ from its first run", flush=True)
                    bad += 1
                first.append(dict(r, kind=kind))
    _medians(results)
    return 1 if bad else 0


def _medians(results: dict) -> None:
    print()
    for (label, setting), runs in results.items():
        warm = [r for r in runs if r["kind"] == "warm"]
        if warm:
            walls = ", ".join(f"{r['wall']:.2f}" for r in warm)
            print(f"{label} {setting}: warm median wall {statistics.median(r['wall'] for r in warm):.2f} s "
                  f"(of {len(warm)}: {walls}), CPU "
                  f"{statistics.median(r['cpu'] for r in warm):.2f} s, own total "
                  f"{statistics.median(r['total'] or 0.0 for r in warm):.2f} s")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--settings", nargs="+", default=["paper", "clean"], choices=("paper", "clean"))
    p.add_argument("--warm", type=int, default=5, help="warm runs per setting (and checkout)")
    p.add_argument("--cache", default=None, help="DIFFQUAD_CACHE of the runs (default: a new empty folder)")
    p.add_argument("--no_cold", action="store_true", help="no cold run (the artifact is already in --cache)")
    p.add_argument("--baseline", default=None, metavar="DIR", help="another checkout to alternate with")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="further flags of eval/run.py")
    args = p.parse_args(argv)
    if args.warm < 0:
        p.error(f"--warm must be ≥ 0, got {args.warm}")
    if args.no_cold and not args.cache:
        p.error("--no_cold needs --cache (the folder holding the built artifacts)")
    if args.baseline and not (Path(args.baseline) / "eval" / "run.py").is_file():
        p.error(f"--baseline {args.baseline!r} is not a checkout of this repository (no eval/run.py)")
    return bench(args)


if __name__ == "__main__":
    sys.exit(main())
