"""Tune a controller's gains through the differentiable simulator: `python train/tune_gains.py --controller geo`.

Adam on the log-gains through batched differentiable rollouts (or the gradient-free baselines `--method cmaes`
/ `random` under the same budget of simulated env-seconds), held-out trials from another seed stream scored
every few iterations, the best held-out gains written to `--out` (default: a new folder under runs/) in the
format `eval/run.py --gains` reads, with `<name>.tune.json` (settings, history), `<name>.png` (loss curves) and
`<name>_tb/` (TensorBoard) beside it. See docs/tuning.md. Bad input exits with status 2 (one line, before the
search starts); Ctrl-C / SIGTERM exit 130 after writing the best gains so far and the history.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import os
import sys
from types import SimpleNamespace

import torch

from diffquad.evaluation import run_guard
from diffquad.evaluation.settings import DEFAULT_SETTING, SETTINGS
from diffquad.optim.compare import format_comparison
from diffquad.optim.methods import METHODS
from diffquad.optim.tune import TuneOptions, check, output_paths, parse_budget, run
from diffquad.scenarios import SCENARIOS
from diffquad.trajectories import TRAJECTORIES

#: every default of a tuning run: the knobs' (`TuneOptions`) and the record's (`TuneOptions.create`)
D = SimpleNamespace(**{f.name: f.default for f in dataclasses.fields(TuneOptions) if f.name != "run"},
                    **{k: p.default for k, p in inspect.signature(TuneOptions.create).parameters.items()
                       if p.kind is p.KEYWORD_ONLY})


def _threads(text: str) -> int:
    n = int(text)
    if n < 1:
        raise ValueError(text)
    return n


_threads.__name__ = "integer ≥ 1"  # argparse names the type in its error


def _none_or_float(text: str) -> float | None:
    return None if text.lower() in ("none", "off", "0") else float(text)


_none_or_float.__name__ = "number or 'none'"  # argparse names the type in its error


def build_parser() -> argparse.ArgumentParser:
    p = run_guard.OneLineParser(prog="train/tune_gains.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--controller", required=True,
                   help="a registered controller whose class declares tunable gains (docs/tuning.md; one that "
                        "cannot be differentiated, e.g. mpc: gradient-free methods only)")
    p.add_argument("--experiment", choices=tuple(SCENARIOS), default=D.experiment, help="disturbance scenario")
    p.add_argument("--trajectory", choices=TRAJECTORIES, default=D.trajectory, help="reference trajectory")
    p.add_argument("--setting", choices=tuple(SETTINGS), default=DEFAULT_SETTING,
                   help="evaluation setting (vehicle, motor noise, starting gain set, controller options)")
    p.add_argument("--method", choices=METHODS, default=D.method, help="optimiser")
    p.add_argument("--iterations", type=int, default=D.iterations, help="maximum iterations")
    p.add_argument("--budget", type=parse_budget, default=D.budget, metavar="ENV_S",
                   help="budget in simulated env-seconds (envs × s; backward charged as its forward-equivalent "
                        "cost); 'none' for no limit")
    p.add_argument("--batch", type=int, default=D.batch,
                   help="training trials per iteration (fresh each iteration)")
    p.add_argument("--horizon", type=float, default=D.horizon, help="training flight length (s)")
    p.add_argument("--heldout_trials", type=int, default=D.heldout_trials, help="held-out trials")
    p.add_argument("--heldout_duration", type=float, default=D.heldout_duration, help="held-out trial length (s)")
    p.add_argument("--eval_every", type=int, default=D.eval_every, help="held-out scoring every N iterations")
    p.add_argument("--seed", type=int, default=D.seed, help="seed of the training / held-out streams and draws")
    p.add_argument("--init", default=None, metavar="NAME|FILE.json",
                   help="starting gains: a built-in gain set or a gains file (default: the setting's gain set)")
    p.add_argument("--init_scale", type=float, default=D.init_scale, help="factor on the starting tuned gains")
    p.add_argument("--tune", nargs="+", default=None, metavar="GAIN",
                   help="gains to tune (default: the controller's list in docs/tuning.md)")
    p.add_argument("--lr", type=float, default=D.lr, help="Adam step in log-gain units")
    p.add_argument("--clip", type=_none_or_float, default=D.clip,
                   help="gradient-norm clip of the normalised loss ('none': off)")
    p.add_argument("--grad_decay", type=float, default=D.grad_decay,
                   help="per-period gradient decay on the simulator state, in (0, 1]")
    p.add_argument("--window", type=_none_or_float, default=D.window, metavar="S",
                   help="truncated back-propagation window (s; 'none': whole flight)")
    p.add_argument("--popsize", type=int, default=None, help="cmaes / random: candidates per iteration")
    p.add_argument("--sigma", type=float, default=D.sigma, help="cmaes: initial step in log-gain units")
    _add_objective_flags(p)
    p.add_argument("--compare_trials", type=int, default=D.compare_trials, metavar="N",
                   help="after tuning: start vs tuned on N held-out trials of every experiment and the delay "
                        "margin (0: skip)")
    p.add_argument("--effort_weight", type=float, default=D.effort_weight,
                   help="loss weight on control effort (m²)")
    p.add_argument("--out", default=None, metavar="gains.json",
                   help="gains file (default: a new folder under runs/)")
    p.add_argument("--no_compile", action="store_true",
                   help="fly the eager closed loop (the reference) instead of the compiled one "
                        "(torch.compile for the search, the cached AOTInductor artifact for the comparison, built "
                        "during the search: the same flights to float32 round-off, faster after a one-off build)")
    p.add_argument("--compile", choices=("loop", "graph"), default="loop",
                   help="the compiled closed loop: 'loop', each period's simulator and controller graphs; "
                        "'graph', the whole period with its gradient as one graph (faster per step, a longer "
                        "one-off build; no --grad_decay / --window; docs/benchmarks.md)")
    p.add_argument("--device", default=D.device, help="torch device")
    p.add_argument("--threads", type=_threads, default=None,
                   help="torch CPU threads (default: 1 unless OMP_NUM_THREADS is set: with two, the compiled "
                        "kernels' threads wait for each other at every barrier when the machine is shared; "
                        "docs/benchmarks.md, \"Gain tuning\")")
    p.add_argument("--no_tensorboard", action="store_true", help="no TensorBoard log")
    p.add_argument("--no_progress", action="store_true", help="no progress bar")
    return p


def _add_objective_flags(p: argparse.ArgumentParser) -> None:
    """The objective's flags: the heading weight and the robust draw (docs/tuning.md, "What is optimised")."""
    p.add_argument("--heading_weight", type=float, default=D.heading_weight,
                   help="loss weight on yaw error² (m²/rad²; default: 4 with --robust on, 0 with it off)")
    p.add_argument("--robust", choices=("on", "off"), default="on" if D.robust else "off",
                   help="on: trials also carry model uncertainty and latency, the loss weights the heading "
                        "(docs/tuning.md); off: the nominal objective")
    p.add_argument("--robust_latency_steps", type=int, default=D.robust_latency_steps, metavar="N",
                   help="robust: latency uniform over 0 … N control periods (default: 5, or the controller's "
                        "robust_defaults, docs/tuning.md)")
    p.add_argument("--robust_uncertainty", type=float, default=D.robust_uncertainty, metavar="R",
                   help="robust: reference-model parameters × (1 + U(−R, R))")
    p.add_argument("--robust_rotor_eff", type=float, default=D.robust_rotor_eff, metavar="D",
                   help="robust: each rotor's effectiveness × (1 + U(−D, D)) on the true vehicle (0: off)")
    p.add_argument("--robust_nominal_share", type=float, default=D.robust_nominal_share, metavar="S",
                   help="robust: share of each batch flown without the robust draws, the only trials whose "
                        "heading error the loss weighs (by heading_weight / S; 0: every trial's, by heading_weight; default: 0, "
                        "or the controller's robust_defaults)")
    p.add_argument("--latency_curriculum", choices=("on", "off"), default="on" if D.latency_curriculum else "off",
                   help="robust: the latency range starts at the widest the start flies and widens while the "
                        "held-out trials are flown (docs/tuning.md); off: 0 … N from the first iteration")
    p.add_argument("--select", choices=("auto", "on", "off"), default="auto",
                   help="on: write the lowest-loss checkpoint that keeps the start's heading and delay margin on "
                        "a selection set of its own stream (docs/tuning.md); off: the lowest-loss checkpoint; "
                        "auto: on with --robust on")
    p.add_argument("--select_trials", type=int, default=D.select_trials, metavar="N",
                   help="selection: trials of the experiment flown by the start and every candidate checkpoint")


