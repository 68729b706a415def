"""Evaluate quadrotor controllers: `python eval/run.py --controller geo geo-a --experiment wind [...]`.

Three modes (see docs/eval.md):
  normal      paired trials of one experiment: a table, summary.json, trials.csv (+ --vis: rollout plot)
  --when2fail raise the disturbance intensity until a controller's success rate drops below the threshold:
              when2fail.json, when2fail_trials.csv, when2fail_<experiment>.png
  --delay_margin  the largest control delay each controller survives on five trajectories:
              delay_margin.json, delay_margin.csv, delay_margin.png, delay_traces_<controller>.png
Results go to --out (default: results/<timestamp>_<experiment> under the current directory), a folder the run
owns (locked while it runs; a folder holding another run's files is refused). Bad input exits with status 2
and one line saying what is allowed; Ctrl-C / SIGTERM exit 130 keeping what was finished (when2fail: the
intensities flown). `--setting` (default "paper", the paper code's setup; "clean": this project's) supplies
every value a flag leaves unset (`diffquad.evaluation.resolve`).
"""

from __future__ import annotations

import argparse
import atexit
import os
import re
import sys
import time
from datetime import datetime
from pathlib import Path

# A separate, explicit CLI: `eval/` is not a package, everything it needs is installed (`pip install -e .`).
import torch

from diffquad.control import registry
from diffquad.core.vehicles import VEHICLES
from diffquad.evaluation import harness, results, run_guard
from diffquad.evaluation.config import check_float, check_max_tilt
from diffquad.evaluation.resolve import Overrides, RunConfig, recorded_gains, resolve
from diffquad.evaluation.settings import DEFAULT_SETTING, SETTINGS, get_setting
from diffquad.scenarios import INTENSITY, SCENARIO_CLASSES, SCENARIOS, make_scenario, when2fail_defaults
from diffquad.trajectories import TRAJECTORIES

EXPERIMENTS = tuple(SCENARIOS)


def scenario_flags() -> dict[str, tuple[str, object]]:
    """CLI flag → (scenario name, `CliOption`) of every scenario's own options."""
    return {o.flag: (name, o) for name, cls in SCENARIO_CLASSES.items() for o in cls.cli_options}


#: the control period of every evaluation run (s)
DT = Overrides.dt
#: --max_delay when not given (s)
MAX_DELAY = 0.5
#: longest --duration (s): ten minutes of flight per trial, 120× the paper's 5-s trials; bounds the work of a run
#: whose trials are not recorded (when2fail, delay margin), which the memory check cannot see
MAX_DURATION = 600.0
#: memory of one simulated env per controller, excluding recordings (bytes; measured: geo + l1geo stacked,
#: 2000 → 20000 trials of 0.5 s, peak RSS 318 → 850 MB, ≈ 15 KB per env and controller; rounded up)
BYTES_PER_ENV = 16 * 1024
#: memory of one recorded period of one env (bytes): 29 float32 (`results.NPZ_FIELDS`) and two copies
BYTES_PER_RECORDED_STEP = 3 * 29 * 4


