"""Train the xadap policy: phase 1 PPO with the privileged latent, phase 2 the adaptation module.

    python train/xadap.py                      # both phases, defaults (docs/xadap.md), into runs/xadap-<time>/
    python train/xadap.py --phase 1 --out runs/a   # PPO only;   --phase 2 --out runs/a: adaptation only
    python train/xadap.py --resume --out runs/a    # continue an interrupted run
    torchrun --nproc_per_node=4 train/xadap.py --device cuda --out runs/a   # PPO on 4 GPUs (--num_envs each)
Writes DIR/xadap.pt (deployable, same format as policies/checkpoints/xadap.pt) beside the rsl-rl checkpoints
and TensorBoard logs; --export_to FILE also writes the policy there (e.g. policies/checkpoints/xadap.pt).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from policies.xadap.training import TrainConfig

    d = TrainConfig()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num_envs", type=int, default=d.num_envs, help="parallel envs in phase 1 (PPO)")
    ap.add_argument("--iterations", type=int, default=d.iterations, help="PPO iterations (total, with --resume)")
    ap.add_argument("--adaptation_steps", type=int, default=d.adaptation_steps, help="phase-2 env steps")
    ap.add_argument("--adaptation_envs", type=int, default=d.adaptation_envs, help="parallel envs in phase 2")
    ap.add_argument("--device", default=d.device, help="cpu, cuda, cuda:0, ...")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--phase", choices=("1", "2", "both"), default="both")
    ap.add_argument("--resume", action="store_true", help="continue the run in --out")
    ap.add_argument("--out", default=None, help="output folder (default: runs/xadap-<date-time>)")
    ap.add_argument("--export_to", default=None, help="also write the deployable policy to this file")
    ap.add_argument("--motor_noise_gain", type=float, nargs=2, default=d.motor_noise_gain, metavar=("LO", "HI"),
                    help="per-episode multiplier range of the training's 50 rad/s motor noise")
    ap.add_argument("--wind_prob", type=float, default=d.wind_prob,
                    help="share of training episodes with a horizontal mean wind (0-3 m/s)")
    ap.add_argument("--wind_gusts", action="store_true", default=d.wind_gusts,
                    help="give that wind the evaluation's Dryden gusts")
    ap.add_argument("--compile_sim", action=argparse.BooleanOptionalAction, default=d.compile_sim,
                    help="step phase 1's simulator through torch.compile (default: on; eager where it fails)")
    ap.add_argument("--rate_damping", type=float, default=d.rate_damping, metavar="C",
                    help="roll/pitch rate damping written into DIR/xadap.pt (control periods; the shipped file: 4)")
    ap.add_argument("--threads", type=int, default=min(os.cpu_count() or 1, 8),
                    help="torch CPU threads (default: every core, at most 8; 1 is fastest on a busy box)")
    a = ap.parse_args(argv)
    try:
        cfg = TrainConfig(num_envs=a.num_envs, iterations=a.iterations, adaptation_steps=a.adaptation_steps,
                          adaptation_envs=a.adaptation_envs, seed=a.seed, device=a.device,
                          motor_noise_gain=tuple(a.motor_noise_gain), wind_prob=a.wind_prob,
                          wind_gusts=a.wind_gusts, compile_sim=a.compile_sim,
                          rate_damping=a.rate_damping)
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
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            ap.error(f"--device {device}: CUDA is not available here")
    if a.resume and a.out is None:
        ap.error("--resume needs --out (the run folder to continue)")
    if world > 1 and a.out is None:
        ap.error(f"under torchrun (WORLD_SIZE={world}) give --out: every process must name the same folder")
    import torch

    torch.set_num_threads(max(1, a.threads))
    out = Path(a.out) if a.out else Path("runs") / time.strftime("xadap-%Y%m%d-%H%M%S")
    phases = ("1", "2") if a.phase == "both" else (a.phase,)
    from policies.xadap.training import train

    try:
        summary = train(cfg, out, phases, resume=a.resume, export_to=Path(a.export_to) if a.export_to else None,
                        rank=rank, world_size=world)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for k in ("phase1", "phase2"):
        if k in summary:
            print(k, summary[k])
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.exit(main())
