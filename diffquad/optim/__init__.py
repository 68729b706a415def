"""Reusable rollout optimisation: bounded parameter spaces, batched differentiable rollout losses, Adam
through the simulator and gradient-free baselines (CMA-ES, random search) under one simulated-seconds budget,
held-out scoring on another seed stream. Names no controller: what is optimised enters through the function
that turns parameter values into a `Flight` (gain tuning of any registered controller: `diffquad.optim.gains`,
`diffquad.optim.tune`; see docs/tuning.md)."""

from diffquad.optim.methods import GRADIENT_METHODS, METHODS, SearchConfig, SearchResult, search
from diffquad.optim.params import Affine, Log, Logit, Param, ParamSpace
from diffquad.optim.problem import Problem
from diffquad.optim.rollout import (
    Flight,
    GradConfig,
    LossConfig,
    Score,
    env_losses,
    flight_loss,
    flight_sim,
    fly_flight,
)
from diffquad.optim.streams import TrialStream, stream_seed

__all__ = ["GRADIENT_METHODS", "METHODS", "Affine", "Flight", "GradConfig", "Log", "Logit", "LossConfig",
           "Param", "ParamSpace", "Problem", "Score", "SearchConfig", "SearchResult", "TrialStream", "env_losses",
           "flight_loss", "flight_sim", "fly_flight", "search", "stream_seed"]