def build_parser() -> argparse.ArgumentParser:
    p = run_guard.OneLineParser(
        prog="eval/run.py",
        description="Evaluate robust/adaptive quadrotor controllers in the diffquad simulator.",
        formatter_class=run_guard.DefaultsHelpFormatter,
    )
    p.add_argument("--controller", nargs="+", required=True, metavar="NAME",
                   help="controller name(s), or 'all' for every available controller")
    p.add_argument("--setting", choices=tuple(SETTINGS), default=None,
                   help=f"named evaluation setting supplying every unset value (default: {DEFAULT_SETTING})")
    p.add_argument("--experiment", choices=EXPERIMENTS, default=None,
                   help="disturbance scenario (default: no)")
    for flag, (_, o) in scenario_flags().items():
        p.add_argument(flag, type=o.type, choices=o.choices, default=None, metavar=o.metavar, help=o.help)
    p.add_argument("--trajectory", choices=TRAJECTORIES, default=None,
                   help="reference trajectory (default and 'random': the setting's sampler)")
    p.add_argument("--num_trials", type=int, default=Overrides.num_trials, help="trials per controller (one batch)")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the trials (same seed: identical results; default: the setting's, 42)")
    p.add_argument("--intensity", type=float, default=None,
                   help="run the normal mode at this when2fail intensity instead of the normal-mode ranges")
    p.add_argument("--duration", type=float, default=Overrides.duration, help="trial length (s)")
    p.add_argument("--motor_noise", type=float, default=None, metavar="RAD_S",
                   help="std of Gaussian noise added to the rotor speeds every period (default: the setting's)")
    _add_mode_flags(p)
    _add_output_flags(p)
    return p


def _add_mode_flags(p: argparse.ArgumentParser) -> None:
    """--when2fail, --delay_margin, --worst_case and their values."""
    p.add_argument("--when2fail", action="store_true", help="stress test: sweep the disturbance intensity")
    p.add_argument("--max_intensity", type=float, default=None,
                   help="largest when2fail intensity (default per experiment, e.g. wind 5 m/s)")
    p.add_argument("--intensity_step", type=float, default=None, help="when2fail intensity step")
    p.add_argument("--fail_threshold", type=float, default=None,
                   help="when2fail stops a controller once its success rate is below this (default: the "
                        "setting's; paper: at 0 %%)")
    p.add_argument("--delay_margin", action="store_true", help="find each controller's delay margin")
    p.add_argument("--max_delay", type=float, default=None, help=f"largest delay tried (s; default {MAX_DELAY})")
    p.add_argument("--e_th", type=float, default=None, help="delay-margin error threshold (m; default: setting's)")
    p.add_argument("--max_tilt", type=float, default=None, metavar="DEG", help="delay margin: a delay also "
                   "fails where its flight tilts the vehicle beyond DEG degrees (default: the position error alone)")
    p.add_argument("--worst_case", action="store_true",
                   help="search every trial's worst disturbance within the budget --intensity (force, torque, "
                        "wind, payload, rotoreff, uncertainty): worst_case.json, worst_case_<experiment>.png")
    p.add_argument("--worst_case_objective", choices=("rmse", "max"), default=None,
                   help="what the worst-case search maximises: position RMSE (default) or max error")
    p.add_argument("--worst_case_iterations", type=int, default=None, metavar="N",
                   help="worst-case search iterations (default: 3 for force, else 5: diffquad.optim.adversary.ITERATIONS)")


def _add_output_flags(p: argparse.ArgumentParser) -> None:
    """Vehicles, device, processes, gains, output files and the learned controllers' checkpoint."""
    p.add_argument("--vis", action="store_true", help="plot one rollout (trial 0) of every controller")
    p.add_argument("--vehicle", choices=VEHICLES, default=None, help="vehicle preset (default: the setting's)")
    p.add_argument("--reference_vehicle", choices=VEHICLES, default=None,
                   help="preset the controllers are built on (default: --vehicle if given, else the setting's)")
    p.add_argument("--device", default=Overrides.device, help="torch device: cpu, cuda, cuda:1, …")
    p.add_argument("--workers", type=int, default=Overrides.workers,
                   help="worker processes for controllers that support it (e.g. MPC)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: 1 unless OMP_NUM_THREADS is set; small batches run "
                        "fastest on one thread)")
    p.add_argument("--out", default=None, help="output folder (default: results/<timestamp>_<experiment>)")
    p.add_argument("--gains", default=None, metavar="NAME|FILE.json",
                   help='a built-in gain set (default, paper) or a file {"geo": {...}, "l1geo": {...}} '
                        "(default: the setting's set)")
    p.add_argument("--save_trials", action="store_true",
                   help="also write every trial's time series to trials.npz (normal mode, --delay_margin)")
    p.add_argument("--serial", action="store_true",
                   help="fly the controllers one after another (no stacked batch, no worker processes)")
    p.add_argument("--compile", nargs="?", const=True, default=False, choices=(True, "aoti"), metavar="aoti",
                   help="fly through the compiled closed loop: --compile alone, torch.compile (the first run of a "
                        "batch size compiles for minutes, later runs load inductor's cache but trace again); "
                        "--compile aoti, each period as one AOTInductor graph built on first use and loaded "
                        "from $DIFFQUAD_CACHE (default ~/.cache/diffquad) by later runs (docs/benchmarks.md)")
    p.add_argument("--no_progress", action="store_true", help="no progress bar")
    p.add_argument("--timings", action="store_true", help="print the wall time of the run's phases on stderr: "
                   "'timing PHASE S s', imports (since the process start), setup, trials, flight, scoring, writing")
    p.add_argument("--checkpoint", default=None, metavar="FILE",
                   help="policy file of the learned controller(s) (e.g. xadap) instead of the shipped one")


# ---------------------------------------------------------------------- input checks (all → parser.error)
def resolve_controllers(parser, names: list[str]) -> list[str]:
    if "all" in names:
        available = registry.available_controllers()
        if not available:
            parser.error("--controller all: no controller is available")
        return available
    # imports the named controllers only (all of them: casadi, MPC code generation, learned policies, ≈ 1 s)
    registered, available = registry.registered(), lambda: ", ".join(registry.available_controllers())
    out = []
    for n in names:
        if n not in registered:
            parser.error(f"unknown controller {n!r}; allowed: {available()} (or 'all')")
        try:
            registry.controller_class(n)
        except ImportError as e:
            parser.error(f"controller {n!r} is not available here ({e}); available: {available()}")
        if n not in out:
            out.append(n)
    return out


def check_args(parser, a) -> None:
    if a.when2fail and a.delay_margin:
        parser.error("--when2fail and --delay_margin are separate modes: choose one")
    if a.workers < 1:
        parser.error(f"--workers must be ≥ 1, got {a.workers}")
    if a.threads is not None and not 1 <= a.threads <= (os.cpu_count() or 1):
        parser.error(f"--threads must be from 1 to this machine's {os.cpu_count() or 1} cores, got {a.threads}")
    exp = a.experiment or "no"
    for flag, (name, o) in scenario_flags().items():
        if getattr(a, o.flag.lstrip("-")) is not None and exp != name:
            hint = " (for a delay sweep use --delay_margin)" if flag == "--delay" else ""
            parser.error(f"{flag} only applies to --experiment {name}{hint}")
    if a.delay_margin and exp not in ("no", "latency"):
        parser.error("--delay_margin flies the nominal vehicle without other disturbances; drop --experiment "
                     f"{exp} (or use 'no')")
    if a.intensity is not None and (a.when2fail or a.delay_margin):
        parser.error("--intensity is for a single run; --when2fail sweeps intensities itself")
    if a.save_trials and a.when2fail:
        parser.error("--save_trials writes the trials of the normal mode or of --delay_margin, not of --when2fail")
    if a.intensity is not None and exp == "no":
        parser.error("--intensity has no effect with --experiment no (no disturbance to scale); choose an "
                     f"experiment: {', '.join(e for e in EXPERIMENTS if e != 'no')}")
    if a.when2fail and exp == "no":
        parser.error("--when2fail sweeps a disturbance's intensity: choose an --experiment "
                     f"({', '.join(e for e in EXPERIMENTS if e != 'no')})")
    for mode, flags in (("when2fail", ("max_intensity", "intensity_step", "fail_threshold")),
                        ("delay_margin", ("max_delay", "e_th", "max_tilt"))):
        for flag in (f for f in flags if getattr(a, f) is not None and not getattr(a, mode)):
            parser.error(f"--{flag} only applies to --{mode}")
    if a.vis and (a.when2fail or a.delay_margin):
        parser.error("--vis plots a normal-mode rollout; --when2fail and --delay_margin draw their own figures")
    if a.trajectory is not None and a.delay_margin:
        parser.error("--trajectory has no effect with --delay_margin (it flies its own five trajectories)")
    if a.serial and a.workers != 1:
        parser.error("--workers has no effect with --serial (no worker processes)")
    if not (a.duration == a.duration and a.duration >= DT):  # NaN fails too
        parser.error(f"--duration must be at least one control period ({DT:g} s), got {a.duration:g}")
    if a.duration > MAX_DURATION:
        parser.error(f"--duration must be at most {MAX_DURATION:g} s (MAX_DURATION: a trial of the paper lasts 5 s), "
                     f"got {a.duration:g}")
    check_worst_case_args(parser, a)
    if a.out is not None:
        try:
            run_guard.probe_writable(a.out, "--out")
        except run_guard.GuardError as e:
            parser.error(str(e))


def check_worst_case_args(parser, a) -> None:
    """--worst_case: one budget (--intensity, default the experiment's `DEFAULT_BUDGET`) in its own mode."""
    if not a.worst_case:
        for flag in ("worst_case_objective", "worst_case_iterations"):
            if getattr(a, flag) is not None:
                parser.error(f"--{flag} only applies to --worst_case")
        return
    from diffquad.optim import adversary

    for flag, on in (("--when2fail", a.when2fail), ("--delay_margin", a.delay_margin),
                     ("--save_trials", a.save_trials), ("--vis", a.vis)):
        if on:
            parser.error(f"--worst_case writes worst_case.json and its figure; {flag} is another mode: choose one")
    try:
        a.intensity = adversary.check_budget(a.experiment or "no", a.intensity)
    except harness.InputError as e:
        parser.error(f"--worst_case: {e}")
    if a.worst_case_iterations is not None and a.worst_case_iterations < 1:
        parser.error(f"--worst_case_iterations must be an integer ≥ 1, got {a.worst_case_iterations}")


def check_memory(parser, a, n_controllers: int, device) -> None:
    """Refuse a CPU run whose batch could not fit in the memory available now (a rough lower bound:
    `BYTES_PER_ENV`, plus `BYTES_PER_RECORDED_STEP` per period where trials are recorded)."""
    free = run_guard.available_memory()
    if free is None or device.type != "cpu":
        return
    if a.delay_margin:
        max_delay = MAX_DELAY if a.max_delay is None else a.max_delay
        envs, what = (int(max_delay / DT) + 1) * len(harness.DELAY_TRAJECTORIES), f"--max_delay {max_delay:g}"
    else:
        envs, what = a.num_trials, f"--num_trials {a.num_trials}"
    keep = (a.vis or a.save_trials) and not a.when2fail
    per_env = BYTES_PER_ENV + (BYTES_PER_RECORDED_STEP * (int(a.duration / DT) + 1) if keep else 0)
    need = envs * n_controllers * per_env
    if need > free:
        rec = f", recording {int(a.duration / DT) + 1} periods each" if keep else ""
        parser.error(f"{what}: {envs} envs × {n_controllers} controller(s){rec} need about {need / 2**30:.3g} GiB; "
                     f"{free / 2**30:.3g} GiB of memory is available: lower {what.split()[0]}"
                     + (" or --duration" if keep else ""))


def scenario_options(a) -> dict:
    """Config fields of the chosen experiment set by its own flags."""
    cls = SCENARIO_CLASSES[a.experiment or "no"]
    vals = {o.field: getattr(a, o.flag.lstrip("-")) for o in cls.cli_options}
    return {k: v for k, v in vals.items() if v is not None}


def overrides(a, device) -> Overrides:
    """The values the flags set over the setting (None: unset)."""
    return Overrides(experiment=a.experiment, trajectory=a.trajectory, vehicle=a.vehicle,
                     reference_vehicle=a.reference_vehicle, motor_noise=a.motor_noise, gains=a.gains, seed=a.seed,
                     fail_threshold=a.fail_threshold, max_intensity=a.max_intensity,
                     intensity_step=a.intensity_step, e_th=a.e_th, stack=not a.serial,
                     workers=1 if a.serial else a.workers, num_trials=a.num_trials, intensity=a.intensity,
                     duration=a.duration, device=device, compile=a.compile, scenario_options=scenario_options(a),
                     run_mode="delay_margin" if a.delay_margin else "when2fail" if a.when2fail else "normal")


def check_run(parser, a, cfg: RunConfig) -> None:
    """The sweep values of the chosen mode and the scenario options of the record `cfg`, checked with the
    harness's own rules before any controller is built. Errors name the flag."""
    exp = cfg.experiment
    try:
        scenario = make_scenario(exp, **cfg.scenario_options)
        if a.when2fail:
            sweep(cfg)
            if cfg.fail_threshold > 1:
                raise harness.InputError(f"--fail_threshold is a success rate in [0, 1], got {cfg.fail_threshold}")
        if a.delay_margin:
            check_float("max_delay", MAX_DELAY if a.max_delay is None else a.max_delay)
            check_max_tilt(a.max_tilt)
    except ValueError as e:  # InputError, or a scenario option's own rule
        msg = re.sub(r"^([a-z_]+) must", r"--\1 must", str(e))
        for o in SCENARIO_CLASSES[exp].cli_options:
            msg = msg.replace(f"{SCENARIO_CLASSES[exp].config_cls.__name__}.{o.field}", o.flag)
        parser.error(msg)
    try:
        scenario.check_intensity(a.intensity)
    except ValueError as e:
        parser.error(f"--intensity must be valid for --experiment {exp}: {e}")


def sweep(cfg: RunConfig) -> list[float]:
    """The when2fail intensities of the run (see `harness.sweep_intensities`)."""
    return harness.sweep_intensities(cfg.experiment, cfg.max_intensity, cfg.intensity_step, **cfg.scenario_options)


def make_factories(parser, r: RunConfig, checkpoint: str | None = None) -> tuple[dict, dict[str, dict]]:
    """name → zero-argument factory; builds each controller once now so bad gains or a bad checkpoint fail
    before any flight. `checkpoint` goes to the learned controllers (classes with `accepts_checkpoint`);
    without one → exit 2. Controllers, gains, constructor options, dt and device come from the record `r`. Returns the
    factories and every gain of each built controller (its gains class's fields), for the run record."""
    reg, names = registry, r.controllers
    factories, used_gains = {}, {n: dict(g) for n, g in r.gains.items()}
    learned = [n for n in names if reg.info(n).accepts_checkpoint]
    if checkpoint is not None and not learned:
        parser.error(f"--checkpoint needs a learned controller (one of: {', '.join(reg.learned_controllers())}); "
                     f"got --controller {' '.join(names)}")
    for n in names:
        kw = dict(gains=r.gains.get(n) or None, dt=r.dt, device=r.device, dtype=r.dtype, workers=r.workers,
                  **r.controller_options.get(n, {}))
        if checkpoint is not None and n in learned:
            kw["checkpoint"] = checkpoint
        try:
            ctrl = reg.make_controller(n, **kw)
        except (ValueError, TypeError, KeyError) as e:
            if n in learned:
                where = f"--checkpoint {checkpoint!r}" if checkpoint is not None else f"controller {n!r}"
                parser.error(f"{where}: {e}")
            parser.error(f"controller {n!r}: cannot build it with the gains of {r.gains_source!r}: {e}")
        used = getattr(ctrl, "gains", None)
        cls = getattr(type(ctrl), "gains_class", None)
        if used is None and cls is not None:
            used = cls()
        if used is not None and hasattr(used, "to_dict"):
            used_gains[n] = recorded_gains(used.to_dict())
        close = getattr(ctrl, "close", None)
        if callable(close):
            close()
        factories[n] = lambda kw=kw, n=n: reg.make_controller(n, **kw)
    return factories, used_gains


def output_dir(a, label: str) -> tuple[Path, run_guard.RunLock, bool]:
    """The results folder, its lock (held until the process ends) and whether this run created it. `--out`
    must be new or empty (`run_guard.claim_folder`); the default is a fresh results/<timestamp>_<label>."""
    if a.out is not None:
        lock, created = run_guard.claim_folder(a.out, "--out")
        return Path(a.out), lock, created
    base = Path.cwd() / "results"
    run_guard.probe_writable(base, "the default results folder")
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    for i in range(1000):
        out = base / (f"{stamp}_{label}" + (f"_{i}" if i else ""))
        try:
            out.mkdir(parents=True, exist_ok=False)
        except FileExistsError:
            continue
        lock, _ = run_guard.claim_folder(out, "the results folder")
        return out, lock, True
    raise ValueError(f"cannot create a new results folder under {base}")


# ---------------------------------------------------------------------- modes
def run_normal(a, factories, cfg: RunConfig, out: Path, progress: bool) -> list[Path]:
    res = harness.evaluate(factories, cfg, progress=progress, keep_recordings=a.vis or a.save_trials)
    t0 = time.perf_counter()
    print(results.format_summary(res))
    paths = results.write_summary(out, res, extra=cfg.record())
    if a.save_trials:
        paths.append(results.write_trials_npz(out, {n: c.recording for n, c in res.controllers.items()}))
    if a.vis:
        from diffquad.evaluation import plots

        paths += plots.plot_rollout(res, out)
    print(f"({res.wall_s:.1f} s)", file=sys.stderr)
    for name, s in {**res.phases, "writing": time.perf_counter() - t0}.items():
        _timing(a, name, s)
    return paths


def _timing(a, name: str, seconds: float | None) -> None:
    if a.timings and seconds is not None:  # --timings
        print(f"timing {name} {seconds:.3f} s", file=sys.stderr)


def exit_now(code: int) -> None:
    """`os._exit(code)`, artifacts released, output flushed, atexit run: skips torch's teardown (≈ 0.7 s CPU)."""
    if "diffquad.evaluation.artifact" in sys.modules:
        sys.modules["diffquad.evaluation.artifact"]._loaded.clear()
    for finish in (sys.stdout.flush, sys.stderr.flush, atexit._run_exitfuncs):
        finish()
    os._exit(code)


def run_when2fail(a, factories, cfg: RunConfig, out: Path, progress: bool) -> list[Path]:
    exp = cfg.experiment
    ok = sweep(cfg)
    d_max, d_step = when2fail_defaults(exp)
    grid = harness.intensity_grid(d_max if cfg.max_intensity is None else cfg.max_intensity,
                                  d_step if cfg.intensity_step is None else cfg.intensity_step)
    if len(ok) < len(grid):
        print(f"note: {exp} intensities must satisfy {INTENSITY[exp].allowed()}; sweeping up to {ok[-1]:g}",
              file=sys.stderr)
    res = harness.when2fail(factories, cfg, progress=progress)  # the sweep's conventions are the record's
    print(results.format_when2fail(res))
    from diffquad.evaluation import plots

    paths = results.write_when2fail(out, res, extra=cfg.record())
    if res.intensities:
        paths += plots.plot_when2fail(res, out)
    print(f"({res.wall_s:.1f} s)", file=sys.stderr)
    if res.interrupted:
        raise run_guard.Interrupted(f"kept the {len(res.intensities)} intensities flown "
                                    f"({', '.join(f'{x:g}' for x in res.intensities) or 'none'}) in "
                                    f"{out / 'when2fail.json'} (\"partial\": true)")
    return paths


def run_worst_case(a, factories, cfg: RunConfig, out: Path, progress: bool) -> list[Path]:
    from diffquad.optim import adversary, adversary_report

    kw = {} if a.worst_case_iterations is None else {"iterations": a.worst_case_iterations}
    wc = adversary.WorstCaseConfig(intensity=a.intensity, objective=a.worst_case_objective or "rmse", **kw)
    res = adversary.worst_case(factories, cfg, worst=wc)
    print(adversary_report.format_worst_case(res))
    paths = adversary_report.write_worst_case(out, res, extra=cfg.record())
    print(f"({res.wall_s:.1f} s)", file=sys.stderr)
    return paths


def run_delay_margin(a, factories, cfg: RunConfig, out: Path, progress: bool) -> list[Path]:
    res = harness.delay_margin(factories, cfg, max_delay=MAX_DELAY if a.max_delay is None else a.max_delay,
                               max_tilt=a.max_tilt, progress=progress)  # e_th, hover offset, circle ramp: the record's
    print(results.format_delay_margin(res))
    from diffquad.evaluation import plots

    paths = results.write_delay_margin(out, res, extra=cfg.record()) + plots.plot_delay_margin(res, out)
    if a.save_trials:
        paths.append(results.write_trials_npz(out, {f"{n}/{t}": rec for n, per in res.recordings.items()
                                                    for t, rec in per.items()}))
    print(f"({res.wall_s:.1f} s)", file=sys.stderr)
    return paths


@run_guard.cli_main("eval/run.py")
def main(argv: list[str] | None = None) -> int:
    started, t_main = run_guard.since_process_start(), time.perf_counter()
    parser = build_parser()
    a = parser.parse_args(argv)
    _timing(a, "imports", started)
    check_args(parser, a)
    if a.threads is not None or "OMP_NUM_THREADS" not in os.environ:  # default 1 (docs/benchmarks.md)
        torch.set_num_threads(a.threads or 1)
    try:
        device = run_guard.check_device(a.device)
    except run_guard.GuardError as e:
        parser.error(str(e))
    names = resolve_controllers(parser, a.controller)
    setting = get_setting(a.setting)
    try:
        cfg = resolve(setting, names, overrides(a, device))
    except harness.InputError as e:
        parser.error(re.sub(r"^([a-z_]+) must", r"--\1 must", str(e)))
    print(f"setting {setting.name!r}: vehicle {cfg.vehicle}, gains {cfg.gains_source}, trajectory {cfg.trajectory}, "
          f"motor noise {cfg.motor_noise:g} rad/s, seed {cfg.seed}", file=sys.stderr)
    check_run(parser, a, cfg)
    check_memory(parser, a, len(names), device)
    factories, used_gains = make_factories(parser, cfg, checkpoint=a.checkpoint)
    cfg = cfg.replace(gains=used_gains)
    label = ("delay_margin" if a.delay_margin else f"{a.experiment}_worst_case" if a.worst_case
             else (a.experiment or "no") + ("_when2fail" if a.when2fail else ""))
    progress = not a.no_progress
    t0 = time.perf_counter()
    try:
        out, lock, created = output_dir(a, label)
    except (ValueError, OSError) as e:
        parser.error(str(e) if isinstance(e, run_guard.GuardError) else f"--out: {e}")
    mode = (run_worst_case if a.worst_case else run_delay_margin if a.delay_margin else run_when2fail if a.when2fail
            else run_normal)
    _timing(a, "setup", time.perf_counter() - t_main)
    try:
        with run_guard.handle_signals():
            paths = mode(a, factories, cfg, out, progress)
    except harness.InputError as e:  # input the checks above could not see (e.g. infeasible trajectory limits)
        if created:
            run_guard.remove_if_empty(out, lock)
        parser.error(str(e))
    except KeyboardInterrupt as e:
        if created and run_guard.remove_if_empty(out, lock):
            return run_guard.exit_interrupted(parser.prog, e, f"nothing was finished; removed {out}")
        files = run_guard.folder_files(out)
        return run_guard.exit_interrupted(parser.prog, e, f"stopped while writing {', '.join(files)} into {out} "
                                          "(incomplete)" if files else f"nothing was finished; nothing written "
                                          f"into {out}")
    print(f"results in {out}:", ", ".join(p.name for p in paths))
    print(f"total {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    _timing(a, "process", None if started is None else started + time.perf_counter() - t_main)
    lock.release()
    return 0


if __name__ == "__main__":
    exit_now(main())
