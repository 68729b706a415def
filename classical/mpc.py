"""`mpc` (after Sun et al. 2022, "A comparative study of nonlinear MPC and differential-flatness-based control
for quadrotor agile flight") and `l1mpc` (after Tao et al. 2024: the MPC's thrust/moment output plus the L1
adaptive augmentation of `classical.l1geo`).

Design (docs/mpc.md has the numbers):

* One compiled NMPC (`classical.mpc_solver.MPCSolver`: multiple shooting, fatrop, generated C cached per
  machine) serves every env. Everything about the vehicle enters it as a parameter vector packed per env from
  the *reference* model at `reset` (`MPCSolver.pack_params`), so every sampled model uncertainty reaches the
  MPC. Each env has its own warm-start state; `__call__` loops over the envs (CasADi is not batched), or hands
  contiguous shards of envs to worker processes (``workers=N``), each with its own solver instance.
* References over the horizon (stage times t + k·Δt, Δt = horizon / N, k = 0..N): if a trajectory was given
  with `set_trajectory(traj)` (a callable of per-env time [B] → flat outputs, as `fly` uses), it is sampled at
  the stage times; otherwise the current `ref` is extrapolated with its derivatives (Taylor to 4th order in
  position: p + vτ + aτ²/2 + jτ³/6 + sτ⁴/24 and consistently for vel, acc, jerk; yaw to 2nd order). The stage
  states (attitude, body rates) and the feed-forward rotor thrusts u_ref = G⁻¹ [T, J Ω̇ + Ω × JΩ] come from
  differential flatness (`diffquad.control.flatness`) of the reference model, with its linear drag R diag(k_d) Rᵀ v in
  the thrust vector (R from a first drag-free pass). Reference quaternions are sign-aligned with the
  measured one and along the horizon.
* Re-solve at `solve_rate_hz` (default 50 Hz: every 2nd call at dt = 0.01 s). Between solves the command
  follows the last plan at the current time (u_plan[⌊age/Δt⌋]: the plan's own zero-order hold; with the default
  Δt = 0.05 s this is u_0). Warm start: the last converged solution moved forward by the time since it was
  computed (linear interpolation of states, inputs and multipliers on the stage grid; unshifted when re-solving
  at the same instant, a cold start past the horizon or after a failure).
* A failed solve (no convergence, non-finite inputs such as a NaN state, a reference beyond
  `MPCConfig.max_position_error`, a solver exception, a dead worker) is counted per env and the env keeps
  flying its previous plan, advanced in time (after the plan's end its last input is held); without any plan
  yet, the feed-forward u_ref. Nothing escapes `__call__` once `reset` has been called.
* Output level THRUST_MOMENTS: the four planned rotor thrusts u → (T, τ) = G u with the reference model's G
  (the harness maps them back with G⁻¹, so without L1 the rotors get exactly u). `l1mpc` adds the L1 correction
  (`L1Augmentation.update`) to that command, limited by `ThrustMomentLimiter` of the reference model.

Gains: `MPCGains` (the diagonal cost weights: w_pos, w_vel, w_att, w_rate, w_thrust and terminal_scale, same
meaning and defaults as `MPCConfig`), loadable from JSON like every `Gains`; given, they replace the weights of
`config`; None keeps `config`'s weights. `L1MPCGains` adds the `L1Config` parameters. Weights are shared by all
envs (the solver takes one weight vector per solve; per-env weights are refused).

Known simplifications: the MPC model has no motor lag, a diagonal inertia and its rotors about the body origin
(the reference model's off-diagonal inertia and COM offset are ignored by the MPC; the thrust → wrench
conversion uses the reference G); per-rotor motor effectiveness only enters the thrust bounds (the tightest
rotor's range is used for all four).
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import time
import warnings
import weakref
from dataclasses import dataclass, fields
from types import SimpleNamespace
from typing import Any, ClassVar, Self

import numpy as np
import torch
from torch import Tensor

from classical.gains import Gains, as_gains, gain
from classical.geo import ThrustMomentLimiter
from classical.l1geo import L1Augmentation, L1Config
from classical.mpc_solver import NU, NX, MPCConfig, MPCSolver, WarmStart
from diffquad.control.controller import THRUST_MOMENTS, Command, Observation
from diffquad.control.flatness import thrust_vector_attitude
from diffquad.core.batch import env_mask
from diffquad.core.constants import GRAVITY
from diffquad.core.params import QuadParams
from diffquad.core.rotation import rotmat_to_quat

__all__ = ["L1MPCController", "L1MPCGains", "MPCController", "MPCGains", "horizon_references"]

_DEFAULT_CFG = MPCConfig()
_WARM_STARTS = ("shift", "unshifted", "cold")
_DUE = np.iinfo(np.int64).max // 4  # "calls since the last solve" of an env that must solve at its next call


# ====================================================================== gains
@dataclass(eq=False)
class MPCGains(Gains):
    """MPC cost weights (diagonal, ≥ 0; defaults = `MPCConfig`'s): w_pos (3,) 1/m², w_vel (3,) s²/m², w_att
    (3,) on vec(q_ref⁻¹ ⊗ q) (roll, pitch, yaw), w_rate (3,) s²/rad², w_thrust (4,) 1/N² on u − u_ref,
    terminal_scale () Q_N = terminal_scale · Q."""

    w_pos: Tensor = gain(*_DEFAULT_CFG.w_pos)
    w_vel: Tensor = gain(*_DEFAULT_CFG.w_vel)
    w_att: Tensor = gain(*_DEFAULT_CFG.w_att)
    w_rate: Tensor = gain(*_DEFAULT_CFG.w_rate)
    w_thrust: Tensor = gain(*_DEFAULT_CFG.w_thrust)
    terminal_scale: Tensor = gain(_DEFAULT_CFG.terminal_scale)

    SHAPES: ClassVar[dict[str, tuple[int, ...]]] = {
        "w_pos": (3,), "w_vel": (3,), "w_att": (3,), "w_rate": (3,), "w_thrust": (4,), "terminal_scale": (),
    }
    DOC: ClassVar[dict[str, str]] = {
        "w_pos": "position error weight, 1/m^2, world axes",
        "w_vel": "velocity error weight, s^2/m^2, world axes",
        "w_att": "attitude error weight on vec(q_ref^-1 q) (roll, pitch, yaw)",
        "w_rate": "body-rate error weight, s^2/rad^2",
        "w_thrust": "rotor-thrust deviation weight (u - u_ref), 1/N^2",
        "terminal_scale": "terminal weights Q_N = terminal_scale * Q",
    }

    def apply_to(self, config: MPCConfig) -> MPCConfig:
        """A copy of `config` with these weights (per-env weights are refused: one weight vector per solve)."""
        vals: dict[str, Any] = {}
        for name in MPCGains.SHAPES:
            v = getattr(self, name).detach().cpu().double()
            if v.dim() > len(self.SHAPES[name]):
                if v.shape[0] != 1:
                    raise ValueError(f"{type(self).__name__}.{name}: per-env MPC weights are not supported "
                                     f"(shape {tuple(v.shape)}); give one value for all envs")
                v = v[0]
            vals[name] = float(v) if name == "terminal_scale" else tuple(float(x) for x in v.reshape(-1))
        return dataclasses.replace(config, **vals)


_L1_FIELDS = {f.name: f for f in fields(L1Config)}


@dataclass(eq=False)
class L1MPCGains(MPCGains):
    """`MPCGains` plus the `L1Config` parameters (same names, units and defaults as `classical.l1geo`)."""

    as_v: Tensor = dataclasses.field(default_factory=_L1_FIELDS["as_v"].default_factory)
    as_w: Tensor = dataclasses.field(default_factory=_L1_FIELDS["as_w"].default_factory)
    w_thrust_lp: Tensor = dataclasses.field(default_factory=_L1_FIELDS["w_thrust"].default_factory)
    w_moment1: Tensor = dataclasses.field(default_factory=_L1_FIELDS["w_moment1"].default_factory)
    w_moment2: Tensor = dataclasses.field(default_factory=_L1_FIELDS["w_moment2"].default_factory)

    # L1Config's `w_thrust` (low-pass bandwidth) is called `w_thrust_lp` here: `w_thrust` is the MPC weight.
    _L1_RENAME: ClassVar[dict[str, str]] = {"w_thrust_lp": "w_thrust"}
    SHAPES: ClassVar[dict[str, tuple[int, ...]]] = {
        **MPCGains.SHAPES, "as_v": (3,), "as_w": (3,), "w_thrust_lp": (), "w_moment1": (3,), "w_moment2": (3,),
    }
    POSITIVE: ClassVar[frozenset[str]] = frozenset(("as_v", "as_w", "w_thrust_lp", "w_moment1", "w_moment2"))
    DOC: ClassVar[dict[str, str]] = {
        **MPCGains.DOC,
        **{k: v for k, v in L1Config.DOC.items() if k != "w_thrust"},
        "w_thrust_lp": L1Config.DOC["w_thrust"],
    }

    def l1_config(self) -> L1Config:
        vals = {self._L1_RENAME.get(n, n): getattr(self, n) for n in ("as_v", "as_w", "w_thrust_lp", "w_moment1",
                                                                       "w_moment2")}
        return L1Config(**vals)


# ====================================================================== references over the horizon
def _stack_refs(refs: list) -> dict[str, Tensor]:
    names = ("pos", "vel", "acc", "jerk", "snap", "yaw", "yaw_rate", "yaw_acc")
    return {n: torch.stack([getattr(r, n).detach().to("cpu", torch.float64) for r in refs], 0) for n in names}


def _taylor_refs(ref, taus: Tensor) -> dict[str, Tensor]:
    """Extrapolate `ref` [B] to the offsets taus [K] (s): polynomial of its derivatives (see module doc)."""
    tau = taus.to(torch.float64)[:, None, None]  # [K,1,1]
    p, v, a, j, s = (getattr(ref, n).to(torch.float64)[None] for n in ("pos", "vel", "acc", "jerk", "snap"))
    out = {
        "pos": p + v * tau + a * tau**2 / 2 + j * tau**3 / 6 + s * tau**4 / 24,
        "vel": v + a * tau + j * tau**2 / 2 + s * tau**3 / 6,
        "acc": a + j * tau + s * tau**2 / 2,
        "jerk": j + s * tau,
        "snap": s.expand_as(j + s * tau),
    }
    t1 = tau[..., 0]
    y, yr, ya = (getattr(ref, n).to(torch.float64)[None] for n in ("yaw", "yaw_rate", "yaw_acc"))
    out["yaw"] = y + yr * t1 + ya * t1**2 / 2
    out["yaw_rate"] = yr + ya * t1
    out["yaw_acc"] = ya + 0.0 * t1
    return out


def horizon_references(ref_stages: dict[str, Tensor], mass: Tensor, inertia: Tensor, drag: Tensor,
                       G_inv: Tensor, u_lo: Tensor, u_hi: Tensor, quat_now: Tensor | None = None
                       ) -> tuple[Tensor, Tensor]:
    """Stage states x_ref [B,K,13] and feed-forward rotor thrusts u_ref [B,K−1,4] (float64) from flat outputs
    at K stage times (`ref_stages`: pos … snap [K,B,3], yaw … yaw_acc [K,B]) of the reference model (mass [B],
    inertia [B,3,3], drag [B,3], G_inv [B,4,4], rotor thrust bounds u_lo, u_hi [B]). `quat_now` [B,4]: the
    measured attitude the first reference quaternion's sign is aligned with."""
    r = ref_stages
    m = mass[None, :, None]
    ge3 = torch.zeros_like(r["acc"])
    ge3[..., 2] = GRAVITY
    F0 = m * (r["acc"] + ge3)
    att0 = thrust_vector_attitude(F0, m * r["jerk"], m * r["snap"], r["yaw"], r["yaw_rate"], r["yaw_acc"])
    R0 = att0.R

    def drag_world(v: Tensor) -> Tensor:  # R diag(kd) Rᵀ v with the drag-free attitude
        vb = (R0 * v.unsqueeze(-1)).sum(-2)
        return (R0 * (drag[None] * vb).unsqueeze(-2)).sum(-1)

    att = thrust_vector_attitude(F0 + drag_world(r["vel"]), m * r["jerk"] + drag_world(r["acc"]),
                                 m * r["snap"] + drag_world(r["jerk"]), r["yaw"], r["yaw_rate"], r["yaw_acc"])
    q = rotmat_to_quat(att.R)  # [K,B,4]
    prev = quat_now.to(q.dtype) if quat_now is not None else q[0]
    qs = []
    for k in range(q.shape[0]):  # sign continuity (the cost is sign invariant; the shooting guess is not)
        qk = q[k] * torch.where((q[k] * prev).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(q.dtype)
        qs.append(qk)
        prev = qk
    q = torch.stack(qs, 0)
    w, dw = att.omega, att.omega_dot
    J = inertia[None]
    Jw = (J * w.unsqueeze(-2)).sum(-1)
    tau = (J * dw.unsqueeze(-2)).sum(-1) + torch.linalg.cross(w, Jw, dim=-1)
    wrench = torch.cat((att.thrust.unsqueeze(-1), tau), -1)  # [K,B,4]
    u = (G_inv[None] * wrench.unsqueeze(-2)).sum(-1)
    u = torch.minimum(torch.maximum(u, u_lo[None, :, None]), u_hi[None, :, None])
    x_ref = torch.cat((r["pos"], r["vel"], q, w), -1)
    return x_ref.transpose(0, 1), u[:-1].transpose(0, 1)


# ====================================================================== per-env solver state (one shard)
def _lerp_rows(a: np.ndarray, s: float) -> np.ndarray:
    """Rows of a [n, d] at fractional positions k + s (k = 0..n−1), linearly interpolated, clamped at n − 1."""
    n = a.shape[0]
    pos = np.minimum(np.arange(n) + s, n - 1)
    lo = np.floor(pos).astype(int)
    hi = np.minimum(lo + 1, n - 1)
    f = (pos - lo)[:, None]
    return (1 - f) * a[lo] + f * a[hi]


class _Shard:
    """Solver state of a contiguous block of envs: the (shared) solver, per-env parameters, the current plan
    and the last converged solution. Runs in the main process (serial) or in a worker; pure numpy."""

    def __init__(self, config: MPCConfig, dt: float, solver: MPCSolver | None = None, warm_start: str = "shift"
                 ) -> None:
        self.warm_start = warm_start
        self.solver = solver if solver is not None else MPCSolver(config)
        self.N = N = self.solver.N
        self.h = self.solver.config.horizon / N
        self.dt = float(dt)
        stride = NX + NU
        self.ix = np.array([[k * stride + i for i in range(NX)] for k in range(N + 1)])
        self.iu = np.array([[k * stride + NX + i for i in range(NU)] for k in range(N)])
        self.reset(np.zeros((0, 13)), None)

    def reset(self, params: np.ndarray, mask: np.ndarray | None) -> None:
        b = params.shape[0]
        if mask is None or getattr(self, "params", np.zeros((0, 13))).shape[0] != b:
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
        w, lx = np.empty_like(sol.x), np.empty_like(sol.lam_x)
        w[self.ix] = _lerp_rows(sol.x[self.ix], s)
        w[self.iu] = _lerp_rows(sol.x[self.iu], s)
        lx[self.ix] = _lerp_rows(sol.lam_x[self.ix], s)
        lx[self.iu] = _lerp_rows(sol.lam_x[self.iu], s)
        lx[self.ix[0]] = 0.0
        lg = _lerp_rows(sol.lam_g.reshape(self.N, NX), s).reshape(-1)
        return WarmStart(w, lx, lg)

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
                    hover = self.params[i, 0] * GRAVITY / NU
                    ur = u_ref[i] if u_ref is not None else np.full((self.N, NU), np.nan)
                    ur = np.where(np.isfinite(ur), ur, hover)
                    self.plan[i] = np.clip(ur, self.params[i, 11], self.params[i, 12])
                    self.age[i] = 0
                    self.has_plan[i] = True
        idx = np.minimum(np.floor(self.age * self.dt / self.h + 1e-9).astype(np.int64), self.N - 1)
        u = self.plan[np.arange(b), idx]
        return u, ok, t_s, iters


# ====================================================================== worker processes
def _worker_main(conn, config: MPCConfig, dt: float, warm_start: str) -> None:  # pragma: no cover (child)
    torch.set_num_threads(1)
    try:
        shard = _Shard(config, dt, warm_start=warm_start)
        conn.send(("ready", shard.solver.library_path is not None))
    except Exception as exc:  # noqa: BLE001
        conn.send(("error", repr(exc)))
        return
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        op = msg[0]
        try:
            if op == "close":
                conn.send(("ok", None))
                return
            if op == "reset":
                shard.reset(msg[1], msg[2])
                conn.send(("ok", None))
            elif op == "step":
                conn.send(("ok", shard.step(*msg[1:])))
            else:
                conn.send(("error", f"unknown op {op!r}"))
        except Exception as exc:  # noqa: BLE001
            try:
                conn.send(("error", repr(exc)))
            except (OSError, EOFError):
                return


class _Worker:
    """A child process owning one shard (its own solver, loaded from the compiled cache)."""

    def __init__(self, ctx, config: MPCConfig, dt: float, warm_start: str, timeout: float) -> None:
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_worker_main, args=(child, config, dt, warm_start), daemon=True)
        self.proc.start()
        child.close()
        self.timeout = timeout
        self.alive = True

    def send(self, *msg) -> None:
        try:
            self.conn.send(msg)
        except (OSError, EOFError, ValueError):
            self.kill()

    def recv(self, timeout: float | None = None):
        """The reply to the last message; raises RuntimeError if the worker failed or died."""
        if not self.alive:
            raise RuntimeError("worker is gone")
        try:
            if not self.conn.poll(self.timeout if timeout is None else timeout):
                raise RuntimeError("worker timed out")
            status, payload = self.conn.recv()
        except (OSError, EOFError) as exc:
            self.kill()
            raise RuntimeError(f"worker died: {exc!r}") from None
        except RuntimeError:
            self.kill()
            raise
        if status == "error":
            raise RuntimeError(f"worker error: {payload}")
        return payload

    def close(self) -> None:
        """Ask the worker to exit (it answers, then returns); terminate it if it does not within 5 s."""
        if self.alive:
            try:
                self.conn.send(("close",))
                if self.conn.poll(5.0):
                    self.conn.recv()
                self.proc.join(timeout=5.0)
            except (OSError, EOFError, ValueError):
                pass
        self.kill()

    def kill(self) -> None:
        """Terminate the process now (if still running) and close the pipe."""
        self.alive = False
        try:
            if self.proc.is_alive():
                self.proc.terminate()
            self.proc.join(timeout=5.0)
        except (OSError, ValueError, AssertionError):
            pass
        try:
            self.conn.close()
        except OSError:
            pass


def _close_workers(workers: list[_Worker]) -> None:
    for w in workers:
        w.close()
    workers.clear()


# ====================================================================== the controllers
class MPCController:
    """Nonlinear MPC on rotor thrusts (see the module docstring). Output level: thrust + moments.

    gains: `MPCGains` (or dict / JSON path / JSON string) replacing `config`'s cost weights, None: `config`'s;
    dt: control period (s); device/dtype: of the command until `reset` (then the reference model's);
    config: `MPCConfig` (None: defaults: fatrop, N = 10, 0.5 s horizon, generated C); solve_rate_hz: re-solves
    per second (at most one per call; default 50); workers: the envs are split into this many contiguous
    shards, the first solved in this process, the others each in a worker process with its own solver (loaded
    from the compiled cache); mp_context: start method of the workers ("spawn", "forkserver", "fork");
    worker_timeout: s a worker may take for one call before it is replaced by an in-process shard (its envs
    then re-solve cold); warm_start: "shift" (default: the last solution moved to the current time), "unshifted"
    (the last solution as is) or "cold" (every solve from the references; for comparisons).

    `set_trajectory(traj)`: give the controller the whole reference (traj(t) with per-env t [B] → flat outputs
    [B]) so the horizon is sampled from it; without it (or if sampling fails) `ref` is extrapolated.
    `trial_stats()`: per-env solve counts, failures and mean solve time since the env's last reset;
    `solver_stats()`: iterations and every solve time. `close()` (also via `with`, garbage collection and
    interpreter exit) stops the workers; the controller then continues serially.
    """

    name = "mpc"
    registry_order: ClassVar[int] = 60
    accepts_workers: ClassVar[bool] = True
    output_level = THRUST_MOMENTS
    gains_class: ClassVar[type[Gains]] = MPCGains

    def __init__(self, gains: MPCGains | None = None, dt: float = 0.01, device="cpu", dtype=torch.float32,
                 config: MPCConfig | None = None, workers: int = 1, solve_rate_hz: float = 50.0,
                 mp_context: str = "spawn", worker_timeout: float = 120.0, warm_start: str = "shift") -> None:
        if not (isinstance(dt, (int, float)) and dt > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        if not (isinstance(solve_rate_hz, (int, float)) and solve_rate_hz > 0):
            raise ValueError(f"solve_rate_hz must be > 0, got {solve_rate_hz!r}")
        if int(workers) < 1:
            raise ValueError(f"workers must be ≥ 1, got {workers!r}")
        if warm_start not in _WARM_STARTS:
            raise ValueError(f"warm_start must be one of {_WARM_STARTS}, got {warm_start!r}")
        self.dt = float(dt)
        self.device, self.dtype = torch.device(device), dtype
        self.gains = as_gains(self.gains_class, gains) if gains is not None else None
        cfg = config if config is not None else MPCConfig()
        if self.gains is not None:
            cfg = self.gains.apply_to(cfg)
        self.config = cfg
        self.solve_rate_hz = float(solve_rate_hz)
        self.solve_every = max(1, round(1.0 / (self.solve_rate_hz * self.dt)))
        self.n_workers = int(workers)
        self.mp_context = mp_context
        self.worker_timeout = float(worker_timeout)
        self.warm_start = warm_start
        # shard 0 (and the solver of this process: compiles or loads the cached library; workers hit the cache)
        self._local = _Shard(cfg, self.dt, warm_start=warm_start)
        self.N = self._local.N
        self.stage_dt = self._local.h
        self.trajectory = None
        self.batch_size: int | None = None
        self._workers: list[_Worker] = []
        self._bounds: list[tuple[int, int]] = []  # env range of each shard
        self._shards: list[_Shard | _Worker] = []
        self._finalizer = None
        self._warned: set[str] = set()

    # ------------------------------------------------------------------ lifecycle
    def set_trajectory(self, trajectory) -> None:
        """Use `trajectory(t)` (t [B] per-env time, s → flat outputs [B]) for the horizon references (None:
        extrapolate `ref`)."""
        self.trajectory = trajectory

    def close(self) -> None:
        """Stop the worker processes; the controller continues serially (envs of a worker re-solve cold)."""
        if self._finalizer is not None:
            self._finalizer()  # closes every worker (idempotent)
            self._finalizer = None
        self._workers = []
        self.n_workers = 1
        for k, sh in enumerate(self._shards):
            if isinstance(sh, _Worker):
                self._replace_shard(k, None)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _start_workers(self, n: int) -> None:
        if len(self._workers) == n and all(w.alive for w in self._workers):
            return
        if self._finalizer is not None:
            self._finalizer()
        ctx = mp.get_context(self.mp_context)
        self._workers = [_Worker(ctx, self.config, self.dt, self.warm_start, self.worker_timeout) for _ in range(n)]
        # closes the workers when this controller is collected, or at interpreter exit
        self._finalizer = weakref.finalize(self, _close_workers, list(self._workers))
        for w in self._workers:
            try:
                w.recv(timeout=max(self.worker_timeout, 60.0))  # "ready" (solver loaded)
            except RuntimeError as exc:  # a dead worker is replaced by an in-process shard when used
                self._warn("worker", f"MPC worker failed to start ({exc}); its envs run in this process")

    def _warn(self, key: str, msg: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            warnings.warn(msg, RuntimeWarning, stacklevel=3)

    # ------------------------------------------------------------------ reset
    def reset(self, reference_params: QuadParams, env_ids=None) -> None:
        """Take the reference model [B] (the full batch) for the given envs (None: all): solver parameters,
        feed-forward model, fresh solver state (the next call solves cold) and statistics."""
        p = reference_params
        B = p.batch_size
        self.device, self.dtype = p.device, p.dtype
        new_batch = self.batch_size != B or not self._shards
        if new_batch:
            env_ids = None
        self.batch_size = B
        mask = env_mask(env_ids, B, p.device).cpu().numpy()
        self._params = params = self._pack(p)
        d = {"device": "cpu", "dtype": torch.float64}
        self._mass = p.mass.detach().to(**d)
        self._inertia = p.inertia.detach().to(**d)
        self._drag = p.drag.detach().to(**d)
        self._G_inv = p.allocation_matrix_inv().detach().to(**d)
        self._u_lo = torch.as_tensor(params[:, 11])
        self._u_hi = torch.as_tensor(params[:, 12])
        self._G_out = p.allocation_matrix().detach()  # thrusts → wrench, on the command's device / dtype
        if new_batch:
            self._since = np.zeros(B, dtype=np.int64)
            self._solves = np.zeros(B, dtype=np.int64)
            self._failures = np.zeros(B, dtype=np.int64)
            self._time_sum = np.zeros(B)
            self._iter_sum = np.zeros(B)
            self._first_iters = np.zeros(B, dtype=np.int64)
            self._times: list[np.ndarray] = []
            self._setup_shards(B)
        else:
            for k, (a, b) in enumerate(self._bounds):
                if mask[a:b].any():
                    self._reset_shard(k, mask[a:b])
        self._since[mask] = _DUE
        self._solves[mask] = 0
        self._failures[mask] = 0
        self._time_sum[mask] = 0.0
        self._iter_sum[mask] = 0.0
        self._first_iters[mask] = -1

    @staticmethod
    def _pack(p: QuadParams) -> np.ndarray:
        """Solver parameter vectors [B, N_PARAMS] of the reference model (rotor thrust bounds: the tightest
        rotor's, with its motor effectiveness)."""
        cpu = {k: getattr(p, k).detach().to("cpu", torch.float64) for k in (
            "mass", "inertia", "arm_length", "beta", "k_thrust", "k_torque", "drag", "omega_min", "omega_max",
            "motor_eff")}
        kt = cpu["k_thrust"][:, None] * cpu["motor_eff"]
        u_lo = (kt * cpu["omega_min"][:, None] ** 2).amax(-1).numpy()
        u_hi = (kt * cpu["omega_max"][:, None] ** 2).amin(-1).numpy()
        J = torch.diagonal(cpu["inertia"], dim1=-2, dim2=-1).numpy()
        c = {k: v.numpy() for k, v in cpu.items()}
        return np.stack([MPCSolver.pack_params(c["mass"][i], J[i], c["arm_length"][i], c["beta"][i],
                                               c["k_thrust"][i], c["k_torque"][i], c["drag"][i], u_lo[i], u_hi[i])
                         for i in range(p.batch_size)])

    def _setup_shards(self, B: int) -> None:
        n = min(self.n_workers, B)
        edges = np.linspace(0, B, n + 1).round().astype(int)
        self._bounds = [(int(edges[k]), int(edges[k + 1])) for k in range(n)]
        self._shards = [self._local]
        if n > 1:
            self._start_workers(n - 1)
            self._shards += self._workers[: n - 1]
        for k in range(n):
            self._reset_shard(k, None)

    def _reset_shard(self, k: int, mask: np.ndarray | None) -> None:
        a, b = self._bounds[k]
        sh = self._shards[k]
        if isinstance(sh, _Worker):
            sh.send("reset", self._params[a:b], mask)
            try:
                sh.recv()
            except RuntimeError as exc:
                self._replace_shard(k, exc)  # fresh: all its envs restart
        else:
            sh.reset(self._params[a:b], mask)

    def _replace_shard(self, k: int, exc: Exception | None) -> _Shard:
        """Swap worker shard k for an in-process one (fresh state: its envs solve cold at the next call)."""
        if exc is not None:
            self._warn("worker", f"MPC worker failed ({exc}); its envs continue in this process")
        old = self._shards[k]
        if isinstance(old, _Worker):
            old.kill()
        a, b = self._bounds[k]
        sh = _Shard(self.config, self.dt, solver=self._local.solver, warm_start=self.warm_start)
        sh.reset(self._params[a:b], None)
        self._shards[k] = sh
        self._since[a:b] = _DUE
        return sh

    # ------------------------------------------------------------------ one control step
    def _stage_refs(self, obs: Observation, ref) -> tuple[Tensor, Tensor]:
        """x_ref [B,N+1,13], u_ref [B,N,4] (float64, CPU)."""
        B = self.batch_size
        taus = torch.arange(self.N + 1, dtype=torch.float64) * self.stage_dt
        stages = None
        if self.trajectory is not None:
            try:
                t = obs.t.detach().to("cpu", torch.float64)
                tdt = getattr(self.trajectory, "dtype", obs.t.dtype)
                tdev = getattr(self.trajectory, "device", obs.t.device)
                refs = [ref] + [self.trajectory((t + tau).to(device=tdev, dtype=tdt)) for tau in taus[1:]]
                stages = _stack_refs(refs)
                if stages["pos"].shape != (self.N + 1, B, 3) or stages["yaw"].shape != (self.N + 1, B):
                    raise ValueError(f"trajectory gives batch {tuple(stages['pos'].shape[1:2])}, controller has {B}")
            except Exception as exc:  # noqa: BLE001
                self._warn("traj", f"MPC: sampling the trajectory failed ({exc!r}); extrapolating ref instead")
                stages = None
        if stages is None:
            cpu_ref = SimpleNamespace(**{n: getattr(ref, n).detach().cpu() for n in
                                         ("pos", "vel", "acc", "jerk", "snap", "yaw", "yaw_rate", "yaw_acc")})
            stages = _taylor_refs(cpu_ref, taus)
        quat = obs.state.quat.detach().to("cpu", torch.float64)
        return horizon_references(stages, self._mass, self._inertia, self._drag, self._G_inv, self._u_lo,
                                  self._u_hi, quat_now=quat)

    @staticmethod
    def _x0_now(obs: Observation) -> np.ndarray:
        s = obs.state
        return torch.cat((s.pos, s.vel, s.quat, s.omega), -1).detach().to("cpu", torch.float64).numpy()

    def _rotor_thrusts(self, obs: Observation, ref) -> np.ndarray:
        """The planned rotor thrusts to apply now, [B,4] (float64); runs the due solves."""
        B = self.batch_size
        self._since += 1
        due = self._since >= self.solve_every
        inputs: tuple | None = None

        def get_inputs() -> tuple:
            nonlocal inputs
            if inputs is None:
                x0 = self._x0_now(obs)
                try:
                    xr, ur = self._stage_refs(obs, ref)
                    xr, ur = xr.numpy(), ur.numpy()
                except Exception as exc:  # noqa: BLE001  (→ refused solves, counted)
                    self._warn("refs", f"MPC: building the horizon references failed ({exc!r})")
                    xr, ur = np.full((B, self.N + 1, NX), np.nan), np.full((B, self.N, NU), np.nan)
                inputs = (x0, xr, ur)
            return inputs

        def args(k: int) -> tuple:
            a, b = self._bounds[k]
            if inputs is None:
                return (due[a:b], None, None, None)
            return (due[a:b],) + tuple(x[a:b] for x in inputs)

        if due.any():
            get_inputs()
        outs: list = [None] * len(self._shards)
        for k, sh in enumerate(self._shards):  # workers first, then this process's shard meanwhile
            if isinstance(sh, _Worker):
                sh.send("step", *args(k))
        for k, sh in enumerate(self._shards):
            if isinstance(sh, _Shard):
                outs[k] = sh.step(*args(k))
        for k, sh in enumerate(self._shards):
            if isinstance(sh, _Worker):
                try:
                    outs[k] = sh.recv()
                except RuntimeError as exc:
                    loc = self._replace_shard(k, exc)
                    a, b = self._bounds[k]
                    due[a:b] = True
                    get_inputs()
                    outs[k] = loc.step(*args(k))
        u = np.zeros((B, NU))
        ok = np.zeros(B, dtype=bool)
        t_s = np.zeros(B)
        iters = np.zeros(B, dtype=np.int64)
        for (a, b), out in zip(self._bounds, outs):
            u[a:b], ok[a:b], t_s[a:b], iters[a:b] = out
        # statistics (per env since its reset)
        self._since[due] = 0
        self._solves += due
        self._failures += due & ~ok
        self._time_sum += np.where(due, t_s, 0.0)
        first = due & (self._first_iters < 0)
        self._first_iters[first] = iters[first]
        self._iter_sum += np.where(due & ~first, iters, 0)
        if due.any():
            self._times.append(t_s[due].copy())
        return u

    def _require_reset(self) -> None:
        if self.batch_size is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(reference_params) before using the controller")

    def _safe_thrusts(self, obs: Observation, ref) -> np.ndarray:
        try:
            u = self._rotor_thrusts(obs, ref)
        except Exception as exc:  # noqa: BLE001  (last line of defence: hover feed-forward, counted)
            self._warn("call", f"MPC step failed ({exc!r}); commanding the reference hover thrust")
            self._failures += 1
            u = (self._mass * GRAVITY / 4).numpy()[:, None].repeat(4, 1)
        return np.clip(np.nan_to_num(u, nan=0.0), self._params[:, 11:12], self._params[:, 12:13])

    def _wrench(self, u: np.ndarray) -> tuple[Tensor, Tensor]:
        ut = torch.as_tensor(u, dtype=self.dtype).to(self.device)
        w = (self._G_out * ut[:, None, :]).sum(-1)
        return w[:, 0], w[:, 1:]

    def __call__(self, obs: Observation, ref) -> Command:
        self._require_reset()
        f, M = self._wrench(self._safe_thrusts(obs, ref))
        return Command(thrust=f, moments=M)

    # ------------------------------------------------------------------ statistics
    def trial_stats(self) -> dict[str, Tensor]:
        """Per-env [B] since each env's last reset: mpc_solves (int64: solve attempts), mpc_failures (int64:
        attempts that did not converge or were refused, e.g. a non-finite state or a reference beyond
        `MPCConfig.max_position_error`), mpc_solve_time_mean_ms (float64, NaN without solves)."""
        self._require_reset()
        n = self._solves
        mean_ms = np.full(n.shape, np.nan)
        np.divide(1e3 * self._time_sum, n, out=mean_ms, where=n > 0)
        return {
            "mpc_solves": torch.as_tensor(n.copy()),
            "mpc_failures": torch.as_tensor(self._failures.copy()),
            "mpc_solve_time_mean_ms": torch.as_tensor(mean_ms),
        }

    def solver_stats(self) -> dict[str, Any]:
        """Diagnostics: first_iterations [B] (NLP iterations of each env's first solve after its reset, −1:
        none), mean_iterations [B] (mean of its later solves, NaN: none), solve_times_s (1-D numpy: every solve
        since the last full reset, s), solve_every (calls per solve)."""
        self._require_reset()
        later = self._solves - (self._first_iters >= 0)
        mean_it = np.full(later.shape, np.nan)
        np.divide(self._iter_sum, later, out=mean_it, where=later > 0)
        return {
            "first_iterations": torch.as_tensor(self._first_iters.copy()),
            "mean_iterations": torch.as_tensor(mean_it),
            "solve_times_s": np.concatenate(self._times) if self._times else np.zeros(0),
            "solve_every": self.solve_every,
        }


class L1MPCController(MPCController):
    """`mpc` + `L1Augmentation` (Tao et al. 2024): the MPC's thrust/moment command plus the L1 correction of
    the matched uncertainty, updated at every control call (the MPC re-solves at `solve_rate_hz`)."""

    name = "l1mpc"
    registry_order: ClassVar[int] = 70
    gains_class: ClassVar[type[Gains]] = L1MPCGains

    def __init__(self, gains: L1MPCGains | None = None, dt: float = 0.01, device="cpu", dtype=torch.float32,
                 config: MPCConfig | None = None, workers: int = 1, solve_rate_hz: float = 50.0,
                 mp_context: str = "spawn", worker_timeout: float = 120.0, warm_start: str = "shift",
                 l1: L1Config | None = None) -> None:
        super().__init__(gains, dt, device, dtype, config=config, workers=workers, solve_rate_hz=solve_rate_hz,
                         mp_context=mp_context, worker_timeout=worker_timeout, warm_start=warm_start)
        l1_cfg = l1 if l1 is not None else (self.gains.l1_config() if self.gains is not None else None)
        self.l1 = L1Augmentation(l1_cfg, dt, device, dtype)
        self._reference: QuadParams | None = None

    def reset(self, reference_params: QuadParams, env_ids=None) -> None:
        super().reset(reference_params, env_ids)
        self._reference = reference_params
        self.l1.limiter = ThrustMomentLimiter(reference_params)
        self.l1.reset(reference_params, env_ids)

    def __call__(self, obs: Observation, ref) -> Command:
        self._require_reset()
        f, M = self._wrench(self._safe_thrusts(obs, ref))
        try:
            d_f, d_M = self.l1.update(obs, f, M)
            bad = ~(torch.isfinite(d_f) & torch.isfinite(d_M).all(-1))
            if bool(bad.any()):  # e.g. a non-finite state: restart the L1 of those envs, no correction now
                self.l1.reset(self._reference, bad)
                d_f = torch.where(bad, torch.zeros_like(d_f), d_f)
                d_M = torch.where(bad[:, None], torch.zeros_like(d_M), d_M)
        except Exception as exc:  # noqa: BLE001
            self._warn("l1", f"l1mpc: L1 update failed ({exc!r}); MPC command only")
            return Command(thrust=f, moments=M)
        return Command(thrust=f + d_f, moments=M + d_M)
