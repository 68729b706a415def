"""Train the xadap policy: phase 1 with the privileged latent, phase 2 the adaptation module.

    python train/xadap.py                      # both phases, defaults (docs/xadap.md), into runs/xadap-<time>/
    python train/xadap.py --phase 1 --out runs/a   # phase 1 only;   --phase 2 --out runs/a: adaptation only
    python train/xadap.py --resume --out runs/a    # continue an interrupted run
    python train/xadap.py --algo ppo --out runs/b  # phase 1 by rsl-rl's PPO instead of analytic policy gradients
    torchrun --nproc_per_node=4 train/xadap.py --algo ppo --device cuda --out runs/a   # PPO on 4 GPUs
Phase 1 trains by analytic policy gradients through the differentiable closed loop (--algo apg, the default:
SHAC-style windows, docs/apg.md) or by rsl-rl's PPO (--algo ppo).
Writes DIR/xadap.pt (deployable, same format as policies/checkpoints/xadap.pt) beside the rsl-rl checkpoints
and TensorBoard logs; --export_to FILE also writes the policy there (e.g. policies/checkpoints/xadap.pt).
The run folder is locked while the run lives (a second run into it exits 2). Ctrl-C / SIGTERM exit 130 after
saving the current PPO iteration (or phase 2's state): --resume continues from there. Bad input exits 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

from diffquad.evaluation import run_guard


def check_out(ap, a, world: int) -> Path:
    """The run folder, checked before anything is built: writable, and with --resume an xadap run's folder."""
    if a.resume and a.out is None:
        ap.error("--resume needs --out (the run folder to continue)")
    if world > 1 and a.out is None:
        ap.error(f"under torchrun (WORLD_SIZE={world}) give --out: every process must name the same folder")
    out = Path(a.out) if a.out is not None else Path("runs") / time.strftime("xadap-%Y%m%d-%H%M%S")
    try:
        run_guard.probe_writable(out if a.out is None else a.out, "--out")
        if a.export_to is not None:
            run_guard.probe_writable(a.export_to, "--export_to", folder=False)
    except run_guard.GuardError as e:
        ap.error(str(e))
    if a.resume:
        if not out.is_dir():
            ap.error(f"--resume: {str(out)!r} does not exist; give the folder of the run to continue")
        if not run_guard.folder_files(out):
            ap.error(f"--resume: {str(out)!r} is empty: there is no run to continue (drop --resume to start one)")
        if not run_guard.is_training_folder(out):
            ap.error(f"--resume: {str(out)!r} holds no xadap training run (no phase1/, phase2/ or summary.json "
                     "with a training config)")
    if a.phase == "2" and not (out / "phase1").is_dir():
        ap.error(f"--phase 2: {str(out)!r} holds no phase 1 (phase1/model_<it>.pt): run phase 1 first")
    return out


def command_line(argv: list[str] | None) -> str:
    """The command as typed (recorded in DIR/xadap.pt's meta)."""
    import shlex

    args = sys.argv[1:] if argv is None else argv
    return " ".join(shlex.quote(x) for x in ["python", "train/xadap.py", *args])


def _add_network_args(ap: argparse.ArgumentParser, per_algo) -> None:
    """The network-size and phase-2 flags (their defaults resolved per algorithm by `TrainConfig`)."""
    ap.add_argument("--head_hidden", type=int, nargs="+", default=None, metavar="N",
                    help=f"the policy head's hidden widths (default: {per_algo('head_hidden')})")
    ap.add_argument("--state_hidden", type=int, nargs="+", default=None, metavar="N",
                    help=f"the state encoder's hidden widths (default: {per_algo('state_hidden')})")
    ap.add_argument("--channels", type=int, default=None,
                    help=f"the adaptation encoder's channels (default: {per_algo('adaptation_channels')})")
    ap.add_argument("--latent_every", type=int, default=None,
                    help=f"control periods between adaptation-latent refreshes (default: {per_algo('latent_every')})")
    ap.add_argument("--adaptation_steps", type=int, default=None,
                    help=f"phase-2 env steps (default: {per_algo('adaptation_steps')})")


