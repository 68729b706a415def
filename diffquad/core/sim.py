"""`QuadSim`: the stateful batched simulator around the functional core.

It holds the batch state, a per-env clock, the disturbance schedules, the latency ring buffer and a per-env
divergence flag (the records and their partial resets: `diffquad.core.sim_rows`), and steps them. The step
loop has no host syncs: an env whose state goes non-finite is frozen at its last finite state and flagged in
`diverged`, and the rest of the batch keeps running.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from contextlib import contextmanager

import torch
from torch import Tensor

from diffquad.core.batch import env_mask
from diffquad.core.checks import check_dt, first_line
from diffquad.core.constants import GRAVITY
from diffquad.core.disturbance import Disturbances, schedule_active
from diffquad.core.dynamics import Terms, VehicleModel, derivatives, select_model
from diffquad.core.integrator import advance, clip_command, default_substeps, rk4_substep
from diffquad.core.params import QuadParams
from diffquad.core.rotation import quat_rotate_inverse
from diffquad.core.sim_rows import (
    Episode,
    batch_of,
    fresh_episode,
    install,
    is_index,
    reset_state,
    restart_masked,
    restart_rows,
    with_disturbances,
    with_params,
    with_rows,
)
from diffquad.core.state import QuadState


def control_period(
    m: VehicleModel,
    x: Tensor,
    cmd: Tensor,
    dt: float,
    substeps: int,
    wind: Tensor,
    force: Tensor,
    torque: Tensor,
    terms: Terms,
    rotor_noise: Tensor | None,
    diverged: Tensor,
    noise_clip: bool = False,
) -> tuple[Tensor, Tensor]:
    """One control period of the flat state [B,17] with divergence masking: an env whose new state is not
    finite keeps its old state and is flagged (sticky). `rotor_noise` [B,4] rad/s is added to the rotor
    speeds after the step (then clipped to the motor range if `noise_clip`). Returns (new state, new diverged
    flags). The eager path; `QuadSim(compile=True)` runs the same period as `substep_period`."""
    return _end_of_period(m, x, advance(m, x, cmd, dt, substeps, wind, force, torque, terms), rotor_noise,
                          diverged, noise_clip)


def _end_of_period(m: VehicleModel, x0: Tensor, new: Tensor, rotor_noise: Tensor | None, diverged: Tensor,
                   noise_clip: bool) -> tuple[Tensor, Tensor]:
    """The period's tail: `rotor_noise` added to the rotor speeds of `new` (clipped to the motor range if
    `noise_clip`), then an env whose state is not finite (or already flagged) goes back to its period-start
    state `x0` and is flagged."""
    if rotor_noise is not None:
        noisy = new[:, 13:] + rotor_noise
        if noise_clip:  # the rotor speeds stay within the motor range (as the paper's simulator does)
            noisy = torch.minimum(torch.maximum(noisy, m.omega_min), m.omega_max)
        new = torch.cat((new[:, :13], noisy), -1)
    finite = torch.isfinite(new).all(-1)
    ok = finite & ~diverged
    return torch.where(ok[:, None], new, x0), diverged | ~finite


def masked_substep(
    m: VehicleModel,
    x0: Tensor,
    x: Tensor,
    cmd: Tensor,
    h: float,
    wind: Tensor,
    force: Tensor,
    torque: Tensor,
    terms: Terms,
    rotor_noise: Tensor | None,
    diverged: Tensor,
    noise_clip: bool,
) -> tuple[Tensor, Tensor]:
    """One RK4 substep (h s) from `x` of the period that started at `x0`, with the command clipped and the
    period's tail (`_end_of_period`). The unit `QuadSim(compile=True)` compiles: one graph, reused by every
    substep of a period (`substep_period`)."""
    return _end_of_period(m, x0, rk4_substep(m, x, clip_command(m, cmd), h, wind, force, torque, terms),
                          rotor_noise, diverged, noise_clip)


def substep_period(substep=masked_substep):
    """`control_period` computed as `substeps` calls of `substep` (`masked_substep`, typically compiled): the
    motor noise goes into the last one (the others get zeros, which leave the state as it is), and every
    call masks a non-finite env back to the period-start state. Mathematically the same period (eagerly the
    same bits: tests/test_compile.py); compiled, one substep's graph serves every substep, so the training's
    2-substep period compiles in 82 s instead of 139 s as one graph (fresh cache, 2 CPU threads; runs J and I
    in docs/xadap.md) and costs ≈ 0.4 ms more at 1024 envs (7.2 against 6.8 ms), the same bits either way."""

    def period(m, x, cmd, dt, substeps, wind, force, torque, terms, rotor_noise, diverged, noise_clip=False):
        h = dt / substeps
        quiet = None if rotor_noise is None or substeps == 1 else torch.zeros_like(rotor_noise)
        # torch.compile specialises on aliased inputs: with x0 and x the same tensor the first substep would
        # be a graph of its own, so the substeps start from a copy (one [B,17] copy per period)
        new = x if substeps == 1 else x.clone()
        for i in range(substeps):
            noise = rotor_noise if i == substeps - 1 else quiet
            new, diverged = substep(m, x, new, cmd, h, wind, force, torque, terms, noise, diverged, noise_clip)
        return new, diverged

    return period


def components_period():
    """`substep_period` of `masked_substep` compiled on per-env components (`diffquad.core.fuse.compiled`:
    one fused loop along the batch per substep, 8 envs per AVX2 vector), the state and the vehicle model taken
    batch-major (the layout its graph writes: a state fed back is not copied; the model's copy is kept while
    the same model comes back, `model_arranger`). Batches of `MIN_BATCH` (64) envs or fewer run
    `compile=True`'s graph. The eager period's values to float32 round-off (tests/test_fused_sim.py)."""
    from diffquad.core.fuse.compiled import batch_major, components_compiled, model_arranger

    period, arranged = substep_period(components_compiled(masked_substep)), model_arranger()

    def run(m, x, *args, **kwargs):
        return period(arranged(m), batch_major(x), *args, **kwargs)

    return run


#: `QuadSim(compile=...)`: the period function each mode builds
COMPILE_MODES = {False: lambda: control_period, True: lambda: substep_period(compiled_or_eager(masked_substep)),
                 "components": components_period}


def compiled_or_eager(fn):
    """`fn` through `torch.compile` (one full graph, static shapes), or `fn` itself where compiling fails: the
    first call compiles, and if that raises (no C++ compiler for the CPU backend, no Triton on a GPU, ...) it
    warns once, naming the error, and every call runs `fn` eagerly. A failure of a later recompile is raised."""
    compiled = torch.compile(fn, fullgraph=True, dynamic=False)
    chosen = None  # the function every call after the first runs

    def call(*args, **kwargs):
        nonlocal chosen
        if chosen is not None:
            return chosen(*args, **kwargs)
        try:
            out = compiled(*args, **kwargs)
        except Exception as e:  # noqa: BLE001 - any backend failure; a genuine error reappears in eager below
            warnings.warn(f"torch.compile of the simulator failed ({first_line(e, 200)}); running it "
                          "eagerly", RuntimeWarning, stacklevel=3)
            chosen = fn
            return fn(*args, **kwargs)
        chosen = compiled
        return out

    return call


def _noise_blocks(blocks, batch: int, generator: torch.Generator | None) -> tuple:
    """`QuadSim`'s checked `noise_blocks` (rows, tiles, generator) covering `batch` envs (None: one block)."""
    if blocks is None:
        return ((batch, 1, generator),)
    if generator is not None:
        raise ValueError("with noise_blocks the generators are the blocks' own: pass generator=None")
    out = []
    for b in blocks:
        rows, tiles, g = b
        for name, v in (("rows", rows), ("tiles", tiles)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"noise block {name} must be an integer ≥ 1, got {v!r}")
        if g is not None and not isinstance(g, torch.Generator):
            raise ValueError(f"noise block generator must be a torch.Generator or None, got {type(g).__name__}")
        out.append((rows, tiles, g))
    if not out or sum(r * t for r, t, _ in out) != batch:
        raise ValueError(f"noise_blocks must cover the batch / noise_tiles = {batch} envs, got "
                         f"{sum(r * t for r, t, _ in out)}")
    return tuple(out)


