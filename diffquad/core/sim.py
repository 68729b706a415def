"""`QuadSim`: the stateful batched simulator around the functional core.

It holds the batch state, a per-env clock, the disturbance schedules, the latency ring buffer and a per-env
divergence flag. The step loop has no host syncs: an env whose state goes non-finite is frozen at its last
finite state and flagged in `diverged`, and the rest of the batch keeps running.
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

from diffquad.core.batch import env_mask, merge_envs
from diffquad.core.checks import check_dt
from diffquad.core.constants import GRAVITY
from diffquad.core.disturbance import Disturbances, schedule_active
from diffquad.core.dynamics import (
    ALL_TERMS,
    Terms,
    VehicleModel,
    derivatives,
    select_model,
    terms_for,
    vehicle_model,
)
from diffquad.core.integrator import advance, clip_command, default_substeps, rk4_substep
from diffquad.core.params import QuadParams, attach_point_mass
from diffquad.core.rotation import quat_rotate_inverse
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
            first_line = (str(e).strip().splitlines() or [""])[0][:200]
            warnings.warn(f"torch.compile of the simulator failed ({type(e).__name__}: {first_line}); running it "
                          "eagerly", RuntimeWarning, stacklevel=3)
            chosen = fn
            return fn(*args, **kwargs)
        chosen = compiled
        return out

    return call


class QuadSim:
    """Batched simulator of `params.batch_size` vehicles.

    params: the true vehicle(s) (payload excluded: it comes from `disturbances`); dt: control period (s);
    substeps: RK4 substeps per period (default: `default_substeps`); disturbances: what to apply;
    generator: a `torch.Generator` for motor noise; compile: run each RK4 substep of a period (with the
    period's noise and divergence masking: `substep_period`) through `torch.compile` (fast path, eager where
    compiling fails: `compiled_or_eager`; the first step compiles for 10–80 s, once per batch size and term
    set; torch keeps at most 8 versions per function, so reset with `torch._dynamo.reset()` when sweeping many
    batch sizes in one process); all_terms: evaluate every term of the dynamics even where the vehicle's
    coefficients are zero (default: only the groups it has, exact);
    max_latency_steps: length of the latency ring buffer minus one (default: the largest latency of the
    initial disturbances). The term set and the buffer length are fixed at construction (and by
    `set_disturbances`): `reset(env_ids, params=..., disturbances=...)` swaps vehicles and disturbances of some
    envs without host syncs, so construct with a superset (`all_terms=True` for vehicles with rotor
    aerodynamics or a payload that the first ones lack, `max_latency_steps` ≥ any later latency).
    """

    def __init__(
        self,
        params: QuadParams,
        dt: float = 0.01,
        substeps: int | None = None,
        disturbances: Disturbances | None = None,
        generator: torch.Generator | None = None,
        compile: bool = False,
        all_terms: bool = False,
        max_latency_steps: int | None = None,
    ) -> None:
        if not isinstance(params, QuadParams):
            raise ValueError(f"params must be a QuadParams, got {type(params).__name__}")
        check_dt(dt)
        params.validate()
        self.dt = float(dt)
        self.substeps = default_substeps(params, dt) if substeps is None else int(substeps)
        if self.substeps < 1:
            raise ValueError(f"substeps must be ≥ 1, got {substeps!r}")
        self.params = params
        self.generator = generator
        self.all_terms = all_terms
        self._period = substep_period(compiled_or_eager(masked_substep)) if compile else control_period
        if max_latency_steps is not None and (isinstance(max_latency_steps, bool) or
                                              not isinstance(max_latency_steps, int) or max_latency_steps < 0):
            raise ValueError(f"max_latency_steps must be an integer ≥ 0 or None, got {max_latency_steps!r}")
        self.max_latency_steps = max_latency_steps
        self.set_disturbances(disturbances or Disturbances())
        self.reset()

    # ------------------------------------------------------------------ configuration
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
        B, dev, dt = self.batch_size, self.device, self.dtype
        d.validate(B)
        self.disturbances = d
        z = torch.zeros(B, 3, device=dev, dtype=dt)
        self._force = z if d.force is None else d.force.to(dev, dt)
        self._torque = z if d.torque is None else d.torque.to(dev, dt)
        self.terms = ALL_TERMS if self.all_terms else terms_for(self.params, payload=d.payload_mass is not None)
        self._model_base = vehicle_model(self.params)
        if d.payload_mass is not None:
            loaded = attach_point_mass(self.params, d.payload_mass.to(dev, dt), d.payload_offset.to(dev, dt))
            self._model_loaded = vehicle_model(loaded)
        else:
            self._model_loaded = None
        lat = d.latency_steps
        self._latency = None if lat is None else lat.to(device=dev, dtype=torch.long)
        need = 0 if lat is None or not lat.numel() else int(lat.max())
        if self.max_latency_steps is not None:
            if need > self.max_latency_steps:
                raise ValueError(f"Disturbances.latency_steps reach {need}, above max_latency_steps="
                                 f"{self.max_latency_steps}")
            need = self.max_latency_steps
            if self._latency is None and need > 0:
                self._latency = torch.zeros(B, device=dev, dtype=torch.long)
        self._buf_len = need + 1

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

        params: a new vehicle for the selected envs (a `QuadParams` of the whole batch: only the selected rows
        are used); disturbances: new disturbances for the selected envs (whole-batch tensors; the selected rows
        are used; a missing part means none for those envs: no force/torque, no payload, no latency). The
        wind model and `motor_noise_std` are batch-wide: `disturbances.wind` must be the installed model (or
        None) and the noise level the installed one. Latencies above the buffer length fixed at construction
        are clipped to it. With a full-batch `state` (or none) this makes no host sync (a bool mask or index
        tensor both work); a subset `state` looks up the selected indices.
        """
        B = self.batch_size
        if _is_index(env_ids) and any(x is not None and _batch_of(x) == env_ids.numel() != B
                                      for x in (state, params, disturbances)):
            return self._reset_rows(env_ids.reshape(-1), state, params, disturbances)
        mask = self._mask(env_ids)
        if params is not None:
            self._replace_params(mask, env_ids is None, params)
        if disturbances is not None:
            self._replace_disturbances(mask, disturbances)
        hover_rotor = self.params.hover_rotor_speeds().detach()
        z3 = torch.zeros(B, 3, device=self.device, dtype=self.dtype)
        quat = torch.nn.functional.pad(torch.ones(B, 1, device=self.device, dtype=self.dtype), (0, 3))
        hover = QuadState.unchecked(z3, z3, quat, z3, hover_rotor)
        if state is None:
            new = hover
        else:
            if not isinstance(state, QuadState):
                raise ValueError(f"reset state must be a QuadState, got {type(state).__name__}")
            if state.batch_size == B:
                _check_shapes(state, B)  # shapes only: a non-finite value is caught by the divergence mask
                new = state
            else:
                state.validate()
                idx = mask.nonzero().squeeze(-1)
                if state.batch_size != idx.numel():
                    raise ValueError(f"reset state has batch {state.batch_size}; expected {B} or {idx.numel()}")
                new = hover.map(torch.clone)
                for name in ("pos", "vel", "quat", "omega", "rotor"):
                    getattr(new, name)[idx] = getattr(state, name).to(self.device, self.dtype)
        new = new.to(self.device, self.dtype)
        if env_ids is None:
            self.state = new
            self.k = torch.zeros(B, device=self.device, dtype=torch.long)
            self.diverged = torch.zeros(B, dtype=torch.bool, device=self.device)
            self._buf = hover_rotor[None].expand(self._buf_len, B, 4).clone()
            self.steps = 0
            self.last_command = hover_rotor.clone()
            self._wind = torch.zeros(B, 3, device=self.device, dtype=self.dtype)
            if self.disturbances.wind is not None:
                self.disturbances.wind.reset(None)
        else:
            self.state = QuadState.where(mask, new, self.state)
            self.k = torch.where(mask, torch.zeros_like(self.k), self.k)
            self.diverged = self.diverged & ~mask
            self._buf = torch.where(mask[None, :, None], hover_rotor[None], self._buf)
            self.last_command = torch.where(mask[:, None], hover_rotor, self.last_command)
            self._wind = torch.where(mask[:, None], torch.zeros_like(self._wind), self._wind)
            if self.disturbances.wind is not None:
                self.disturbances.wind.reset(mask)
        return self.state

    def _reset_rows(self, ids: Tensor, state: QuadState | None, params: QuadParams | None,
                    disturbances: Disturbances | None) -> QuadState:
        """`reset` of the envs `ids` [n] with state / params / disturbances given for those n envs only:
        every derived quantity is computed for the n rows and scattered in (cost ∝ n; no host sync)."""
        n, dev, dt = ids.numel(), self.device, self.dtype
        ids = ids.to(dev, torch.long)
        for name, x in (("state", state), ("params", params), ("disturbances", disturbances)):
            if x is not None and _batch_of(x) != n:
                raise ValueError(f"reset {name} has batch {_batch_of(x)}; expected {n} (the selected envs) or "
                                 f"{self.batch_size}")

        def put(full: Tensor, rows: Tensor) -> Tensor:
            return full.index_copy(0, ids, rows.to(full.device, full.dtype))

        if params is not None:
            sub = params.to(dev, dt)
            self.params = QuadParams(**{k: put(v, getattr(sub, k)) for k, v in self.params.as_dict().items()})
            self._model_base = VehicleModel(*(put(a, b) for a, b in zip(self._model_base, vehicle_model(sub))))
        else:
            sub = self.params[ids]
        if disturbances is not None:
            self._replace_disturbance_rows(ids, sub, disturbances, put)
        elif params is not None and self._model_loaded is not None:
            d = self.disturbances
            loaded = attach_point_mass(sub, d.payload_mass[ids], d.payload_offset[ids])
            self._model_loaded = VehicleModel(*(put(a, b) for a, b in zip(self._model_loaded, vehicle_model(loaded))))
        hover_rotor = sub.hover_rotor_speeds().detach()
        if state is None:
            z3 = torch.zeros(n, 3, device=dev, dtype=dt)
            quat = torch.nn.functional.pad(torch.ones(n, 1, device=dev, dtype=dt), (0, 3))
            state = QuadState.unchecked(z3, z3, quat, z3, hover_rotor)
        else:
            _check_shapes(state, n)
        self.state = QuadState.unchecked(*(put(a, b) for a, b in zip(self.state.as_tuple(), state.as_tuple())))
        self.k = self.k.index_fill(0, ids, 0)
        self.diverged = self.diverged.index_fill(0, ids, False)
        self._buf = self._buf.index_copy(1, ids, hover_rotor[None].expand(self._buf_len, n, 4))
        self.last_command = put(self.last_command, hover_rotor)
        self._wind = self._wind.index_fill(0, ids, 0.0)
        if self.disturbances.wind is not None:
            self.disturbances.wind.reset(ids)
        return self.state

    def _replace_disturbance_rows(self, ids: Tensor, sub: QuadParams, new: Disturbances, put) -> None:
        """Disturbances of the envs `ids` from `new` (given for those envs only); see `_replace_disturbances`."""
        B, dev = self.batch_size, self.device
        full = Disturbances(wind=new.wind, motor_noise_std=new.motor_noise_std, motor_noise_clip=new.motor_noise_clip)
        mask = torch.zeros(B, dtype=torch.bool, device=dev).index_fill(0, ids, True)

        def spread(v: Tensor | None, fill: float = 0.0) -> Tensor | None:
            if v is None:
                return None
            out = torch.full((B, *v.shape[1:]), fill, device=dev, dtype=v.dtype)
            return out.index_copy(0, ids, v.to(dev))

        full.force, full.torque = spread(new.force), spread(new.torque)
        full.payload_mass, full.payload_offset = spread(new.payload_mass), spread(new.payload_offset)
        full.latency_steps = spread(new.latency_steps)
        for name in ("force_switch", "torque_switch", "payload_switch"):
            setattr(full, name, spread(getattr(new, name), float("inf")))
        loaded_before = self._model_loaded
        self._replace_disturbances(mask, full, refresh=False)
        d = self.disturbances
        if d.payload_mass is None:
            return
        loaded = vehicle_model(attach_point_mass(sub, d.payload_mass[ids], d.payload_offset[ids]))
        if loaded_before is None:
            self._refresh_loaded_model()
        else:
            self._model_loaded = VehicleModel(*(put(a, b) for a, b in zip(loaded_before, loaded)))

    def _replace_params(self, mask: Tensor, everything: bool, params: QuadParams) -> None:
        """Swap the vehicle of the masked envs (no host sync; the term set stays the one of construction)."""
        if not isinstance(params, QuadParams):
            raise ValueError(f"params must be a QuadParams, got {type(params).__name__}")
        if params.batch_size != self.batch_size:
            raise ValueError(f"reset params have batch {params.batch_size}; expected the whole batch "
                             f"{self.batch_size} (only the selected envs are used)")
        p = params.to(self.device, self.dtype)
        if not everything:
            p = QuadParams(**{k: merge_envs(mask, v, getattr(self.params, k)) for k, v in p.as_dict().items()})
        self.params = p
        self._model_base = vehicle_model(p)
        self._refresh_loaded_model()

    def _refresh_loaded_model(self) -> None:
        d = self.disturbances
        if d.payload_mass is None:
            self._model_loaded = None
        else:
            self._model_loaded = vehicle_model(attach_point_mass(self.params, d.payload_mass, d.payload_offset))

    def _replace_disturbances(self, mask: Tensor, new: Disturbances, refresh: bool = True) -> None:
        """Merge `new` into the installed disturbances for the masked envs (no host sync)."""
        old, B = self.disturbances, self.batch_size
        if not isinstance(new, Disturbances):
            raise ValueError(f"disturbances must be a Disturbances, got {type(new).__name__}")
        if new.wind is not None and new.wind is not old.wind:
            raise ValueError("reset cannot install a new wind model for some envs: pass the installed one or None "
                             "(use set_disturbances to replace it for the whole batch)")
        if new.motor_noise_std != old.motor_noise_std or new.motor_noise_clip != old.motor_noise_clip:
            raise ValueError(f"motor_noise_std and motor_noise_clip are batch-wide ({old.motor_noise_std}, "
                             f"{old.motor_noise_clip}); reset got ({new.motor_noise_std}, {new.motor_noise_clip})")
        for name, shape in (("force", (B, 3)), ("torque", (B, 3)), ("payload_mass", (B,)),
                            ("payload_offset", (B, 3)), ("latency_steps", (B,))):
            v = getattr(new, name)
            if v is not None and (not isinstance(v, Tensor) or tuple(v.shape) != shape):
                raise ValueError(f"Disturbances.{name} must be a tensor of shape {shape} for reset")
        if (new.payload_mass is None) != (new.payload_offset is None):
            raise ValueError("Disturbances.payload_mass and payload_offset must be given together")
        if new.payload_mass is not None and not self.terms.com:
            raise ValueError("this QuadSim was built without the COM-offset terms: construct it with "
                             "all_terms=True (or an initial payload) to install payloads on reset")
        dev, dt = self.device, self.dtype
        zero3 = torch.zeros(B, 3, device=dev, dtype=dt)

        def pick(new_v: Tensor | None, old_v: Tensor | None, fill: Tensor) -> Tensor:
            a = fill if new_v is None else new_v.to(dev, fill.dtype)
            b = fill if old_v is None else old_v.to(dev, fill.dtype)
            return merge_envs(mask, a, b)

        self._force = pick(new.force, self._force, zero3)
        self._torque = pick(new.torque, self._torque, zero3)
        merged = Disturbances(wind=old.wind, motor_noise_std=old.motor_noise_std,
                              motor_noise_clip=old.motor_noise_clip)
        merged.force, merged.torque = self._force, self._torque
        for name in ("force_switch", "torque_switch", "payload_switch"):
            setattr(merged, name, _merge_switch(mask, getattr(new, name), getattr(old, name), B, dev, dt))
        if new.payload_mass is not None or old.payload_mass is not None:
            merged.payload_mass = pick(new.payload_mass, old.payload_mass, torch.zeros(B, device=dev, dtype=dt))
            merged.payload_offset = pick(new.payload_offset, old.payload_offset, zero3)
        if self._latency is not None or new.latency_steps is not None:
            if self._latency is None:
                raise ValueError("this QuadSim has no latency buffer: construct it with max_latency_steps ≥ the "
                                 "largest latency reset will install")
            lat = torch.zeros(B, device=dev, dtype=torch.long) if new.latency_steps is None else new.latency_steps
            lat = lat.to(dev, torch.long).clamp(0, self._buf_len - 1)
            self._latency = merge_envs(mask, lat, self._latency)
            merged.latency_steps = self._latency
        self.disturbances = merged
        if refresh:
            self._refresh_loaded_model()

    def _mask(self, env_ids: Tensor | None) -> Tensor:
        return env_mask(env_ids, self.batch_size, self.device)

    # ------------------------------------------------------------------ stepping
    def model(self) -> VehicleModel:
        """The per-env vehicle model in force now (payload attached where its schedule says so)."""
        d = self.disturbances
        if self._model_loaded is None:
            return self._model_base
        if d.payload_switch is None:
            return self._model_loaded
        return select_model(schedule_active(d.payload_switch, self.t), self._model_loaded, self._model_base)

    def inputs(self) -> tuple[Tensor, Tensor]:
        """External force (world) and torque (body) in force now, each [B,3]."""
        d = self.disturbances
        f, tq = self._force, self._torque
        if d.force_switch is not None:
            f = f * schedule_active(d.force_switch, self.t)[:, None]
        if d.torque_switch is not None:
            tq = tq * schedule_active(d.torque_switch, self.t)[:, None]
        return f, tq

    #: the motor noise of the batch is `noise_tiles` copies of the noise of its first B / noise_tiles envs
    #: (a stack of K controllers on the same trials: each sees the noise of an unstacked run of the trials)
    noise_tiles: int = 1
    #: per-env multiplier [B] of `motor_noise_std` (None: 1 for every env); set by a caller that draws a noise
    #: level per episode (the xadap training task), kept across `reset` (the caller owns it)
    motor_noise_gain: Tensor | None = None

    def step(self, command: Tensor) -> QuadState:
        """Apply rotor-speed command [B,4] (rad/s; delayed by the latency buffer, clipped, held for dt) and
        advance one control period. Returns the new state."""
        d = self.disturbances
        cmd = command.to(self.device, self.dtype)
        if self._latency is not None:
            head = self.steps % self._buf_len
            if cmd.requires_grad or self._buf.requires_grad:  # in place would break backward through the delay
                self._buf = self._buf.index_copy(0, torch.tensor([head], device=self.device), cmd[None])
            else:
                self._buf[head] = cmd  # ring buffer slot write (no new allocation)
            slot = (head - self._latency) % self._buf_len  # [B]
            cmd = self._buf.gather(0, slot[None, :, None].expand(1, -1, 4)).squeeze(0)
        m = self.model()
        force, torque = self.inputs()
        self._wind = d.wind.step(self.dt).to(self.device, self.dtype) if d.wind is not None else self._wind
        noise = None
        if d.motor_noise_std > 0:
            noise = d.motor_noise_std * torch.randn(
                (self.batch_size // self.noise_tiles, 4), generator=self.generator, device=self.device,
                dtype=self.dtype
            )
            if self.noise_tiles > 1:
                noise = noise.repeat(self.noise_tiles, 1)
            if self.motor_noise_gain is not None:
                noise = noise * self.motor_noise_gain[:, None]
        x, self.diverged = self._period(m, self.state.flat(), cmd, self.dt, self.substeps, self._wind, force,
                                        torque, self.terms, noise, self.diverged, d.motor_noise_clip)
        self.state = QuadState.from_flat(x)
        self.last_command = cmd
        self.k = self.k + 1
        self.steps += 1
        return self.state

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


def _merge_switch(mask: Tensor, new: Tensor | None, old: Tensor | None, B: int, dev, dt) -> Tensor | None:
    """Per-env on/off schedule: `new` rows where mask, else `old`; None (always on) becomes one switch at −inf,
    and both are padded with +inf (unused) slots to the same width."""
    if new is None and old is None:
        return None
    always = torch.full((B, 1), -float("inf"), device=dev, dtype=dt)
    a = always if new is None else new.to(dev, dt)
    b = always if old is None else old.to(dev, dt)
    K = max(a.shape[1], b.shape[1])
    a = torch.nn.functional.pad(a, (0, K - a.shape[1]), value=float("inf"))
    b = torch.nn.functional.pad(b, (0, K - b.shape[1]), value=float("inf"))
    return torch.where(mask[:, None], a, b)


def _check_shapes(state: QuadState, B: int) -> None:
    """Shape check of a whole-batch reset state (reads no values: no host sync)."""
    for name in ("pos", "vel", "quat", "omega", "rotor"):
        t = getattr(state, name)
        width = 4 if name in ("quat", "rotor") else 3
        if not isinstance(t, Tensor) or tuple(t.shape) != (B, width) or not t.is_floating_point():
            got = tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__
            raise ValueError(f"reset state field {name!r} must be a floating tensor of shape ({B}, {width}), got {got}")


def _is_index(env_ids) -> bool:
    return isinstance(env_ids, Tensor) and not env_ids.dtype.is_floating_point and env_ids.dtype != torch.bool


def _batch_of(x) -> int:
    """Leading size of a QuadState, QuadParams or Disturbances (the first tensor field of the latter)."""
    if isinstance(x, (QuadState, QuadParams)):
        return x.batch_size
    for name in ("force", "torque", "payload_mass", "latency_steps", "force_switch", "torque_switch",
                 "payload_switch"):
        v = getattr(x, name, None)
        if isinstance(v, Tensor):
            return v.shape[0]
    return -1
