"""MPC settings, the decision-vector layout and the warm-start shift.

Decision vector w = [x_0, u_0, x_1, u_1, …, u_{N−1}, x_N] (states x_k [NX], rotor thrusts u_k [NU] in N), bound
multipliers λ_x in the same layout, shooting-constraint multipliers λ_g = [λ_1 … λ_N] [N·NX].

Warm-start shift (`DecisionLayout.shift`): a solution computed at time t₀, reused at t₀ + s·Δt (s ≥ 0 in
intervals, Δt = horizon / N), has every stage sequence a_k (states, inputs and their multipliers) moved to
a_{k+s}, linearly interpolated between stages and clamped at the last stage (the last element is held). An
integer s is plain indexing (the solver's one-interval shift is s = 1). The multiplier of the pinned initial
state x_0 is zeroed (the solver re-derives it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from classical.mpc.model import NU, NX

__all__ = ["DecisionLayout", "MPCConfig", "MPCResult", "WarmStart", "shift_rows"]


@dataclass
class MPCConfig:
    """NMPC settings.

    Structural fields (change the generated code, hence the cache key): ``intervals``, ``rk4_steps_per_interval``,
    ``solver``, ``hessian``, ``compiler``, ``compiler_flags``. All other fields are runtime values (``horizon``
    and the weights are NLP parameters; ``max_iter``, ``tol`` and ``max_position_error`` are solver options or
    Python-side checks) and never trigger a recompilation.

    Default weights (diagonal; thrusts in N, attitude error = vector part of q_ref⁻¹⊗q ≈ half the angle):
    position (200, 200, 500), velocity 1, attitude (roll, pitch, yaw) (50, 50, 20), rates 1, thrust deviation
    from the feed-forward u_ref 5 per rotor; terminal weights equal to the stage weights. Chosen for this
    project (dominant position weight, light velocity / rate weights; checked on the hover / circle sequence of
    bench/mpc_solve.py), not copied from a paper.
    """

    horizon: float = 0.5  # s
    intervals: int = 10  # N
    rk4_steps_per_interval: int = 1
    solver: str = "fatrop"  # "fatrop", "sqpmethod" (SQP with the qrqp QP solver) or "ipopt"
    hessian: str = "exact"  # "exact" or "gauss-newton" ("exact-regularized": sqpmethod only)
    codegen: bool = True  # generate C + compile with gcc, cached per machine
    max_iter: int = 50  # NLP (SQP / interior-point) iterations per solve
    tol: float = 1e-6  # primal / dual tolerance of the NLP solver
    w_pos: tuple[float, float, float] = (200.0, 200.0, 500.0)
    w_vel: tuple[float, float, float] = (1.0, 1.0, 1.0)
    w_att: tuple[float, float, float] = (50.0, 50.0, 20.0)
    w_rate: tuple[float, float, float] = (1.0, 1.0, 1.0)
    w_thrust: tuple[float, float, float, float] = (5.0, 5.0, 5.0, 5.0)
    terminal_scale: float = 1.0  # Q_N = terminal_scale · Q
    max_position_error: float = 100.0  # m; references farther than this from x0 are refused (success=False)
    cache_dir: str | None = None  # None: default_cache_dir() (read when the solver is built)
    compiler: str = "gcc"
    compiler_flags: tuple[str, ...] = ("-O1", "-fPIC", "-shared")

    def weight_vector(self) -> np.ndarray:
        q = np.concatenate([self.w_pos, self.w_vel, self.w_att, self.w_rate]).astype(float)
        return np.concatenate([q, np.asarray(self.w_thrust, float), self.terminal_scale * q])


@dataclass
class WarmStart:
    """Primal and dual initial guess for a solve (decision-vector layout: `DecisionLayout`)."""

    x: np.ndarray  # decision vector [x_0, u_0, x_1, u_1, …, u_{N-1}, x_N]
    lam_x: np.ndarray  # bound multipliers, same layout
    lam_g: np.ndarray  # multipliers of the N shooting constraints [N·13]


@dataclass
class MPCResult:
    """Outcome of one solve. ``success``: the NLP solver converged (False also for refused inputs; the plans are
    then the warm start / references, finite and within the thrust limits)."""

    u0: np.ndarray  # [4] first rotor thrusts to apply
    u_plan: np.ndarray  # [N, 4]
    x_plan: np.ndarray  # [N+1, 13]
    success: bool
    iterations: int
    solve_time_s: float
    warm: WarmStart
    status: str = ""
    cost: float = float("nan")
    # the solution itself, unshifted, for controllers that re-solve more often than once per interval
    warm_unshifted: WarmStart | None = None


def shift_rows(a: np.ndarray, s: float) -> np.ndarray:
    """Rows of a [n, d] at positions k + s (k = 0..n−1), clamped at n − 1: linear interpolation between rows,
    exact indexing (a copy) where every position is a whole row."""
    n = a.shape[0]
    pos = np.minimum(np.arange(n) + s, n - 1)
    lo = np.floor(pos).astype(int)
    f = pos - lo
    if not f.any():
        return a[lo]
    hi = np.minimum(lo + 1, n - 1)
    f = f[:, None]
    return (1 - f) * a[lo] + f * a[hi]


class DecisionLayout:
    """Index arrays of the decision vector for N intervals: ix [N+1, NX] (states), iu [N, NU] (inputs);
    n_w = N·(NX+NU) + NX decision variables, n_g = N·NX shooting constraints."""

    def __init__(self, N: int) -> None:
        self.N = N
        stride = NX + NU
        self.ix = np.array([[k * stride + i for i in range(NX)] for k in range(N + 1)])
        self.iu = np.array([[k * stride + NX + i for i in range(NU)] for k in range(N)])
        self.n_w = N * stride + NX
        self.n_g = N * NX

    def shift(self, warm: WarmStart, s: float) -> WarmStart:
        """`warm` moved forward by s intervals (module doc)."""
        ix, iu = self.ix, self.iu
        w, lx = np.empty_like(warm.x), np.empty_like(warm.lam_x)
        w[ix] = shift_rows(warm.x[ix], s)
        w[iu] = shift_rows(warm.x[iu], s)
        lx[ix] = shift_rows(warm.lam_x[ix], s)
        lx[iu] = shift_rows(warm.lam_x[iu], s)
        lx[ix[0]] = 0.0  # x_0 is pinned by equal bounds: its multiplier is re-derived
        lg = shift_rows(warm.lam_g.reshape(self.N, NX), s).reshape(-1)
        return WarmStart(w, lx, lg)