class QuadSim:
    """Batched simulator of `params.batch_size` vehicles: the data of `diffquad.core.sim_rows` (`rows`, what
    each env flies with; the episode: state, clock, divergence flags, latency ring, last command, wind) and a
    `step`.

    params: the true vehicle(s) (payload excluded: it comes from `disturbances`); dt: control period (s);
    substeps: RK4 substeps per period (default: `default_substeps`); disturbances: what to apply;
    generator: a `torch.Generator` for motor noise; compile: one of False, True, "components". False
    (default): eager, the reference. True: each RK4 substep of a period (with the period's noise and
    divergence masking: `substep_period`) through `torch.compile` (fast path, eager where compiling fails:
    `compiled_or_eager`; the first step compiles for 10–80 s, once per batch size and term set; torch keeps at
    most 8 versions per function, so reset with `torch._dynamo.reset()` when sweeping many batch sizes in one
    process). "components": the same substeps rewritten on per-env components and compiled into one loop
    along the batch (`components_period`: 4–6× `True` at large batches; the state it returns is stored
    batch-major; eager where it fails). Anything else raises ValueError. all_terms: evaluate every term of the
    dynamics even where the vehicle's coefficients are zero (default: only the groups it has, exact);
    max_latency_steps: length of the latency ring buffer minus one (default: the largest latency of the
    initial disturbances); noise_tiles: the motor noise of the batch is `noise_tiles` copies of the noise of
    its first B / noise_tiles envs (a stack of K controllers on the same trials: each sees the noise of an
    unstacked run of the trials); noise_blocks: those first B / noise_tiles envs as blocks side by side,
    (rows, tiles, generator) each: `tiles` copies of a [rows, 4] draw from its own generator per period (the
    runs of one joint flight, each block the noise of its own flight; `generator` must then be None);
    default one block (B / noise_tiles, 1, generator). The term set and the buffer length are fixed at
    construction (and by `set_disturbances`): `reset(env_ids, params=..., disturbances=...)` swaps vehicles
    and disturbances of some envs without host syncs, so construct with a superset (`all_terms=True` for
    vehicles with rotor aerodynamics or a payload that the first ones lack, `max_latency_steps` ≥ any later
    latency).
    """

    def __init__(
        self,
        params: QuadParams,
        dt: float = 0.01,
        substeps: int | None = None,
        disturbances: Disturbances | None = None,
        generator: torch.Generator | None = None,
        compile: bool | str = False,
        all_terms: bool = False,
        max_latency_steps: int | None = None,
        noise_tiles: int = 1,
        noise_blocks: Sequence[tuple[int, int, torch.Generator | None]] | None = None,
    ) -> None:
        if not isinstance(params, QuadParams):
            raise ValueError(f"params must be a QuadParams, got {type(params).__name__}")
        check_dt(dt)
        params.validate()
        self.dt = float(dt)
        self.substeps = default_substeps(params, dt) if substeps is None else int(substeps)
        if self.substeps < 1:
            raise ValueError(f"substeps must be ≥ 1, got {substeps!r}")
        if isinstance(noise_tiles, bool) or not isinstance(noise_tiles, int) or noise_tiles < 1 or \
                params.batch_size % noise_tiles:
            raise ValueError(f"noise_tiles must be an integer ≥ 1 that divides the batch {params.batch_size}, "
                             f"got {noise_tiles!r}")
        self.noise_tiles = noise_tiles
        self.generator = generator
        self.noise_blocks = _noise_blocks(noise_blocks, params.batch_size // noise_tiles, generator)
        self.all_terms = all_terms
        if not any(compile is k or (isinstance(compile, str) and compile == k) for k in COMPILE_MODES):
            raise ValueError(f"compile must be one of False, True, 'components', got {compile!r}")
        self._period = COMPILE_MODES[compile]()
        self._flat = (None, None) if compile == "components" else None  # (state, its flat tensor) of the last step
        if max_latency_steps is not None and (isinstance(max_latency_steps, bool) or
                                              not isinstance(max_latency_steps, int) or max_latency_steps < 0):
            raise ValueError(f"max_latency_steps must be an integer ≥ 0 or None, got {max_latency_steps!r}")
        self.max_latency_steps = max_latency_steps
        self._noise_gain: Tensor | None = None
        self._head: Tensor | None = None  # the ring buffer's head as a tensor while `traced_steps` is on
        self.rows = install(params, disturbances or Disturbances(), all_terms, max_latency_steps)
        self.reset()

    # ------------------------------------------------------------------ configuration
    @property
    def params(self) -> QuadParams:
        """The true vehicles [B] (payload excluded)."""
        return self.rows.params

    @property
    def disturbances(self) -> Disturbances:
        """The installed disturbances (tensors [B, ...])."""
        return self.rows.disturbances

    @property
    def terms(self) -> Terms:
        """The term groups of the dynamics this simulator evaluates (fixed at construction)."""
        return self.rows.terms

    @property
    def batch_size(self) -> int:
        return self.params.batch_size

    @property
    def device(self) -> torch.device:
        return self.params.device

    @property
    def dtype(self) -> torch.dtype:
        return self.params.dtype

    def set_disturbances(self, d: Disturbances) -> None:
        """Install a new set of disturbances (takes effect at the next step; call `reset` to restart)."""
        self.rows = install(self.params, d, self.all_terms, self.max_latency_steps)

    @property
    def motor_noise_gain(self) -> Tensor | None:
        """Per-env multiplier [B] of `motor_noise_std` (None: 1 for every env); see `set_motor_noise_gain`."""
        return self._noise_gain

    def set_motor_noise_gain(self, gain: Tensor | None) -> None:
        """Scale each env's motor noise by `gain` [B] (floating, ≥ 0; None: 1 for every env), from the next
        step on; kept across `reset` (a caller that draws a noise level per episode sets it after each reset).
        The tensor is used as given, not copied; its shape is checked, its values are not (no host sync)."""
        if gain is not None and (not isinstance(gain, Tensor) or tuple(gain.shape) != (self.batch_size,)
                                 or not gain.is_floating_point()):
            got = tuple(gain.shape) if isinstance(gain, Tensor) else type(gain).__name__
            raise ValueError(f"motor noise gain must be a floating tensor of shape ({self.batch_size},) or None, "
                             f"got {got}")
        self._noise_gain = gain

    # ------------------------------------------------------------------ episode control
    def reset(
        self,
        env_ids: Tensor | None = None,
        state: QuadState | None = None,
        params: QuadParams | None = None,
        disturbances: Disturbances | None = None,
    ) -> QuadState:
        """Restart the given envs (index tensor or bool mask; None: all) at `state` (a `QuadState` of the
        selected envs, or of the whole batch; default: hover at the origin). Clock, divergence flag,
        latency buffer (filled with the hover command) and wind of those envs restart too; the other envs'
        state, clocks, latency buffer and wind are untouched.

        params: a new vehicle for the selected envs (a `QuadParams` of the whole batch or, with an index
        tensor, of the selected envs); disturbances: new disturbances for the selected envs (tensors of the
        whole batch or of the selected envs; a missing part means none for those envs: no force/torque, no
        payload, no latency). The wind model and `motor_noise_std` are batch-wide: `disturbances.wind` must be
        the installed model (or None) and the noise level the installed one. Latencies above the buffer
        length fixed at construction are clipped to it. With a full-batch `state` (or none) this makes no
        host sync (a bool mask or index tensor both work); a subset `state` looks up the selected indices.
        An index tensor with parts of the selected envs only costs ∝ their number (`sim_rows.with_rows`).
        """
        B = self.batch_size
        if is_index(env_ids) and any(x is not None and batch_of(x) == env_ids.numel() != B
                                     for x in (state, params, disturbances)):
            return self._reset_rows(env_ids.reshape(-1), state, params, disturbances)
        mask = env_mask(env_ids, B, self.device)
        if params is not None:
            self.rows = with_params(self.rows, mask, env_ids is None, params)
        if disturbances is not None:
            self.rows = with_disturbances(self.rows, mask, disturbances)
        hover_rotor = self.params.hover_rotor_speeds().detach()
        new = reset_state(state, mask, hover_rotor)
        if env_ids is None:
            self._start(fresh_episode(new, hover_rotor, self.rows.buf_len))
            self.steps = 0
        else:
            self._start(restart_masked(self._episode(), mask, new, hover_rotor))
        if self.disturbances.wind is not None:
            self.disturbances.wind.reset(None if env_ids is None else mask)
        return self.state

    def _reset_rows(self, ids: Tensor, state: QuadState | None, params: QuadParams | None,
                    disturbances: Disturbances | None) -> QuadState:
        """`reset` of the envs `ids` [n] with state / params / disturbances given for those n envs only."""
        n = ids.numel()
        ids = ids.to(self.device, torch.long)
        for name, x in (("state", state), ("params", params), ("disturbances", disturbances)):
            if x is not None and batch_of(x) != n:
                raise ValueError(f"reset {name} has batch {batch_of(x)}; expected {n} (the selected envs) or "
                                 f"{self.batch_size}")
        self.rows, sub = with_rows(self.rows, ids, params, disturbances)
        self._start(restart_rows(self._episode(), ids, state, sub.hover_rotor_speeds().detach()))
        if self.disturbances.wind is not None:
            self.disturbances.wind.reset(ids)
        return self.state

    def _episode(self) -> Episode:
        return Episode(self.state, self.k, self.diverged, self._buf, self.last_command, self._wind)

    def _start(self, ep: Episode) -> None:
        self.state, self.k, self.diverged, self._buf, self.last_command, self._wind = ep

    def detach_(self) -> "QuadSim":
        """Cut the autograd history of what a step carries to the next (state, latency ring, last command,
        wind): truncated back-propagation through time starts a new window here. Values are unchanged."""
        ep = self._episode()
        self._start(Episode(ep.state.detach(), ep.k, ep.diverged, ep.buf.detach(), ep.last_command.detach(),
                            ep.wind.detach()))
        return self

    # ------------------------------------------------------------------ stepping
    @contextmanager
    def traced_steps(self):
        """While on, `step` is one traceable function of the simulator's tensors: the eager period
        (`control_period`, whatever `compile` says), the latency ring buffer's head a tensor (`_head`, the
        slot of the next write) written out of place, so a graph of a step serves every later step. `steps`
        still counts in Python; the caller advances it for the steps a graph took. On exit the head goes
        back to `steps`' count."""
        saved, flat = self._period, self._flat
        self._period, self._flat = control_period, None
        self._head = torch.tensor(self.steps % self.rows.buf_len, device=self.device)
        try:
            yield self
        finally:
            self._period, self._head, self._flat = saved, None, None if flat is None else (None, None)

    def model(self) -> VehicleModel:
        """The per-env vehicle model in force now (payload attached where its schedule says so)."""
        r = self.rows
        if r.model_loaded is None:
            return r.model_base
        if r.disturbances.payload_switch is None:
            return r.model_loaded
        return select_model(schedule_active(r.disturbances.payload_switch, self.t), r.model_loaded, r.model_base)

    def inputs(self) -> tuple[Tensor, Tensor]:
        """External force (world) and torque (body) in force now, each [B,3]: the switched constant ones plus
        the disturbances' time-varying profiles (if any) at each env's time."""
        r = self.rows
        d = r.disturbances
        f, tq = r.force, r.torque
        if d.force_switch is not None:
            f = f * schedule_active(d.force_switch, self.t)[:, None]
        if d.torque_switch is not None:
            tq = tq * schedule_active(d.torque_switch, self.t)[:, None]
        if d.force_profile is not None:
            f = f + d.force_profile(self.t).to(f.dtype)
        if d.torque_profile is not None:
            tq = tq + d.torque_profile(self.t).to(tq.dtype)
        return f, tq

    def step(self, command: Tensor) -> QuadState:
        """Apply rotor-speed command [B,4] (rad/s; delayed by the latency buffer, clipped, held for dt) and
        advance one control period. Returns the new state."""
        r = self.rows
        d = r.disturbances
        cmd = command.to(self.device, self.dtype)
        if r.latency is not None:
            head = self.steps % r.buf_len if self._head is None else self._head
            if self._head is not None:  # traced: the head is a tensor, the write out of place
                self._buf = self._buf.index_copy(0, head.reshape(1), cmd[None])
                self._head = (head + 1) % r.buf_len
            elif cmd.requires_grad or self._buf.requires_grad:  # in place would break backward through the delay
                self._buf = self._buf.index_copy(0, torch.tensor([head], device=self.device), cmd[None])
            else:
                self._buf[head] = cmd  # ring buffer slot write (no new allocation)
            slot = (head - r.latency) % r.buf_len  # [B]
            cmd = self._buf.gather(0, slot[None, :, None].expand(1, -1, 4)).squeeze(0)
        m = self.model()
        force, torque = self.inputs()
        self._wind = d.wind.step(self.dt).to(self.device, self.dtype) if d.wind is not None else self._wind
        noise = None
        if d.motor_noise_std > 0:
            noise = self._draw_motor_noise(d.motor_noise_std)
            if self.noise_tiles > 1:
                noise = noise.repeat(self.noise_tiles, 1)
            if self._noise_gain is not None:
                noise = noise * self._noise_gain[:, None]
        x = self._flat[1] if self._flat is not None and self._flat[0] is self.state else self.state.flat()
        x, self.diverged = self._period(m, x, cmd, self.dt, self.substeps, self._wind, force,
                                        torque, r.terms, noise, self.diverged, d.motor_noise_clip)
        self.state = QuadState.from_flat(x)
        if self._flat is not None:  # the next step takes `x` as it is (batch-major) instead of concatenating
            self._flat = (self.state, x)
        self.last_command = cmd
        self.k = self.k + 1
        self.steps += 1
        return self.state

    def _draw_motor_noise(self, std: float) -> Tensor:
        """This period's motor noise of the first B / noise_tiles envs [B / noise_tiles, 4] (rad/s): each block
        of `noise_blocks` drawn from its own generator, tiled."""
        parts = []
        for rows, tiles, g in self.noise_blocks:
            x = std * torch.randn((rows, 4), generator=g, device=self.device, dtype=self.dtype)
            parts.append(x if tiles == 1 else x.repeat(tiles, 1))
        return parts[0] if len(parts) == 1 else torch.cat(parts, 0)

    @property
    def t(self) -> Tensor:
        """Per-env time since reset [B] (s), k·dt from an integer period counter (no drift)."""
        return self.k.to(self.dtype) * self.dt

    @property
    def wind(self) -> Tensor:
        """Wind velocity [B,3] (m/s, world) applied over the last period."""
        return self._wind

    def specific_force(self) -> Tensor:
        """Specific force [B,3] (m/s², body axes) an IMU at the body-frame origin measures now: Rᵀ(a − g),
        from the dynamics at the current state under the last applied command and disturbances."""
        m = self.model()
        force, torque = self.inputs()
        s = self.state
        dx = derivatives(m, *s.as_tuple(), clip_command(m, self.last_command), self._wind, force, torque, self.terms)
        g = torch.tensor((0.0, 0.0, -GRAVITY), dtype=self.dtype, device=self.device)
        return quat_rotate_inverse(s.quat, dx.vel - g)
