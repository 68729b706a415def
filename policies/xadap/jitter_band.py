"""Read a rate-jitter band off a policy's own flights (the outer loop's τ_rp schedule, docs/xadap.md).

The schedule (`TiltPrioritizedLoop.scheduled_tau_rp`) softens the roll/pitch time constant when the measured
body-rate jitter (`RateJitter`, rad/s) rises through a band. The jitter includes the policy's own dither, so
the band belongs to a policy. The rule here reads it off the policy's *calm reference flights*: the `paper`
setting's own vehicle under the `paper` motor noise, no disturbance (the paper's Table II case, a vehicle inside
the training family): the band's low end is the `CALM_PERCENTILE` percentile of the jitter there after the
first `SETTLE_S` seconds, rounded to 0.01 rad/s, and its high end `BAND_WIDTH` above. Jitter beyond what the
policy shows on that vehicle under that noise is what the schedule answers. L's band (0.21, 0.29) rad/s (L:
the file shipped before the current one, with the same weights, undamped) is this rule applied to L (95th
percentile 0.212 rad/s); on K, the file before L, whose band (0.22, 0.30) was chosen by hand from the quality
bar's flights, it gives the same. The calm flights are flown with the file's rate damping
(`policies.xadap.network.damp_rate_command`), which raises this high-frequency jitter: the shipped file reads
(0.45, 0.53) rad/s (95th percentile 0.446); it flies without the schedule, which the damping replaces (docs/xadap.md).

No flight of the quality bar's other cases enters the rule. It does not make every policy fit a schedule: a
policy that dithers on an out-of-family vehicle as much as a noisy one jitters (the Hummingbird, docs/xadap.md)
has its loop softened there too, which costs accuracy as much as that policy's attitude lag does.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import torch
from torch import Tensor

from diffquad.evaluation import harness
from diffquad.evaluation.resolve import resolve
from policies.xadap.checkpoint import deployment_settings, load_policy, save_policy
from policies.xadap.controller import RateJitter, XAdapController
from policies.xadap.outer_loop import DEPLOYED_TAU_RP_JITTERY

#: percentile (%) of the calm flights' jitter that sets the band's low end
CALM_PERCENTILE = 95.0
#: width of the band (rad/s): the roll/pitch time constant reaches tau_rp_jittery this far above the low end
BAND_WIDTH = 0.08
#: seconds from the start of each flight left out (the rotors spin up from rest in `paper`)
SETTLE_S = 1.0


def jitter_series(omega: Tensor, dt: float, time_constant: float) -> Tensor:
    """The `RateJitter` reading [T,B] (rad/s) along recorded body rates omega [T,B,3] (rad/s, body; sample 0
    at the envs' reset), as the deployed controller computes it each period."""
    T, B, _ = omega.shape
    j = RateJitter(B, dt, time_constant, omega.device)
    out = []
    for k in range(T):
        out.append(j.update(omega[k].float(), torch.full((B,), k, device=omega.device)))
    return torch.stack(out, 0)


def calm_jitter(checkpoint: str | os.PathLike | None = None, num_trials: int = 100, seed: int | None = None,
                device: str | torch.device = "cpu") -> Tensor:
    """Jitter samples (flat, rad/s) of the policy in `checkpoint` (None: the shipped one), flown with a fixed
    τ_rp on the calm reference case (`paper`, no disturbance; `seed` None: the setting's), after `SETTLE_S`."""
    cfg = resolve("paper", experiment="no", seed=seed, num_trials=num_trials, device=device)
    ctrl = XAdapController(checkpoint=checkpoint, jitter_schedule=False, device=device, dt=cfg.dt)
    res = harness.evaluate({"xadap": ctrl}, cfg)
    rec = res.controllers["xadap"].recording
    series = jitter_series(rec.omega, cfg.dt, ctrl.outer.jitter_time_constant)
    return series[round(SETTLE_S / cfg.dt):].flatten()


def band_from_calm(samples: Tensor) -> tuple[float, float]:
    """The band (low, high) rad/s from calm jitter samples: their `CALM_PERCENTILE` percentile rounded to
    0.01, and `BAND_WIDTH` above it."""
    if samples.numel() == 0 or not bool(torch.isfinite(samples).all()):
        raise ValueError("band_from_calm needs finite jitter samples (did the calm flights diverge?)")
    lo = round(float(torch.quantile(samples.double(), CALM_PERCENTILE / 100.0)), 2)
    return lo, round(lo + BAND_WIDTH, 2)


def write_scheduled(checkpoint: str | os.PathLike, out: str | os.PathLike, band: tuple[float, float],
                    tau_rp_jittery: float = DEPLOYED_TAU_RP_JITTERY, note: str = "") -> Path:
    """A copy of `checkpoint` at `out` whose outer loop carries the schedule (τ_rp up to `tau_rp_jittery` s
    over `band` rad/s), weights unchanged; `meta.jitter_band` records how the band was read."""
    policy, outer, blob = load_policy(checkpoint)
    outer = dataclasses.replace(outer, tau_rp_jittery=float(tau_rp_jittery), jitter_band=tuple(map(float, band)))
    meta = {**blob.get("meta", {}), "jitter_band": {
        "band": list(outer.jitter_band), "tau_rp_jittery": outer.tau_rp_jittery, "rule":
        f"{CALM_PERCENTILE:g}th percentile of the paper setting's no-disturbance jitter after {SETTLE_S:g} s, "
        f"rounded to 0.01, + {BAND_WIDTH:g} rad/s (policies.xadap.jitter_band)", "note": note}}
    return save_policy(out, policy, outer, float(blob["dt"]), meta, **deployment_settings(blob))


__all__ = ["BAND_WIDTH", "CALM_PERCENTILE", "SETTLE_S", "band_from_calm", "calm_jitter", "jitter_series",
           "write_scheduled"]
