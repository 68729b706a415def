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

Code generation: the NLP's functions (objective, constraints and their derivatives) are generated as C once,
compiled with gcc into a shared library and cached in ``$DIFFQUAD_CACHE`` (else ``$XDG_CACHE_HOME/diffquad/mpc``,
else ``~/.cache/diffquad/mpc``), named by a hash of the structural config, this file's source and the CasADi
version. Builds go to a temporary file first and are moved into place with ``os.replace`` so concurrent builds
never leave a corrupt library. Without a working compiler the uncompiled (virtual-machine) solver is used.

Default solver: ``fatrop`` (structure-exploiting interior point, Riccati-based) on the exact Hessian with code
generation — the fastest option that converged on every hover / circle-tracking / random-recovery solve in
``bench/mpc_solve.py`` (median ≈ 2.1 ms per warm-started solve for N = 10 on one core); SQP with qrqp was as fast
but failed on a third of the hard recoveries (indefinite QPs with the exact Hessian, slower with Gauss-Newton).
:meth:`MPCSolver.solve` never raises for numerical problems: failures are reported with ``success=False`` and
finite fall-back values.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import subprocess
import tempfile
import time
import uuid
import warnings
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from diffquad.core.constants import GRAVITY

__all__ = [
    "NU",
    "NX",
    "N_PARAMS",
    "PARAM_NAMES",
    "MPCConfig",
    "MPCResult",
    "MPCSolver",
    "WarmStart",
    "build_counter",
    "default_cache_dir",
    "quad_ode",
    "rk4_function",
    "state_error_function",
]

_CACHE_VERSION = "mpc-v1"

NX = 13  # pos[3], vel[3], quat (w,x,y,z)[4], rates[3]
NU = 4  # rotor thrusts [N]
PARAM_NAMES = (
    "mass",
    "Jxx",
    "Jyy",
    "Jzz",
    "arm_length",
    "beta",
    "k_thrust",
    "k_torque",
    "kd_x",
    "kd_y",
    "kd_z",
    "u_min",
    "u_max",
)
N_PARAMS = len(PARAM_NAMES)
# Cost-weight vector layout (diagonal entries): stage Q (pos 3, vel 3, att 3, rate 3), R (4), terminal Q_N (12).
N_WEIGHTS = 12 + 4 + 12

# Number of C compilations performed in this process (tests use it to check cache hits).
_BUILD_COUNT = 0


def build_counter() -> int:
    """How many times this process has compiled a solver library (cache misses)."""
    return _BUILD_COUNT


