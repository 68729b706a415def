"""Nonlinear MPC controllers `mpc` and `l1mpc` (design: `classical.mpc.controller`, numbers: docs/mpc.md).

Modules, each importing only those above it:

    model       state / input / parameter layout (PARAM_NAMES, PARAM_INDEX), the CasADi rigid-body ODE, RK4,
                state error, pack_params, preset_solver_kwargs
    config      MPCConfig, WarmStart, MPCResult, the decision-vector layout and the warm-start shift
    codegen     cache folder, cache key, build counter, C generation + compile + atomic install
    solver      MPCSolver: the multiple-shooting NLP, solver options, the runtime solve
    gains       MPCGains, L1MPCGains
    references  horizon references (flatness of the reference model), Taylor extrapolation
    shard       per-env solver state of a block of envs
    workers     worker processes, one shard each
    controller  MPCController (`mpc`), L1MPCController (`l1mpc`)

Importing the package imports CasADi (the solver is needed by every controller).
"""

from classical.mpc.codegen import build_counter, default_cache_dir
from classical.mpc.config import DecisionLayout, MPCConfig, MPCResult, WarmStart
from classical.mpc.controller import L1MPCController, MPCController
from classical.mpc.gains import L1MPCGains, MPCGains
from classical.mpc.model import (
    N_PARAMS,
    N_WEIGHTS,
    NU,
    NX,
    PARAM_INDEX,
    PARAM_NAMES,
    pack_params,
    preset_solver_kwargs,
    quad_ode,
    rk4_function,
    state_error_function,
)
from classical.mpc.references import horizon_references
from classical.mpc.solver import MPCSolver

__all__ = [
    "NU",
    "NX",
    "N_PARAMS",
    "N_WEIGHTS",
    "PARAM_INDEX",
    "PARAM_NAMES",
    "DecisionLayout",
    "L1MPCController",
    "L1MPCGains",
    "MPCConfig",
    "MPCController",
    "MPCGains",
    "MPCResult",
    "MPCSolver",
    "WarmStart",
    "build_counter",
    "default_cache_dir",
    "horizon_references",
    "pack_params",
    "preset_solver_kwargs",
    "quad_ode",
    "rk4_function",
    "state_error_function",
]
