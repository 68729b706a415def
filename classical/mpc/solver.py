"""Multiple-shooting nonlinear MPC for a quadrotor with rotor-thrust inputs (after Sun et al. 2022).

The optimal control problem, solved at every control step, is

    min   Σ_{k<N} ( ‖x_k ⊖ x_ref,k‖²_Q + ‖u_k − u_ref,k‖²_R ) + ‖x_N ⊖ x_ref,N‖²_{Q_N}
    s.t.  x_0 = x̂,   x_{k+1} = F(x_k, u_k; θ, Δt),   u_min ≤ u_k ≤ u_max,

with the 13-state rigid-body model (position, velocity, unit quaternion (w,x,y,z) body→world, body rates), the
four rotor thrusts as inputs, Δt = horizon / N and F = `rk4_steps_per_interval` classical RK4 steps. The state
error ⊖ is the plain difference for position, velocity and rates; for the attitude it is the vector part of
q_ref⁻¹ ⊗ q (‖·‖² = sin²(θ_err/2): smooth, invariant to the quaternion sign, per-axis weights in the reference
body frame: roll, pitch, yaw).

Everything that describes the vehicle or the task enters the NLP as a CasADi *parameter*: the reference model θ
(mass, inertia diagonal, arm length, arm angle β, k_thrust, k_torque, linear drag kd, thrust limits), Δt, the
cost weights and the per-stage references. One compiled solver therefore serves every environment, every sampled
model, every horizon length in seconds and every weight setting; only the number of intervals, the number of RK4
steps and the solver choice change the generated code.

Code generation and caching: `classical.mpc.codegen`. Without a working compiler the uncompiled
(virtual-machine) solver is used.

Default solver: ``fatrop`` (structure-exploiting interior point, Riccati-based) on the exact Hessian with code
generation — the fastest option that converged on every hover / circle-tracking / random-recovery solve in
``bench/mpc_solve.py`` (median ≈ 2.1 ms per warm-started solve for N = 10 on one core); SQP with qrqp was as fast
but failed on a third of the hard recoveries (indefinite QPs with the exact Hessian, slower with Gauss-Newton).
:meth:`MPCSolver.solve` never raises for numerical problems: failures are reported with ``success=False`` and
finite fall-back values.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

from classical.mpc import codegen
from classical.mpc.config import DecisionLayout, MPCConfig, MPCResult, WarmStart
from classical.mpc.model import (
    N_PARAMS,
    N_WEIGHTS,
    NU,
    NX,
    PARAM_INDEX,
    pack_params,
    rk4_function,
    state_error_function,
)

__all__ = ["MPCSolver"]

_SOLVERS = ("sqpmethod", "fatrop", "ipopt")


_DEFAULT_CONFIG = MPCConfig()


class MPCSolver:
    """Multiple-shooting NMPC; one (cached, compiled) solver for every vehicle parameter vector."""

    def __init__(self, config: MPCConfig = _DEFAULT_CONFIG):
        if config.solver not in _SOLVERS:
            raise ValueError(f"unknown solver {config.solver!r}; choose from {_SOLVERS}")
        if config.intervals < 1 or config.rk4_steps_per_interval < 1:
            raise ValueError("intervals and rk4_steps_per_interval must be ≥ 1")
        self.config = config = dataclasses.replace(
            config
        )  # private copy: later edits cannot desync the solver
        if any(w < 0 for w in config.weight_vector()):
            raise ValueError("cost weights must be ≥ 0")
        self.N = N = config.intervals
        self.layout = layout = DecisionLayout(N)
        self.n_w, self.n_g = layout.n_w, layout.n_g
        self._ix, self._iu = layout.ix, layout.iu  # index arrays into the decision vector
        self.library_path: Path | None = None
        self.compiled_now = False  # True when this instance ran the compiler
        self.build_time_s = 0.0
        t0 = time.perf_counter()
        self._solver = self._make_solver()
        self.build_time_s = time.perf_counter() - t0

    # -- construction -----------------------------------------------------------------------------------

    def _nlp(self) -> dict:
        N, cfg = self.N, self.config
        F = rk4_function(cfg.rk4_steps_per_interval)
        err = state_error_function()
        w = ca.MX.sym("w", self.n_w)
        theta = ca.MX.sym("theta", N_PARAMS)
        dt = ca.MX.sym("dt")
        wt = ca.MX.sym("weights", N_WEIGHTS)
        xref = ca.MX.sym("xref", NX, N + 1)
        uref = ca.MX.sym("uref", NU, N)
        w_q, w_r, w_qn = wt[0:12], wt[12:16], wt[16:28]
        xs = [w[self._ix[k, 0] : self._ix[k, 0] + NX] for k in range(N + 1)]
        us = [w[self._iu[k, 0] : self._iu[k, 0] + NU] for k in range(N)]
        cost = 0
        g = []
        for k in range(N):
            ek = err(xs[k], xref[:, k])
            du = us[k] - uref[:, k]
            cost += ca.dot(w_q, ek * ek) + ca.dot(w_r, du * du)
            g.append(xs[k + 1] - F(xs[k], us[k], theta, dt))  # fatrop wants x_{k+1} − F
        eN = err(xs[N], xref[:, N])
        cost += ca.dot(w_qn, eN * eN)
        p = ca.vertcat(theta, dt, wt, ca.vec(xref), ca.vec(uref))
        self.n_p = p.shape[0]
        return {"x": w, "p": p, "f": cost, "g": ca.vertcat(*g)}

    def _gauss_newton_hessian(self, nlp: dict, like: ca.Function | None = None) -> ca.Function:
        """Gauss-Newton ``nlp_hess_l``: the residuals are linear in w (the attitude error vec(q_ref⁻¹ ⊗ q) is
        linear in q), so the cost Hessian is exact and constant; only the dynamics' curvature λᵀ∇²g is dropped,
        which keeps every QP / KKT system convex. ``like``: the solver's own nlp_hess_l whose outputs
        (gradient of the Lagrangian, full or upper-triangular Hessian) are mirrored."""
        w, p, f, g = nlp["x"], nlp["p"], nlp["f"], nlp["g"]
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", self.n_g)
        H = lam_f * ca.hessian(f, w)[0]
        names = like.name_out() if like is not None else ["hess_gamma_x_x"]
        outs = []
        for n in names:
            if n.startswith("grad"):
                outs.append(ca.gradient(lam_f * f + ca.dot(lam_g, g), w))
            elif n.startswith("triu"):
                outs.append(ca.triu(H))
            else:
                outs.append(H)
        return ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], outs, ["x", "p", "lam_f", "lam_g"], names)

    def _solver_options(self, nlp: dict, compiled: bool) -> dict:
        """nlpsol options. ``compiled``: the NLP functions come from a generated library (which carries the
        Gauss-Newton Hessian itself). Uncompiled fatrop / ipopt take no user Hessian: they use the exact one."""
        opts = self._base_options(compiled)
        if self.config.hessian == "gauss-newton" and self.config.solver == "sqpmethod" and not compiled:
            opts["hess_lag"] = self._gauss_newton_hessian(nlp).expand()
        return opts

    def _base_options(self, compiled: bool) -> dict:
        opts = self._solver_specific_options(compiled)
        opts["show_eval_warnings"] = False  # NaN/inf in a trial step is handled by the solver (and reported)
        return opts

    def _solver_specific_options(self, compiled: bool) -> dict:
        cfg = self.config
        if cfg.solver == "sqpmethod":
            opts = {
                "qpsol": "qrqp",
                "qpsol_options": {
                    "print_iter": False,
                    "print_header": False,
                    "print_info": False,
                    "error_on_fail": False,
                },
                "hessian_approximation": "exact",
                "max_iter": cfg.max_iter,
                "tol_pr": cfg.tol,
                "tol_du": cfg.tol,
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
                "print_time": False,
                "error_on_fail": False,
            }
            if cfg.hessian != "gauss-newton":
                opts["convexify_strategy"] = "regularize" if cfg.hessian == "exact-regularized" else "none"
            if not compiled:
                opts["expand"] = True
            return opts
        if cfg.solver == "fatrop":
            return {
                "structure_detection": "auto",
                "equality": [True] * self.n_g,
                "fatrop": {"print_level": 0, "max_iter": cfg.max_iter, "tol": cfg.tol, "mu_init": 1e-2},
                "print_time": False,
                "error_on_fail": False,
                "expand": not compiled,
            }
        return {  # ipopt
            "ipopt": {
                "print_level": 0,
                "max_iter": cfg.max_iter,
                "tol": cfg.tol,
                "sb": "yes",
                "warm_start_init_point": "yes",
                "mu_init": 1e-2,
                "linear_solver": "mumps",
            },
            "print_time": False,
            "error_on_fail": False,
            "expand": not compiled,
        }

    def cache_key(self) -> str:
        """Name of this config's compiled library (`codegen.cache_key`: structural fields only)."""
        return codegen.cache_key(self.config)

    def _make_solver(self):
        cfg = self.config
        nlp = self._nlp()
        name = "diffquad_mpc"
        if not cfg.codegen:
            return ca.nlpsol(name, cfg.solver, nlp, self._solver_options(nlp, compiled=False))
        opts = self._solver_options(nlp, compiled=True)
        lib = codegen.library_path(cfg)
        if not lib.exists():
            try:
                codegen.compile_library(self._codegen_functions(nlp, opts), lib, cfg.compiler, cfg.compiler_flags)
                self.compiled_now = True
            except Exception as exc:  # noqa: BLE001  (no compiler, compile error, read-only cache, …)
                warnings.warn(
                    f"MPC code generation failed ({exc}); using the uncompiled solver", stacklevel=3
                )
                return ca.nlpsol(name, cfg.solver, nlp, self._solver_options(nlp, compiled=False))
        try:
            solver = ca.nlpsol(name, cfg.solver, str(lib), opts)
        except Exception as exc:  # noqa: BLE001
            warnings.warn(f"loading {lib} failed ({exc}); using the uncompiled solver", stacklevel=3)
            return ca.nlpsol(name, cfg.solver, nlp, self._solver_options(nlp, compiled=False))
        self.library_path = lib
        return solver

    def _codegen_functions(self, nlp: dict, opts: dict) -> list[ca.Function]:
        """All functions the solver evaluates (its oracle, plus a user Gauss-Newton Hessian), for one C file."""
        proto = ca.nlpsol("diffquad_mpc", self.config.solver, nlp, opts)
        funs = [ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]], ["x", "p"], ["f", "g"])]
        for fname in proto.get_function():
            fun = proto.get_function(fname)
            if fname == "nlp_hess_l" and self.config.hessian == "gauss-newton":
                fun = self._gauss_newton_hessian(nlp, like=fun)
            funs.append(fun)
        return funs

    # -- runtime ----------------------------------------------------------------------------------------

    pack_params = staticmethod(pack_params)  # θ from the vehicle values (`classical.mpc.model.pack_params`)

    def cold_start(self, x0: np.ndarray, x_ref: np.ndarray, u_ref: np.ndarray) -> WarmStart:
        """Initial guess without history: states follow the reference (x_0 = x0), inputs u_ref, zero duals."""
        w = np.zeros(self.n_w)
        w[self._ix] = x_ref
        w[self._ix[0]] = x0
        w[self._iu] = u_ref
        return WarmStart(w, np.zeros(self.n_w), np.zeros(self.n_g))

    def _shift(self, w: np.ndarray, lam_x: np.ndarray, lam_g: np.ndarray) -> WarmStart:
        """The warm start of the next solve: this one moved forward by one interval."""
        return self.layout.shift(WarmStart(w, lam_x, lam_g), 1)

    def solve(self, x0, x_ref, u_ref, params, warm: WarmStart | None = None) -> MPCResult:
        """Solve the OCP from state x0 [13] for references x_ref [N+1,13], u_ref [N,4] and model params θ.

        Never raises for numerical problems: non-finite inputs or solver failures give ``success=False`` with
        finite fall-back plans (the warm start / references, inputs clipped to the thrust limits).
        """
        N, cfg = self.N, self.config
        t0 = time.perf_counter()
        x0 = np.asarray(x0, float).reshape(NX)
        x_ref = np.asarray(x_ref, float).reshape(N + 1, NX)
        u_ref = np.asarray(u_ref, float).reshape(N, NU)
        params = np.asarray(params, float).reshape(N_PARAMS)
        u_lo, u_hi = params[PARAM_INDEX["u_min"]], params[PARAM_INDEX["u_max"]]

        def fallback(status: str, guess: WarmStart | None) -> MPCResult:
            return self._fallback(status, guess, x_ref, u_ref, u_lo, u_hi, t0)

        bad = self._input_problem(x0, x_ref, u_ref, params, u_lo, u_hi)
        if bad is not None:
            return fallback(bad, warm)
        x0 = x0.copy()
        x0[6:10] /= np.linalg.norm(x0[6:10])

        guess = warm if warm is not None else self.cold_start(x0, x_ref, u_ref)
        w0, lbw, ubw = self._bounds(x0, guess, u_lo, u_hi)
        p = np.concatenate(
            [params, [cfg.horizon / N], cfg.weight_vector(), x_ref.reshape(-1), u_ref.reshape(-1)]
        )
        try:
            sol = self._solver(
                x0=w0, p=p, lbx=lbw, ubx=ubw, lbg=0.0, ubg=0.0, lam_x0=guess.lam_x, lam_g0=guess.lam_g
            )
            stats = self._solver.stats()
        except Exception as exc:  # noqa: BLE001  (solve() must never raise; CasADi raises RuntimeError)
            return fallback(f"exception: {exc}"[:200], warm)
        w = np.asarray(sol["x"]).reshape(-1)
        lam_x = np.asarray(sol["lam_x"]).reshape(-1)
        lam_g = np.asarray(sol["lam_g"]).reshape(-1)
        status = str(stats.get("unified_return_status", stats.get("return_status", "")))
        success = bool(stats.get("success", False))
        iters = int(stats.get("iter_count", -1))
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(lam_x)) and np.all(np.isfinite(lam_g))):
            res = fallback(status or "non_finite", warm)
            res.iterations = iters
            return res
        u_plan = np.clip(w[self._iu], u_lo, u_hi)
        return MPCResult(
            u_plan[0].copy(),
            u_plan,
            w[self._ix].copy(),
            success,
            iters,
            time.perf_counter() - t0,
            self._shift(w, lam_x, lam_g),
            status,
            float(np.asarray(sol["f"]).reshape(-1)[0]),
            WarmStart(w, lam_x, lam_g),
        )

    def _input_problem(self, x0, x_ref, u_ref, params, u_lo, u_hi) -> str | None:
        """Why the inputs of `solve` cannot be solved for ("invalid_input": non-finite values, empty thrust
        range or a zero quaternion; "reference_out_of_range"), or None."""
        if not (
            np.all(np.isfinite(x0))
            and np.all(np.isfinite(x_ref))
            and np.all(np.isfinite(u_ref))
            and np.all(np.isfinite(params))
            and u_lo <= u_hi
        ):
            return "invalid_input"
        if np.linalg.norm(x0[6:10]) < 1e-9:
            return "invalid_input"
        if np.max(np.linalg.norm(x_ref[:, 0:3] - x0[0:3], axis=1)) > self.config.max_position_error:
            return "reference_out_of_range"
        return None

    def _bounds(self, x0, guess: WarmStart, u_lo, u_hi) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Initial point w0 (the guess with x_0 = x0, inputs clipped) and the bounds lbw / ubw (x_0 fixed,
        inputs within [u_lo, u_hi])."""
        w0 = guess.x.copy()
        w0[self._ix[0]] = x0
        lbw = np.full(self.n_w, -np.inf)
        ubw = np.full(self.n_w, np.inf)
        lbw[self._ix[0]] = ubw[self._ix[0]] = x0
        lbw[self._iu], ubw[self._iu] = u_lo, u_hi
        w0[self._iu] = np.clip(w0[self._iu], u_lo, u_hi)
        return w0, lbw, ubw

    def _fallback(self, status: str, guess: WarmStart | None, x_ref, u_ref, u_lo, u_hi, t0: float) -> MPCResult:
        """A finite failed result: the plan of `guess` (or of the references when it is missing or not finite),
        inputs clipped to the thrust limits."""
        base = guess if guess is not None and np.all(np.isfinite(guess.x)) else None
        if base is None:
            xr = np.nan_to_num(x_ref, nan=0.0, posinf=0.0, neginf=0.0)
            ur = np.nan_to_num(u_ref, nan=0.0, posinf=0.0, neginf=0.0)
            base = WarmStart(np.zeros(self.n_w), np.zeros(self.n_w), np.zeros(self.n_g))
            base.x[self._ix], base.x[self._iu] = xr, ur
        lo = u_lo if np.isfinite(u_lo) else 0.0
        hi = u_hi if np.isfinite(u_hi) and u_hi >= lo else lo
        u_plan = np.clip(base.x[self._iu], lo, hi)
        x_plan = base.x[self._ix].copy()
        return MPCResult(
            u_plan[0].copy(),
            u_plan,
            x_plan,
            False,
            0,
            time.perf_counter() - t0,
            self._shift(base.x, base.lam_x, base.lam_g),
            status,
        )
