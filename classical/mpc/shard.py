"""Solver state of a contiguous block of envs (`Shard`): runs in the main process or in a worker; pure numpy.

Per env: the solver parameter vector θ (`classical.mpc.model.PARAM_NAMES`), the current plan (rotor thrusts
[N, 4], N) and its age (control calls since it was computed), and the last converged solution. Between solves
the command follows the plan at the current time (u_plan[⌊age·dt/Δt⌋], Δt = horizon / N: the plan's own
zero-order hold). Warm start ("shift"): the last converged solution moved forward by s = age·dt/Δt intervals
(`DecisionLayout.shift`: linear interpolation on the stage grid); unshifted at s = 0, a cold start past the
horizon (s ≥ N) or after a failure. A failed solve keeps the previous plan (advanced in time; after its end the
last input is held); without any plan yet, the feed-forward u_ref (non-finite entries: the hover thrust m g / 4),
clipped to the thrust bounds.
"""

from __future__ import annotations

import time

import numpy as np

from classical.mpc.config import MPCConfig, WarmStart
from classical.mpc.model import N_PARAMS, NU, PARAM_INDEX
from classical.mpc.solver import MPCSolver
from diffquad.core.constants import GRAVITY

__all__ = ["Shard"]

_MASS, _U_MIN, _U_MAX = PARAM_INDEX["mass"], PARAM_INDEX["u_min"], PARAM_INDEX["u_max"]


class Shard:
    """Solver state of a contiguous block of envs: the (shared) solver, per-env parameters, the current plan
    and the last converged solution. Runs in the main process (serial) or in a worker; pure numpy."""

    def __init__(self, config: MPCConfig, dt: float, solver: MPCSolver | None = None, warm_start: str = "shift"
                 ) -> None:
        self.warm_start = warm_start
        self.solver = solver if solver is not None else MPCSolver(config)
        self.N = N = self.solver.N
        self.h = self.solver.config.horizon / N
        self.dt = float(dt)
        self.reset(np.zeros((0, N_PARAMS)), None)

    def reset(self, params: np.ndarray, mask: np.ndarray | None) -> None:
        b = params.shape[0]
        if mask is None or getattr(self, "params", np.zeros((0, N_PARAMS))).shape[0] != b:
            self.params = params.copy()
            self.plan = np.zeros((b, self.N, NU))
            self.age = np.zeros(b, dtype=np.int64)
            self.has_plan = np.zeros(b, dtype=bool)
            self.sol: list[WarmStart | None] = [None] * b
            return
        for i in np.flatnonzero(mask):
            self.params[i] = params[i]
            self.plan[i] = 0.0
            self.age[i] = 0
            self.has_plan[i] = False
            self.sol[i] = None

    def _warm(self, i: int) -> WarmStart | None:
        sol = self.sol[i]
        if sol is None or self.warm_start == "cold":
            return None
        if self.warm_start == "unshifted":
            return sol
        s = self.age[i] * self.dt / self.h
        if s >= self.N:
            return None
        if s < 1e-9:
            return sol
        return self.solver.layout.shift(sol, s)

    def step(self, solve: np.ndarray, x0: np.ndarray, x_ref: np.ndarray | None, u_ref: np.ndarray | None):
        """One control call for every env of the shard. solve [b] bool: re-solve now (x0 [b,13], x_ref
        [b,N+1,13], u_ref [b,N,4] needed then). Returns (u [b,4] rotor thrusts to apply now, ok [b] bool (a
        solve converged), time_s [b], iters [b]) — ok/time/iters only meaningful where `solve`."""
        b = solve.shape[0]
        ok = np.zeros(b, dtype=bool)
        t_s = np.zeros(b)
        iters = np.zeros(b, dtype=np.int64)
        self.age += 1
        for i in np.flatnonzero(solve):
            t0 = time.perf_counter()
            try:
                res = self.solver.solve(x0[i], x_ref[i], u_ref[i], self.params[i], self._warm(i))
                good = bool(res.success) and np.all(np.isfinite(res.u_plan))
                iters[i] = res.iterations
                t_s[i] = res.solve_time_s
            except Exception:  # noqa: BLE001  (solve() should not raise; never let it escape)
                good, res = False, None
                t_s[i] = time.perf_counter() - t0
            ok[i] = good
            if good:
                self.plan[i] = res.u_plan
                self.sol[i] = res.warm_unshifted if res.warm_unshifted is not None else None
                self.age[i] = 0
                self.has_plan[i] = True
            else:
                self.sol[i] = None  # next solve starts cold
                if not self.has_plan[i]:  # nothing flown yet: the feed-forward, else the hover thrust
                    hover = self.params[i, _MASS] * GRAVITY / NU
                    ur = u_ref[i] if u_ref is not None else np.full((self.N, NU), np.nan)
                    ur = np.where(np.isfinite(ur), ur, hover)
                    self.plan[i] = np.clip(ur, self.params[i, _U_MIN], self.params[i, _U_MAX])
                    self.age[i] = 0
                    self.has_plan[i] = True
        idx = np.minimum(np.floor(self.age * self.dt / self.h + 1e-9).astype(np.int64), self.N - 1)
        u = self.plan[np.arange(b), idx]
        return u, ok, t_s, iters