def options(a: argparse.Namespace) -> TuneOptions:
    return TuneOptions.create(
        a.controller, experiment=a.experiment, trajectory=a.trajectory, setting=a.setting,
        iterations=a.iterations, budget=a.budget, batch=a.batch, horizon=a.horizon,
        heldout_trials=a.heldout_trials, heldout_duration=a.heldout_duration, eval_every=a.eval_every, seed=a.seed, init=a.init,
        init_scale=a.init_scale, method=a.method, lr=a.lr, clip=a.clip, grad_decay=a.grad_decay,
        window=a.window, popsize=a.popsize, sigma=a.sigma, heading_weight=a.heading_weight,
        effort_weight=a.effort_weight, robust=a.robust == "on", robust_latency_steps=a.robust_latency_steps,
        robust_uncertainty=a.robust_uncertainty, robust_rotor_eff=a.robust_rotor_eff,
        robust_nominal_share=a.robust_nominal_share,
        latency_curriculum=a.latency_curriculum == "on", compare_trials=a.compare_trials,
        select={"auto": None, "on": True, "off": False}[a.select], select_trials=a.select_trials,
        tune=None if a.tune is None else tuple(a.tune), out=a.out,
        compile=_compile(a), device=a.device, progress=not a.no_progress, tensorboard=not a.no_tensorboard)


