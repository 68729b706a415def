"""The evaluation harness (controller-agnostic): one import for the whole evaluation API.

It is split along its seams; this module re-exports their public names:
- `diffquad.evaluation.resolve`: `resolve` and the run record `RunConfig` (validated once);
- `diffquad.evaluation.config`: seed streams, `InputError`;
- `diffquad.evaluation.trials`: the paired trials of a run (`make_trials`, `Trials`);
- `diffquad.evaluation.stacking`: flying several controllers on the same trials (`fly_controllers`);
- `diffquad.evaluation.experiments`: `evaluate`, `when2fail`, `delay_margin` and their result types;
- `diffquad.evaluation.concat`: several runs' trials in one flight (`evaluate_runs`, `concat_trials`).
This package never imports a controller package.
"""

from diffquad.evaluation.concat import ConcatTrials, concat_trials, evaluate_runs
from diffquad.evaluation.config import InputError, derive_seed
from diffquad.evaluation.experiments import (
    DELAY_TRAJECTORIES,
    HOVER_OFFSET,
    RANDOM_LEVELS,
    ControllerResult,
    DelayMarginResult,
    EvalResult,
    When2FailResult,
    delay_margin,
    delay_trajectory,
    evaluate,
    evaluate_trials,
    intensity_grid,
    score,
    sweep_intensities,
    when2fail,
)
from diffquad.evaluation.metrics import E_MAX
from diffquad.evaluation.resolve import RunConfig, resolve
from diffquad.evaluation.stacking import ControllerSpec, fly_controllers, steps_per_flight
from diffquad.evaluation.trials import ACCEL_MARGIN, Trials, make_trials, max_accel_of, sample_trajectory
from diffquad.trajectories import Trajectory

__all__ = [
    "ACCEL_MARGIN",
    "DELAY_TRAJECTORIES",
    "E_MAX",
    "HOVER_OFFSET",
    "RANDOM_LEVELS",
    "ConcatTrials",
    "ControllerResult",
    "ControllerSpec",
    "DelayMarginResult",
    "EvalResult",
    "InputError",
    "RunConfig",
    "Trajectory",
    "Trials",
    "When2FailResult",
    "concat_trials",
    "delay_margin",
    "delay_trajectory",
    "derive_seed",
    "evaluate",
    "evaluate_runs",
    "evaluate_trials",
    "fly_controllers",
    "intensity_grid",
    "make_trials",
    "resolve",
    "max_accel_of",
    "sample_trajectory",
    "score",
    "steps_per_flight",
    "sweep_intensities",
    "when2fail",
]