def build_parser() -> argparse.ArgumentParser:
    from policies.xadap.apg_training import APG_DEFAULTS
    from policies.xadap.training import ALGO_DEFAULTS, ALGOS, TrainConfig

    d = TrainConfig()

    def per_algo(name: str) -> str:  # "apg X, ppo Y": the fields TrainConfig resolves per algorithm
        show = lambda v: " ".join(map(str, v)) if isinstance(v, tuple) else str(v)  # noqa: E731
        return ", ".join(f"{a} {show(ALGO_DEFAULTS[a][name])}" for a in ALGOS)

    ap = run_guard.OneLineParser(prog="train/xadap.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algo", default=d.algo, help="phase 1 algorithm: apg (analytic policy gradients) or ppo "
                    f"(rsl-rl's PPO); default {d.algo}")
    ap.add_argument("--num_envs", type=int, default=None, help=f"parallel envs in phase 1 (default: {per_algo('num_envs')})")
    ap.add_argument("--iterations", type=int, default=None,
                    help=f"phase-1 iterations, total with --resume (default: {per_algo('iterations')})")
    ap.add_argument("--horizon", type=int, default=None,
                    help=f"--algo apg: periods per back-propagation window (default {APG_DEFAULTS.horizon})")
    ap.add_argument("--rate_change_grad", type=float, default=None, metavar="F",
                    help="--algo apg: gradient factor of the ΔΩ inputs into the state, in [0, 1] "
                    f"(default {d.apg_rate_change_grad}: held as data)")
    ap.add_argument("--saturation_penalty", type=float, default=None, metavar="W",
                    help=f"--algo apg: weight of the rotor-saturation penalty in the actor loss (default "
                    f"{d.apg_saturation_penalty}; 0: none)")
    ap.add_argument("--rate_change_obs", action=argparse.BooleanOptionalAction, default=d.rate_change_obs,
                    help="ΔΩ among the policy's inputs (trained and deployed; default: on)")
    _add_network_args(ap, per_algo)
    ap.add_argument("--adaptation_envs", type=int, default=d.adaptation_envs, help="parallel envs in phase 2")
    ap.add_argument("--device", default=d.device, help="cpu, cuda, cuda:0, ...")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--phase", choices=("1", "2", "both"), default="both")
    ap.add_argument("--resume", action="store_true", help="continue the run in --out")
    ap.add_argument("--out", default=None, help="output folder (default: runs/xadap-<date-time>)")
    ap.add_argument("--export_to", default=None, help="also write the deployable policy to this file")
    ap.add_argument("--motor_noise_gain", type=float, nargs=2, default=d.motor_noise_gain, metavar=("LO", "HI"),
                    help="per-episode multiplier range of the training's 50 rad/s motor noise")
    ap.add_argument("--thrust_to_weight", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                    help=f"the training vehicles' thrust-to-weight range (uniform; default: {per_algo('thrust_to_weight')})")
    ap.add_argument("--wind_prob", type=float, default=d.wind_prob,
                    help="share of training episodes with a horizontal mean wind (0-3 m/s)")
    ap.add_argument("--wind_gusts", action="store_true", default=d.wind_gusts,
                    help="give that wind the evaluation's Dryden gusts")
    ap.add_argument("--compile_sim", action=argparse.BooleanOptionalAction, default=d.compile_sim,
                    help="step phase 1's simulator through torch.compile (default: off; eager where it fails)")
    ap.add_argument("--heading_integral", type=float, default=d.yaw_integral_gain, metavar="K",
                    help="the outer loop's heading integral gain k_psi (1/s^2; trained and deployed; default: none)")
    ap.add_argument("--yaw_rate_reward", type=float, nargs=2, default=(d.yaw_rate_reward, d.yaw_rate_reward_scale),
                    metavar=("W", "SCALE"), help="the reward's yaw-rate term W exp(-|err|/SCALE rad/s) "
                    f"(default {d.yaw_rate_reward} {d.yaw_rate_reward_scale})")
    ap.add_argument("--threads", type=int, default=min(os.cpu_count() or 1, 8),
                    help="torch CPU threads (default: every core, at most 8; 1 is fastest on a busy box)")
    return ap


