"""Which held-out checkpoint a tuning run writes: the lowest-loss one that keeps the start's robustness.

The search (`diffquad.optim.methods.search`) scores the current gains on the held-out trials every few
iterations; its loss is an average over the robust objective's draws, so a checkpoint can lower it while it
gives up delay margin or heading accuracy on the nominal vehicle (a stiffer loop that tracks better at a
delay of zero to two periods and worse at three). With selection on (`SelectConfig`, the robust default),
the candidates — every checkpoint after the start that flies the highest latency level reached, the level
the search's own best is chosen at — and the start fly, stacked on paired trials, a selection set drawn from
the run seed's own stream "select" (`selection_seed`; never the report seed, `eval/run.py`'s 42 or any
other stream of the tuner):

* `trials` trials of `duration` s of the run's experiment (its own draws, no robust perturbation): position
  RMSE, heading error and success, as `eval/run.py --experiment E` measures them;
* the delay-margin test on its five trajectories (`diffquad.evaluation.experiments.delay_margin`, up to
  `max_delay` s), in the same flight as the trials (`compare_gains`).

A candidate is *admissible* when its success rate is no lower than the start's, its heading error is no
larger than the start's and its delay margin on every trajectory is at least min(the start's there,
`margin_goal`) — the start's robustness, or the goal of 0.05 s where the start has more. The written gains
are the admissible candidate of lowest held-out loss; where none is admissible, the candidate with the
fewest failed conditions (ties: the lower held-out loss), and the record says so. The lowest-loss candidate
is flown first (with the start); the others, stacked in one batch, only when it is not admissible. The
measurement is not charged to the search's budget.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from diffquad.optim.compare import GOAL_DELAY_MARGIN, compare_gains
from diffquad.optim.streams import stream_seed

#: the delay-margin test's largest delay in the selection (s): beyond the margins tuned gains reach
SELECT_MAX_DELAY = 0.12


@dataclass(frozen=True)
class SelectConfig:
    """`trials` selection trials of the run's experiment (and the delay-margin test up to `max_delay` s);
    a checkpoint must keep min(start's margin, `margin_goal`) s on every trajectory and a heading error ≤
    `heading_factor` × the start's (module docstring)."""

    trials: int = 100
    max_delay: float = SELECT_MAX_DELAY
    margin_goal: float = GOAL_DELAY_MARGIN
    heading_factor: float = 1.0

    def __post_init__(self) -> None:
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or self.trials < 1:
            raise ValueError(f"select_trials must be an integer ≥ 1, got {self.trials!r}")
        for name in ("max_delay", "margin_goal", "heading_factor"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"selection {name} must be a finite number > 0, got {v!r}")


def selection_seed(seed: int) -> int:
    """The selection set's seed for tuning seed `seed`: stream "select" of `stream_seed`."""
    return stream_seed(seed, "select")


def checks(report: Mapping[str, Any], label: str, cfg: SelectConfig, start: str = "start") -> dict[str, bool]:
    """The admissibility conditions of gain set `label` against `start` in a `compare_gains` report of one
    experiment and the delay margin: {"success", "heading", "margin"}."""
    (per,) = report["experiments"].values()
    s, t = per[start], per[label]
    hs, ht = s["heading_err_mean_deg"], t["heading_err_mean_deg"]
    dm = report["delay_margin"]["margins"]
    return {
        "success": t["success_rate"] >= s["success_rate"],
        "heading": ht is not None and hs is not None and math.isfinite(ht) and ht <= cfg.heading_factor * hs + 1e-12,
        "margin": all(dm[label][k] >= min(dm[start][k], cfg.margin_goal) - 1e-9 for k in dm[start]),
    }


def choose(losses: Sequence[float], passed: Sequence[Mapping[str, bool]]) -> tuple[int, bool]:
    """Index of the chosen candidate (held-out `losses`, their `checks`) and whether it is admissible."""
    def key(i: int) -> tuple[int, float]:
        loss = losses[i] if math.isfinite(losses[i]) else math.inf
        return sum(not v for v in passed[i].values()), loss

    best = min(range(len(losses)), key=key)
    return best, all(passed[best].values())


def select(info: Any, start: Mapping[str, Any], candidates: Sequence[Mapping[str, Any]],
           losses: Sequence[float], *, setting: Any, experiment: str, trajectory: str, seed: int,
           duration: float, cfg: SelectConfig, device: str = "cpu") -> dict[str, Any]:
    """Fly `start` and the candidates (gains of controller `info`) on the selection set of tuning seed `seed`
    and choose one (module docstring): the lowest-loss candidate first, with the start; the others, stacked
    with the start again, only if it is not admissible. JSON-able: {"seed", "index" (into `candidates`),
    "admissible", "start": {"rmse", "heading_deg", "success", "margins"}, "candidates": [{"loss", ...,
    "checks"} or {"loss"} where not flown], "wall_s", "cpu_s"}."""
    if not candidates:
        raise ValueError("selection needs at least one candidate checkpoint")
    order = sorted(range(len(candidates)), key=lambda i: losses[i] if math.isfinite(losses[i]) else math.inf)
    rows: list[dict[str, Any]] = [{"loss": v} for v in losses]
    wall = cpu = 0.0
    start_row: dict[str, Any] = {}
    for batch in ([order[0]], order[1:]):
        if not batch:
            break
        labels = [f"c{i}" for i in batch]
        rep = compare_gains(info, {"start": start, **{lb: candidates[i] for lb, i in zip(labels, batch)}},
                            setting=setting, trajectory=trajectory, num_trials=cfg.trials,
                            seed=selection_seed(seed), duration=duration, max_delay=cfg.max_delay,
                            experiments=(experiment,), device=device)
        wall, cpu = wall + rep["wall_s"], cpu + rep["cpu_s"]
        start_row = start_row or _row(rep, "start")
        for lb, i in zip(labels, batch):
            rows[i].update(_row(rep, lb), checks=checks(rep, lb, cfg))
        if all(rows[order[0]]["checks"].values()):
            break
    flown = [i for i in range(len(rows)) if "checks" in rows[i]]
    k, ok = choose([losses[i] for i in flown], [rows[i]["checks"] for i in flown])
    return {"seed": selection_seed(seed), "trials": cfg.trials, "experiment": experiment, "index": flown[k],
            "admissible": ok, "start": start_row, "candidates": rows, "wall_s": wall, "cpu_s": cpu}


def _row(rep: Mapping[str, Any], label: str) -> dict[str, Any]:
    (per,) = rep["experiments"].values()
    return {"rmse": per[label]["pos_rmse_mean"], "heading_deg": per[label]["heading_err_mean_deg"],
            "success": per[label]["success_rate"], "margins": rep["delay_margin"]["margins"][label]}


__all__ = ["SELECT_MAX_DELAY", "SelectConfig", "checks", "choose", "select", "selection_seed"]
