"""`mpc` (after Sun et al. 2022, "A comparative study of nonlinear MPC and differential-flatness-based control
for quadrotor agile flight") and `l1mpc` (after Tao et al. 2024: the MPC's thrust/moment output plus the L1
adaptive augmentation of `classical.l1geo`).

Design (docs/mpc.md has the numbers):

* One compiled NMPC (`classical.mpc.solver.MPCSolver`: multiple shooting, fatrop, generated C cached per
  machine) serves every env. Everything about the vehicle enters it as a parameter vector packed per env
  from the *reference* model at `reset` (`classical.mpc.model.pack_params`), so every sampled model
  uncertainty reaches the MPC. Each env has its own warm-start state; `__call__` loops over the envs (CasADi is not batched), or hands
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

import multiprocessing as mp
import warnings
import weakref
from typing import Any, ClassVar, Self

import numpy as np
import torch
from torch import Tensor

from classical.gain_sets import PAPER
from classical.geo import ThrustMomentLimiter
from classical.l1geo import L1Augmentation, L1Config
from classical.mpc.config import MPCConfig
from classical.mpc.gains import L1MPCGains, MPCGains
from classical.mpc.model import NU, NX, PARAM_INDEX, pack_params
from classical.mpc.references import horizon_references, stack_refs, taylor_refs
from classical.mpc.shard import Shard
from classical.mpc.workers import Worker, close_workers
from diffquad.control.controller import THRUST_MOMENTS, Command, Observation
from diffquad.control.gains import Gains, as_gains
from diffquad.core.batch import env_mask
from diffquad.core.constants import GRAVITY
from diffquad.core.params import QuadParams

__all__ = ["L1MPCController", "MPCController"]

_WARM_STARTS = ("shift", "unshifted", "cold")
_DUE = np.iinfo(np.int64).max // 4  # "calls since the last solve" of an env that must solve at its next call
_U_MIN, _U_MAX = PARAM_INDEX["u_min"], PARAM_INDEX["u_max"]

#: the weights a tuner moves by default
MPC_TUNED = ("w_pos", "w_vel", "w_att", "w_rate")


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
    gain_sets: ClassVar[dict[str, dict]] = {"paper": PAPER["mpc"]}
    option_sets: ClassVar[dict[str, dict]] = {"paper": {"solve_rate_hz": 20.0}}
    #: the state weights; w_thrust and terminal_scale stay fixed
    tuned_gains: ClassVar[tuple[str, ...]] = MPC_TUNED
    #: an optimisation solver inside: gradient-free tuning only
    differentiable: ClassVar[bool] = False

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
        self._local = Shard(cfg, self.dt, warm_start=warm_start)
        self.N = self._local.N
        self.stage_dt = self._local.h
        self.trajectory = None
        self.batch_size: int | None = None
        self._workers: list[Worker] = []
        self._bounds: list[tuple[int, int]] = []  # env range of each shard
        self._shards: list[Shard | Worker] = []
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
            if isinstance(sh, Worker):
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
        self._workers = [Worker(ctx, self.config, self.dt, self.warm_start, self.worker_timeout) for _ in range(n)]
        # closes the workers when this controller is collected, or at interpreter exit
        self._finalizer = weakref.finalize(self, close_workers, list(self._workers))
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
        self._u_lo = torch.as_tensor(params[:, _U_MIN])
        self._u_hi = torch.as_tensor(params[:, _U_MAX])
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
        p64 = p.to("cpu", torch.float64)
        cpu = {k: getattr(p64, k).detach() for k in (
            "mass", "inertia", "arm_length", "beta", "k_thrust", "k_torque", "drag")}
        lo, hi = p64.rotor_thrust_limits()
        u_lo, u_hi = lo.detach().amax(-1).numpy(), hi.detach().amin(-1).numpy()
        J = torch.diagonal(cpu["inertia"], dim1=-2, dim2=-1).numpy()
        c = {k: v.numpy() for k, v in cpu.items()}
        return np.stack([pack_params(c["mass"][i], J[i], c["arm_length"][i], c["beta"][i],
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
        if isinstance(sh, Worker):
            sh.send("reset", self._params[a:b], mask)
            try:
                sh.recv()
            except RuntimeError as exc:
                self._replace_shard(k, exc)  # fresh: all its envs restart
        else:
            sh.reset(self._params[a:b], mask)

    def _replace_shard(self, k: int, exc: Exception | None) -> Shard:
        """Swap worker shard k for an in-process one (fresh state: its envs solve cold at the next call)."""
        if exc is not None:
            self._warn("worker", f"MPC worker failed ({exc}); its envs continue in this process")
        old = self._shards[k]
        if isinstance(old, Worker):
            old.kill()
        a, b = self._bounds[k]
        sh = Shard(self.config, self.dt, solver=self._local.solver, warm_start=self.warm_start)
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
                stages = stack_refs(refs)
                if stages["pos"].shape != (self.N + 1, B, 3) or stages["yaw"].shape != (self.N + 1, B):
                    raise ValueError(f"trajectory gives batch {tuple(stages['pos'].shape[1:2])}, controller has {B}")
            except Exception as exc:  # noqa: BLE001
                self._warn("traj", f"MPC: sampling the trajectory failed ({exc!r}); extrapolating ref instead")
                stages = None
        if stages is None:
            cpu_ref = ref.map(lambda t: t.detach().cpu())
            stages = taylor_refs(cpu_ref, taus)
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
            if isinstance(sh, Worker):
                sh.send("step", *args(k))
        for k, sh in enumerate(self._shards):
            if isinstance(sh, Shard):
                outs[k] = sh.step(*args(k))
        for k, sh in enumerate(self._shards):
            if isinstance(sh, Worker):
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
        self._count_solves(due, ok, t_s, iters)
        return u

    def _count_solves(self, due: np.ndarray, ok: np.ndarray, t_s: np.ndarray, iters: np.ndarray) -> None:
        """Statistics per env since its reset, of this period's solves: `due` [B] (a solve ran), `ok` [B]
        (it succeeded), `t_s` [B] (its time, s), `iters` [B] (its iterations)."""
        self._since[due] = 0
        self._solves += due
        self._failures += due & ~ok
        self._time_sum += np.where(due, t_s, 0.0)
        first = due & (self._first_iters < 0)
        self._first_iters[first] = iters[first]
        self._iter_sum += np.where(due & ~first, iters, 0)
        if due.any():
            self._times.append(t_s[due].copy())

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
        return np.clip(np.nan_to_num(u, nan=0.0), self._params[:, _U_MIN, None], self._params[:, _U_MAX, None])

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
    the matched uncertainty, updated at every control call (the MPC re-solves at `solve_rate_hz`).
    `measured_input` (default True): the L1 predictor is driven by the measured rotor speeds' wrench; False:
    by the commanded total, as the paper's code does (`classical.l1geo.L1Augmentation`)."""

    name = "l1mpc"
    registry_order: ClassVar[int] = 70
    gains_class: ClassVar[type[Gains]] = L1MPCGains
    gain_sets: ClassVar[dict[str, dict]] = {"paper": PAPER["l1mpc"]}
    option_sets: ClassVar[dict[str, dict]] = {"paper": {"solve_rate_hz": 20.0, "measured_input": False}}
    tuned_gains: ClassVar[tuple[str, ...]] = (*MPC_TUNED, "as_v", "as_w")

    def __init__(self, gains: L1MPCGains | None = None, dt: float = 0.01, device="cpu", dtype=torch.float32,
                 config: MPCConfig | None = None, workers: int = 1, solve_rate_hz: float = 50.0,
                 mp_context: str = "spawn", worker_timeout: float = 120.0, warm_start: str = "shift",
                 l1: L1Config | None = None, measured_input: bool = True) -> None:
        super().__init__(gains, dt, device, dtype, config=config, workers=workers, solve_rate_hz=solve_rate_hz,
                         mp_context=mp_context, worker_timeout=worker_timeout, warm_start=warm_start)
        l1_cfg = l1 if l1 is not None else (self.gains.l1_config() if self.gains is not None else None)
        self.l1 = L1Augmentation(l1_cfg, dt, device, dtype, measured_input=measured_input)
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