def algo_config(ap, a):
    """Check --algo and its flags; the APGConfig (or None for PPO)."""
    from policies.xadap.apg_training import APG_DEFAULTS

    if a.algo not in ("ppo", "apg"):
        ap.error(f"--algo must be ppo or apg, got {a.algo!r}")
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if a.algo == "apg" and world > 1:
        ap.error(f"--algo apg trains in one process (WORLD_SIZE={world} under torchrun): run it without torchrun")
    for flag in ("horizon", "rate_change_grad", "saturation_penalty"):
        if a.algo == "ppo" and getattr(a, flag) is not None:
            ap.error(f"--{flag} is a setting of --algo apg (PPO has none)")
    if not (math.isfinite(a.heading_integral) and a.heading_integral >= 0):
        ap.error(f"--heading_integral must be a finite number >= 0 (1/s^2; 0: none), got {a.heading_integral}")
    if a.algo == "ppo":
        return None
    try:
        return APG_DEFAULTS if a.horizon is None else dataclasses.replace(APG_DEFAULTS, horizon=a.horizon)
    except ValueError as e:
        ap.error(str(e))


def _tuple(v):
    return None if v is None else tuple(v)


def config_from_args(a):
    """The `TrainConfig` of parsed arguments, --num_envs / --iterations defaulting to the --algo's
    (`TrainConfig` resolves them; ValueError for a bad value)."""
    from policies.xadap.training import TrainConfig

    d = TrainConfig()
    return TrainConfig(algo=a.algo, num_envs=a.num_envs, iterations=a.iterations, adaptation_steps=a.adaptation_steps,
                       adaptation_envs=a.adaptation_envs, seed=a.seed, device=a.device,
                       motor_noise_gain=tuple(a.motor_noise_gain), thrust_to_weight=_tuple(a.thrust_to_weight),
                       wind_prob=a.wind_prob, wind_gusts=a.wind_gusts,
                       compile_sim=a.compile_sim, rate_change_obs=a.rate_change_obs,
                       apg_rate_change_grad=d.apg_rate_change_grad if a.rate_change_grad is None else a.rate_change_grad,
                       apg_saturation_penalty=(d.apg_saturation_penalty if a.saturation_penalty is None
                                               else a.saturation_penalty),
                       yaw_integral_gain=a.heading_integral, yaw_rate_reward=a.yaw_rate_reward[0],
                       yaw_rate_reward_scale=a.yaw_rate_reward[1], head_hidden=_tuple(a.head_hidden),
                       state_hidden=_tuple(a.state_hidden), adaptation_channels=a.channels,
                       latent_every=a.latent_every)


@run_guard.cli_main("train/xadap.py")
def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    a = ap.parse_args(argv)
    apg = algo_config(ap, a)
    try:
        cfg = config_from_args(a)
    except ValueError as e:
        ap.error(str(e))
    from policies.xadap.training import distributed_device

    try:  # under torchrun: one GPU per process (--num_envs per process), rank 0 writes and runs phase 2
        device, rank, world = distributed_device(a.device)
    except ValueError as e:
        ap.error(str(e))
    if device != a.device:
        import dataclasses

        cfg = dataclasses.replace(cfg, device=device)
    try:
        run_guard.check_device(device)
    except run_guard.GuardError as e:
        ap.error(str(e))
    if a.threads < 1:
        ap.error(f"--threads must be ≥ 1, got {a.threads}")
    out = check_out(ap, a, world)
    phases = ("1", "2") if a.phase == "both" else (a.phase,)
    from policies.xadap.training import train

    lock = None
    if rank == 0:  # rank 0 alone writes the folder
        try:
            lock, _ = run_guard.claim_folder(out, "--out", allow_existing=run_guard.is_training_folder)
        except run_guard.GuardError as e:
            ap.error(str(e))
    import torch

    torch.set_num_threads(a.threads)  # once every check passed
    try:
        with run_guard.handle_signals():
            summary = train(cfg, out, phases, resume=a.resume, export_to=Path(a.export_to) if a.export_to else None,
                            rank=rank, world_size=world, apg=apg, command=command_line(argv))
    except ValueError as e:
        print(f"{ap.prog}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        return run_guard.exit_interrupted(ap.prog, e, f"no iteration finished since the last checkpoint in {out}")
    finally:
        if lock is not None:
            lock.release()
    for k in ("phase1", "phase2"):
        if k in summary:
            print(k, summary[k])
    return 0


if __name__ == "__main__":
    sys.exit(main())