def default_cache_dir() -> Path:
    """Cache folder for compiled solvers: $DIFFQUAD_CACHE, else $XDG_CACHE_HOME/diffquad/mpc, else ~/.cache/…"""
    env = os.environ.get("DIFFQUAD_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "diffquad" / "mpc"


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
    """Primal and dual initial guess for the next solve (already shifted by one interval)."""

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


# ----------------------------------------------------------------------------------------------------------
# Model


def _quat_mul(a, b):
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return ca.vertcat(
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _quat_to_rotmat(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def quad_ode(x, u, p):
    """ẋ of the 13-state rigid-body model (CasADi symbolic; x [13], u [4] rotor thrusts, p [N_PARAMS])."""
    v, q, w = x[3:6], x[6:10], x[10:13]
    m, jx, jy, jz, arm, beta, kt, ktau = p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7]
    kd = p[8:11]
    ls, lc, c = arm * ca.sin(beta), arm * ca.cos(beta), ktau / kt
    thrust = u[0] + u[1] + u[2] + u[3]
    tau = ca.vertcat(
        ls * (u[0] - u[1] - u[2] + u[3]),
        lc * (-u[0] - u[1] + u[2] + u[3]),
        c * (u[0] - u[1] + u[2] - u[3]),
    )
    R = _quat_to_rotmat(q)
    drag = ca.mtimes(R, kd * ca.mtimes(R.T, v))
    acc = (thrust * R[:, 2] - drag) / m + ca.DM([0.0, 0.0, -GRAVITY])
    qdot = 0.5 * _quat_mul(q, ca.vertcat(0, w))
    J = ca.vertcat(jx, jy, jz)
    wdot = (tau - ca.cross(w, J * w)) / J
    return ca.vertcat(v, acc, qdot, wdot)


def rk4_function(steps: int = 1) -> ca.Function:
    """CasADi Function F(x, u, p, dt) → x⁺: `steps` classical RK4 steps of size dt/steps (SX)."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    p = ca.SX.sym("p", N_PARAMS)
    dt = ca.SX.sym("dt")
    h = dt / steps
    xk = x
    for _ in range(steps):
        k1 = quad_ode(xk, u, p)
        k2 = quad_ode(xk + 0.5 * h * k1, u, p)
        k3 = quad_ode(xk + 0.5 * h * k2, u, p)
        k4 = quad_ode(xk + h * k3, u, p)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("quad_rk4", [x, u, p, dt], [xk], ["x", "u", "p", "dt"], ["xf"])


def state_error_function() -> ca.Function:
    """e(x, x_ref) [12]: state error (position, velocity, vec(q_ref⁻¹ ⊗ q), rates); linear in x."""
    x = ca.SX.sym("x", NX)
    xr = ca.SX.sym("xr", NX)
    qr = xr[6:10]
    q_err = _quat_mul(ca.vertcat(qr[0], -qr[1], -qr[2], -qr[3]), x[6:10])
    e = ca.vertcat(x[0:6] - xr[0:6], q_err[1:4], x[10:13] - xr[10:13])
    return ca.Function("state_error", [x, xr], [e])


# ----------------------------------------------------------------------------------------------------------
# Solver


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
        self.n_w = N * (NX + NU) + NX
        self.n_g = N * NX
        # index arrays into the decision vector
        stride = NX + NU
        self._ix = np.array([[k * stride + i for i in range(NX)] for k in range(N + 1)])
        self._iu = np.array([[k * stride + NX + i for i in range(NU)] for k in range(N)])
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
        cfg = self.config
        src = Path(__file__).read_bytes()
        parts = [
            _CACHE_VERSION,
            ca.__version__,
            str(cfg.intervals),
            str(cfg.rk4_steps_per_interval),
            cfg.solver,
            cfg.hessian,
            cfg.compiler,
            " ".join(cfg.compiler_flags),
            hashlib.sha256(src).hexdigest(),
        ]
        return hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]

    def _make_solver(self):
        global _BUILD_COUNT
        cfg = self.config
        nlp = self._nlp()
        name = "diffquad_mpc"
        if not cfg.codegen:
            return ca.nlpsol(name, cfg.solver, nlp, self._solver_options(nlp, compiled=False))
        opts = self._solver_options(nlp, compiled=True)
        cache = Path(cfg.cache_dir).expanduser() if cfg.cache_dir else default_cache_dir()
        lib = (
            cache / f"mpc_{cfg.solver}_N{cfg.intervals}_rk{cfg.rk4_steps_per_interval}_{self.cache_key()}.so"
        )
        if not lib.exists():
            try:
                self._compile(nlp, opts, lib)
                _BUILD_COUNT += 1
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

    def _compile(self, nlp: dict, opts: dict, lib: Path) -> None:
        cfg = self.config
        if shutil.which(cfg.compiler) is None:
            raise RuntimeError(f"compiler {cfg.compiler!r} not found")
        lib.parent.mkdir(parents=True, exist_ok=True)
        proto = ca.nlpsol("diffquad_mpc", cfg.solver, nlp, opts)
        with tempfile.TemporaryDirectory(prefix="diffquad_mpc_") as tmp:
            # All functions the solver evaluates (its oracle, plus a user Gauss-Newton Hessian) in one C file;
            # nlpsol(name, solver, "lib.so", opts) looks them up by name.
            cg = ca.CodeGenerator("mpc_nlp.c", {"with_header": False})
            cg.add(ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]], ["x", "p"], ["f", "g"]))
            for fname in proto.get_function():
                fun = proto.get_function(fname)
                if fname == "nlp_hess_l" and cfg.hessian == "gauss-newton":
                    fun = self._gauss_newton_hessian(nlp, like=fun)
                cg.add(fun)
            cg.generate(tmp + os.sep)
            tmp_lib = lib.parent / f".{lib.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp"
            try:
                subprocess.run(
                    [
                        cfg.compiler,
                        *cfg.compiler_flags,
                        str(Path(tmp) / "mpc_nlp.c"),
                        "-o",
                        str(tmp_lib),
                        "-lm",
                    ],
                    check=True,
                    capture_output=True,
                    text=True,
                )
                os.replace(tmp_lib, lib)
            except subprocess.CalledProcessError as exc:
                raise RuntimeError(f"{cfg.compiler} failed: {exc.stderr[-2000:]}") from exc
            finally:
                if tmp_lib.exists():
                    tmp_lib.unlink()

    # -- runtime ----------------------------------------------------------------------------------------

    @staticmethod
    def pack_params(
        mass, inertia_diag, arm_length, beta, k_thrust, k_torque, drag, u_min, u_max
    ) -> np.ndarray:
        """Reference-model parameter vector θ [N_PARAMS] (layout: PARAM_NAMES). beta in radians."""
        inertia = np.broadcast_to(np.asarray(inertia_diag, float), (3,))
        kd = np.broadcast_to(np.asarray(drag, float), (3,))
        return np.array(
            [
                float(mass),
                *inertia,
                float(arm_length),
                float(beta),
                float(k_thrust),
                float(k_torque),
                *kd,
                float(u_min),
                float(u_max),
            ]
        )

    def cold_start(self, x0: np.ndarray, x_ref: np.ndarray, u_ref: np.ndarray) -> WarmStart:
        """Initial guess without history: states follow the reference (x_0 = x0), inputs u_ref, zero duals."""
        w = np.zeros(self.n_w)
        w[self._ix] = x_ref
        w[self._ix[0]] = x0
        w[self._iu] = u_ref
        return WarmStart(w, np.zeros(self.n_w), np.zeros(self.n_g))

    def _shift(self, w: np.ndarray, lam_x: np.ndarray, lam_g: np.ndarray) -> WarmStart:
        N = self.N
        xs, us = w[self._ix], w[self._iu]
        lxs, lus = lam_x[self._ix], lam_x[self._iu]
        lg = lam_g.reshape(N, NX)
        w2, lx2 = np.empty_like(w), np.empty_like(lam_x)
        w2[self._ix] = np.concatenate([xs[1:], xs[-1:]])
        w2[self._iu] = np.concatenate([us[1:], us[-1:]])
        lx2[self._ix] = np.concatenate([lxs[1:], lxs[-1:]])
        lx2[self._iu] = np.concatenate([lus[1:], lus[-1:]])
        lx2[self._ix[0]] = 0.0  # x_0 is pinned by equal bounds: its multiplier is re-derived
        lg2 = np.concatenate([lg[1:], lg[-1:]]).reshape(-1)
        return WarmStart(w2, lx2, lg2)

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
        u_lo, u_hi = params[11], params[12]

        def fallback(status: str, guess: WarmStart | None) -> MPCResult:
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

        if not (
            np.all(np.isfinite(x0))
            and np.all(np.isfinite(x_ref))
            and np.all(np.isfinite(u_ref))
            and np.all(np.isfinite(params))
            and u_lo <= u_hi
        ):
            return fallback("invalid_input", warm)
        qn = np.linalg.norm(x0[6:10])
        if qn < 1e-9:
            return fallback("invalid_input", warm)
        if np.max(np.linalg.norm(x_ref[:, 0:3] - x0[0:3], axis=1)) > cfg.max_position_error:
            return fallback("reference_out_of_range", warm)
        x0 = x0.copy()
        x0[6:10] /= qn

        guess = warm if warm is not None else self.cold_start(x0, x_ref, u_ref)
        w0 = guess.x.copy()
        w0[self._ix[0]] = x0
        lbw = np.full(self.n_w, -np.inf)
        ubw = np.full(self.n_w, np.inf)
        lbw[self._ix[0]] = ubw[self._ix[0]] = x0
        lbw[self._iu], ubw[self._iu] = u_lo, u_hi
        w0[self._iu] = np.clip(w0[self._iu], u_lo, u_hi)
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


def preset_solver_kwargs(name: str = "large_quad") -> dict:
    """`pack_params` keyword arguments of a vehicle preset (`diffquad.core.params.PRESETS`, diagonal inertia),
    with the rotor thrust bounds k_t·ω_min² … k_t·ω_max²: for benchmarks and tests of the bare solver."""
    from diffquad.core.vehicles import PRESETS

    p = PRESETS[name]
    J = p["inertia"]
    diag = tuple(J[i][i] for i in range(3)) if isinstance(J[0], (list, tuple)) else tuple(J)
    drag = p.get("drag", 0.0)
    return {
        "mass": p["mass"], "inertia_diag": diag, "arm_length": p["arm_length"], "beta": p["beta"],
        "k_thrust": p["k_thrust"], "k_torque": p["k_torque"],
        "drag": tuple(drag) if isinstance(drag, (list, tuple)) else (drag,) * 3,
        "u_min": p["k_thrust"] * p.get("omega_min", 0.0) ** 2, "u_max": p["k_thrust"] * p["omega_max"] ** 2,
    }
