"""Read the rate-jitter band of a trained xadap policy off its own calm flights, and optionally write it.

    python train/jitter_band.py --checkpoint runs/xadap-…/xadap.pt                      # print the band
    python train/jitter_band.py --checkpoint runs/xadap-…/xadap.pt --out runs/xadap-…/xadap_sched.pt

Flies the policy with a fixed roll/pitch time constant on the `paper` setting's no-disturbance case (the
paper's vehicle under its motor noise), prints the rate jitter's percentiles after the first second and the
band the rule of `policies.xadap.jitter_band` reads off them; with --out writes a copy of the checkpoint
whose outer loop softens τ_rp over that band (weights unchanged). Whether the schedule suits the policy is
for its own evaluation to say (docs/xadap.md). Bad input exits with status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    import torch

    from policies.xadap import jitter_band as jb
    from policies.xadap.checkpoint import DEFAULT_CHECKPOINT, load_policy
    from policies.xadap.outer_loop import DEPLOYED_TAU_RP_JITTERY

    ap = argparse.ArgumentParser(prog="train/jitter_band.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=None, help="xadap checkpoint (default: the shipped one)")
    ap.add_argument("--out", default=None, help="write the checkpoint with the schedule here")
    ap.add_argument("--num_trials", type=int, default=100, help="calm flights (default 100)")
    ap.add_argument("--seed", type=int, default=None, help="seed of the flights (default: the paper setting's)")
    ap.add_argument("--tau_rp_jittery", type=float, default=DEPLOYED_TAU_RP_JITTERY,
                    help="roll/pitch time constant at the band's top, s")
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args(argv)
    if a.num_trials < 1:
        ap.error(f"--num_trials must be ≥ 1, got {a.num_trials}")
    if not a.tau_rp_jittery > 0:
        ap.error(f"--tau_rp_jittery must be a positive number of seconds, got {a.tau_rp_jittery}")
    source = Path(a.checkpoint) if a.checkpoint is not None else DEFAULT_CHECKPOINT
    try:
        _, outer, _ = load_policy(source)
    except ValueError as e:
        ap.error(str(e))
    if a.out is not None and Path(a.out).resolve() == source.resolve():
        ap.error("--out must not overwrite --checkpoint (write the scheduled copy to a new file)")
    samples = jb.calm_jitter(source, num_trials=a.num_trials, seed=a.seed, device=a.device)
    try:
        band = jb.band_from_calm(samples)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    p = torch.quantile(samples.double(), torch.tensor([0.05, 0.5, 0.95, 0.99], dtype=torch.float64))
    print(f"rate jitter on the paper setting's no-disturbance flights ({a.num_trials} trials, after "
          f"{jb.SETTLE_S:g} s), rad/s: p5 {p[0]:.3f}  p50 {p[1]:.3f}  p95 {p[2]:.3f}  p99 {p[3]:.3f}")
    print(f"band: ({band[0]:.2f}, {band[1]:.2f}) rad/s, tau_rp {outer.tau_rp:g} -> {a.tau_rp_jittery:g} s across it")
    if a.out is not None:
        path = jb.write_scheduled(source, a.out, band, a.tau_rp_jittery,
                                  note=f"read with train/jitter_band.py from {a.num_trials} trials")
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