def _compile(a: argparse.Namespace) -> bool | str:
    """`TuneOptions.compile` of the flags: False (--no_compile), True (the per-period loop) or "graph"."""
    if a.no_compile and a.compile != "loop":
        raise ValueError(f"--no_compile flies the eager loop: it takes no --compile {a.compile}")
    return False if a.no_compile else (True if a.compile == "loop" else "graph")


@run_guard.cli_main("train/tune_gains.py")
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    # torch is imported above, so OMP_NUM_THREADS set here would be read by nothing: set the count itself
    if a.threads is not None or "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(a.threads or 1)
    lock, gains, created = None, None, None
    try:
        run_guard.check_device(a.device)
        opts = options(a)
        if a.out is not None:
            run_guard.probe_writable(a.out, "--out", folder=False)
        check(opts)
        gains = output_paths(opts)["gains"]
        run_guard.probe_writable(gains, "--out", folder=False)
        created = [d for d in (gains.parent, *gains.parent.parents) if not d.exists()]  # innermost first
        gains.parent.mkdir(parents=True, exist_ok=True)
        # one run per gains file: the lock beside it dies with the process; the file is checked again under it
        lock = run_guard.RunLock(gains.with_name(f".{gains.name}.lock"), f"--out {str(gains)!r}").acquire()
        if opts.out is None:
            opts.out = str(gains)
        with run_guard.handle_signals():
            record = run(opts)
    except (ValueError, FileExistsError, OSError) as e:
        parser.error(str(e))
    except KeyboardInterrupt as e:
        written = gains is not None and gains.is_file()
        return run_guard.exit_interrupted(parser.prog, e, f"stopped while writing the results beside {gains}" if written
                                          else "no result was kept (the starting gains were not scored yet)")
    finally:
        if lock is not None:
            lock.release(remove=True)
        for d in created or ():  # folders this run made and left empty (bad input found by the run) go
            if not run_guard.remove_if_empty(d):
                break
    h = record["heldout"]
    if record.get("comparison"):
        print(format_comparison(record["comparison"]))
    print(json.dumps({"gains": record["paths"]["gains"], "start": h["start"], "best": h["best"],
                      "budget": record["budget"]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
