"""Evaluate quadrotor controllers: `python eval/run.py --controller geo geo-a --experiment wind [...]`.

Three modes (see docs/eval.md):
  normal      paired trials of one experiment: a table, summary.json, trials.csv (+ --vis: rollout plot)
  --when2fail raise the disturbance intensity until a controller's success rate drops below the threshold:
              when2fail.json, when2fail_trials.csv, when2fail_<experiment>.png
  --delay_margin  the largest control delay each controller survives on five trajectories:
              delay_margin.json, delay_margin.csv, delay_margin.png, delay_traces_<controller>.png
Results go to --out (default: results/<timestamp>_<experiment> under the current directory). Bad input exits
with status 2 and a message saying what is allowed. `--setting` (default "paper", the paper code's setup;
"clean": this project's) supplies every value a flag leaves unset (`diffquad.evaluation.resolve`).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from datetime import datetime
from pathlib import Path

# A separate, explicit CLI: `eval/` is not a package, everything it needs is installed (`pip install -e .`).
import torch

from diffquad.core.vehicles import VEHICLES
from diffquad.evaluation import harness, results
from diffquad.evaluation.config import RunConfig, check_float
from diffquad.evaluation.resolve import Resolved, ResolveError, resolve
from diffquad.evaluation.settings import DEFAULT_SETTING, SETTINGS, get_setting
from diffquad.scenarios import INTENSITY, SCENARIO_CLASSES, SCENARIOS, make_scenario, when2fail_defaults
from diffquad.trajectories import TRAJECTORIES

EXPERIMENTS = tuple(SCENARIOS)


def scenario_flags() -> dict[str, tuple[str, object]]:
    """CLI flag → (scenario name, `CliOption`) of every scenario's own options."""
    return {o.flag: (name, o) for name, cls in SCENARIO_CLASSES.items() for o in cls.cli_options}


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows a flag's default, except an unset one (None: the setting decides, and the help text says so)."""

    def _get_help_string(self, action):
        if action.default is None:
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="eval/run.py",
        description="Evaluate robust/adaptive quadrotor controllers in the diffquad simulator.",
        formatter_class=_HelpFormatter,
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
    p.add_argument("--num_trials", type=int, default=100, help="trials per controller (one batch)")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the trials (same seed: identical results; default: the setting's, 42)")
    p.add_argument("--intensity", type=float, default=None,
                   help="run the normal mode at this when2fail intensity instead of the normal-mode ranges")
    p.add_argument("--duration", type=float, default=5.0, help="trial length (s)")
    p.add_argument("--motor_noise", type=float, default=None, metavar="RAD_S",
                   help="std of Gaussian noise added to the rotor speeds every period (default: the setting's)")
    p.add_argument("--vis", action="store_true", help="plot one rollout (trial 0) of every controller")
    p.add_argument("--when2fail", action="store_true", help="stress test: sweep the disturbance intensity")
    p.add_argument("--max_intensity", type=float, default=None,
                   help="largest when2fail intensity (default per experiment, e.g. wind 5 m/s)")
    p.add_argument("--intensity_step", type=float, default=None, help="when2fail intensity step")
    p.add_argument("--fail_threshold", type=float, default=None,
                   help="when2fail stops a controller once its success rate is below this (default: the "
                        "setting's; paper: at 0 %%)")
    p.add_argument("--delay_margin", action="store_true", help="find each controller's delay margin")
    p.add_argument("--max_delay", type=float, default=0.5, help="largest delay tried (s)")
    p.add_argument("--e_th", type=float, default=None,
                   help="delay-margin position error threshold (m; default: the setting's)")
    p.add_argument("--vehicle", choices=VEHICLES, default=None, help="vehicle preset (default: the setting's)")
    p.add_argument("--reference_vehicle", choices=VEHICLES, default=None,
                   help="preset the controllers are built on (default: --vehicle if given, else the setting's)")
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1, …")
    p.add_argument("--workers", type=int, default=1,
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
    p.add_argument("--compile", action="store_true",
                   help="fly through the compiled closed loop (torch.compile; the first run of a batch size "
                        "compiles for minutes, later runs load inductor's cache; docs/benchmarks.md)")
    p.add_argument("--no_progress", action="store_true", help="no progress bar")
    p.add_argument("--checkpoint", default=None, metavar="FILE",
                   help="policy file of the learned controller(s) (e.g. xadap) instead of the shipped one")
    return p


# ---------------------------------------------------------------------- input checks (all → parser.error)
def _registry():
    from diffquad.control import registry  # names come from the installed entry points

    return registry


def resolve_controllers(parser, names: list[str]) -> list[str]:
    reg = _registry()
    registered = list(reg.registered())
    available = reg.available_controllers()
    if "all" in names:
        if not available:
            parser.error("--controller all: no controller is available")
        return available
    out = []
    for n in names:
        if n not in registered:
            parser.error(f"unknown controller {n!r}; allowed: {', '.join(available)} (or 'all')")
        if n not in available:
            try:
                reg.controller_class(n)
            except ImportError as e:
                parser.error(f"controller {n!r} is not available here ({e}); available: {', '.join(available)}")
        if n not in out:
            out.append(n)
    return out


def check_device(parser, spec: str) -> torch.device:
    try:
        dev = torch.device(spec)
    except (RuntimeError, ValueError, TypeError):
        parser.error(f"--device: invalid device {spec!r}; allowed: cpu" + (", cuda" if torch.cuda.is_available() else ""))
    if dev.type == "cuda" and not torch.cuda.is_available():
        parser.error(f"--device {spec}: CUDA is not available here; allowed: cpu")
    try:
        torch.empty(1, device=dev)
    except (RuntimeError, AssertionError) as e:
        parser.error(f"--device {spec}: not usable ({str(e).splitlines()[0]}); allowed: cpu"
                     + (", cuda" if torch.cuda.is_available() else ""))
    return dev


def check_args(parser, a) -> None:
    if a.when2fail and a.delay_margin:
        parser.error("--when2fail and --delay_margin are separate modes: choose one")
    if a.workers < 1:
        parser.error(f"--workers must be ≥ 1, got {a.workers}")
    if a.threads is not None and a.threads < 1:
        parser.error(f"--threads must be ≥ 1, got {a.threads}")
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


def scenario_options(a) -> dict:
    """Config fields of the chosen experiment set by its own flags."""
    cls = SCENARIO_CLASSES[a.experiment or "no"]
    vals = {o.field: getattr(a, o.flag.lstrip("-")) for o in cls.cli_options}
    return {k: v for k, v in vals.items() if v is not None}


def run_config(parser, a, r: Resolved, device) -> RunConfig:
    """The run's `RunConfig` (every value validated there) from the resolved values `r`, plus the sweep values
    of the chosen mode checked with the harness's own rules — all before any controller is built. Errors name
    the flag."""
    exp = a.experiment or "no"
    options = {**r.scenario_options, **scenario_options(a)}  # the scenario's own flags win
    try:
        scenario = make_scenario(exp, **options)
        cfg = RunConfig(experiment=exp, trajectory=r.trajectory, num_trials=a.num_trials, seed=r.seed,
                        intensity=a.intensity, vehicle=r.vehicle, reference_vehicle=r.reference_vehicle,
                        duration=a.duration, motor_noise=r.motor_noise, motor_noise_clip=r.motor_noise_clip,
                        initial_rotors=r.initial_rotors, stack=r.stack, device=device, scenario_options=options,
                        compile=a.compile)
        if a.when2fail:
            sweep(cfg, r)
            thr = check_float("fail_threshold", r.fail_threshold)
            if thr > 1:
                raise harness.InputError(f"fail_threshold is a success rate in [0, 1], got {r.fail_threshold}")
        if a.delay_margin:
            check_float("max_delay", a.max_delay)
            check_float("e_th", r.e_th, strict=True)
    except ValueError as e:  # InputError, or a scenario option's own rule
        msg = re.sub(r"^([a-z_]+) must", r"--\1 must", str(e))
        for o in SCENARIO_CLASSES[exp].cli_options:
            msg = msg.replace(f"{SCENARIO_CLASSES[exp].config_cls.__name__}.{o.field}", o.flag)
        parser.error(msg)
    try:
        scenario.check_intensity(a.intensity)
    except ValueError as e:
        parser.error(f"--intensity must be valid for --experiment {exp}: {e}")
    return cfg


def sweep(cfg: RunConfig, r: Resolved) -> list[float]:
    """The when2fail intensities of the run (see `harness.sweep_intensities`)."""
    return harness.sweep_intensities(cfg.experiment, r.max_intensity, r.intensity_step, **cfg.scenario_options)


def make_factories(parser, names, r: Resolved, device, dt: float, checkpoint: str | None = None) -> dict:
    """name → zero-argument factory; builds each controller once now so bad gains fail before any flight.
    `checkpoint` goes to the learned controllers (classes with `accepts_checkpoint`); without one → exit 2.
    Gains and constructor options come from the resolved setting `r`."""
    reg = _registry()
    factories = {}
    learned = [n for n in names if getattr(reg.controller_class(n), "accepts_checkpoint", False)]
    if checkpoint is not None and not learned:
        parser.error(f"--checkpoint needs a learned controller (one of: {', '.join(learned_names(reg))}); "
                     f"got --controller {' '.join(names)}")
    for n in names:
        kw = dict(gains=r.gains.get(n) or None, dt=dt, device=device, dtype=torch.float32, workers=r.workers,
                  **r.controller_options.get(n, {}))
        if checkpoint is not None and n in learned:
            kw["checkpoint"] = checkpoint
        try:
            reg.make_controller(n, **kw)
        except (ValueError, TypeError, KeyError) as e:
            parser.error(f"controller {n!r}: cannot build it with the gains of {r.gains_source!r}: {e}")
        factories[n] = lambda kw=kw, n=n: reg.make_controller(n, **kw)
    return factories


def learned_names(reg) -> list[str]:
    """Registered controllers that take a `checkpoint` (learned policies)."""
    out = []
    for n in reg.available_controllers():
        if getattr(reg.controller_class(n), "accepts_checkpoint", False):
            out.append(n)
    return out


def output_dir(a, label: str) -> tuple[Path, bool]:
    """The results folder and whether this run created it."""
    if a.out is not None:
        out = Path(a.out)
        if out.exists() and not out.is_dir():
            raise ValueError(f"{a.out!r} exists and is not a folder")
        existed = out.exists()
        out.mkdir(parents=True, exist_ok=True)
        return out, not existed
    base = Path.cwd() / "results"
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    for i in range(1000):
        out = base / (f"{stamp}_{label}" + (f"_{i}" if i else ""))
        try:
            out.mkdir(parents=True, exist_ok=False)
            return out, True
        except FileExistsError:
            continue
    raise ValueError(f"cannot create a new results folder under {base}")


# ---------------------------------------------------------------------- modes
def run_normal(a, factories, cfg: RunConfig, r: Resolved, out: Path, progress: bool) -> list[Path]:
    res = harness.evaluate(factories, cfg, progress=progress, keep_recordings=a.vis or a.save_trials)
    print(results.format_summary(res))
    paths = results.write_summary(out, res, extra=r.record())
    if a.save_trials:
        paths.append(results.write_trials_npz(out, {n: c.recording for n, c in res.controllers.items()}))
    if a.vis:
        from diffquad.evaluation import plots

        paths += plots.plot_rollout(res, out)
    print(f"({res.wall_s:.1f} s)", file=sys.stderr)
    return paths


def run_when2fail(a, factories, cfg: RunConfig, r: Resolved, out: Path, progress: bool) -> list[Path]:
    exp = cfg.experiment
    ok = sweep(cfg, r)
    d_max, d_step = when2fail_defaults(exp)
    grid = harness.intensity_grid(d_max if r.max_intensity is None else r.max_intensity,
                                  d_step if r.intensity_step is None else r.intensity_step)
    if len(ok) < len(grid):
        print(f"note: {exp} intensities must satisfy {INTENSITY[exp].allowed()}; sweeping up to {ok[-1]:g}",
              file=sys.stderr)
    res = harness.when2fail(factories, cfg, max_intensity=r.max_intensity, intensity_step=r.intensity_step,
                            fail_threshold=r.fail_threshold, stop_rule=r.when2fail_stop,
                            fresh_draws=r.when2fail_fresh_draws, progress=progress)
    print(results.format_when2fail(res))
    from diffquad.evaluation import plots

    paths = results.write_when2fail(out, res, extra=r.record()) + plots.plot_when2fail(res, out)
    print(f"({res.wall_s:.1f} s)", file=sys.stderr)
    return paths


def run_delay_margin(a, factories, cfg: RunConfig, r: Resolved, out: Path, progress: bool) -> list[Path]:
    res = harness.delay_margin(factories, cfg, max_delay=a.max_delay, e_th=r.e_th, hover_offset=r.hover_offset,
                               circle_ramp_s=r.circle_ramp_s, progress=progress)
    print(results.format_delay_margin(res))
    from diffquad.evaluation import plots

    paths = results.write_delay_margin(out, res, extra=r.record()) + plots.plot_delay_margin(res, out)
    if a.save_trials:
        paths.append(results.write_trials_npz(out, {f"{n}/{t}": rec for n, per in res.recordings.items()
                                                    for t, rec in per.items()}))
    print(f"({res.wall_s:.1f} s)", file=sys.stderr)
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    check_args(parser, a)
    if a.threads is not None:
        torch.set_num_threads(a.threads)
    elif "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(1)
    device = check_device(parser, a.device)
    names = resolve_controllers(parser, a.controller)
    setting = get_setting(a.setting)
    try:
        r = resolve(a, setting, names, list(_registry().registered()))
    except ResolveError as e:
        parser.error(str(e))
    print(f"setting {setting.name!r}: vehicle {r.vehicle}, gains {r.gains_source}, trajectory {r.trajectory}, "
          f"motor noise {r.motor_noise:g} rad/s, seed {r.seed}", file=sys.stderr)
    cfg = run_config(parser, a, r, device)
    factories = make_factories(parser, names, r, device, dt=0.01, checkpoint=a.checkpoint)
    label = "delay_margin" if a.delay_margin else (a.experiment or "no") + ("_when2fail" if a.when2fail else "")
    progress = not a.no_progress
    t0 = time.perf_counter()
    try:
        out, created = output_dir(a, label)
    except (ValueError, OSError) as e:
        parser.error(f"--out: {e}")
    mode = run_delay_margin if a.delay_margin else run_when2fail if a.when2fail else run_normal
    try:
        paths = mode(a, factories, cfg, r, out, progress)
    except harness.InputError as e:  # input the checks above could not see (e.g. infeasible trajectory limits)
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        parser.error(str(e))
    print(f"results in {out}:", ", ".join(p.name for p in paths))
    print(f"total {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
