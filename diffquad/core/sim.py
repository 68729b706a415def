"""`QuadSim`: the stateful batched simulator around the functional core.

It holds the batch state, a per-env clock, the disturbance schedules, the latency ring buffer and a per-env
divergence flag. The step loop has no host syncs: an env whose state goes non-finite is frozen at its last
finite state and flagged in `diverged`, and the rest of the batch keeps running.
"""

from __future__ import annotations

import torch
from torch import Tensor

from diffquad.core.batch import env_mask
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
from diffquad.core.integrator import advance, clip_command, default_substeps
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
    flags). The whole function compiles as one graph."""
    new = advance(m, x, cmd, dt, substeps, wind, force, torque, terms)
    if rotor_noise is not None:
        noisy = new[:, 13:] + rotor_noise
        if noise_clip:  # the rotor speeds stay within the motor range (as the paper's simulator does)
            noisy = torch.minimum(torch.maximum(noisy, m.omega_min), m.omega_max)
        new = torch.cat((new[:, :13], noisy), -1)
    finite = torch.isfinite(new).all(-1)
    ok = finite & ~diverged
    return torch.where(ok[:, None], new, x), diverged | ~finite


class QuadSim:
    """Batched simulator of `params.batch_size` vehicles.

    params: the true vehicle(s) (payload excluded: it comes from `disturbances`); dt: control period (s);
    substeps: RK4 substeps per period (default: `default_substeps`); disturbances: what to apply;
    generator: a `torch.Generator` for motor noise; compile: run the per-period integration through
    `torch.compile` (fast path; the first step compiles for 10–60 s, once per batch size and term set; torch
    keeps at most 8 versions per function, so reset with `torch._dynamo.reset()` when sweeping many batch
    sizes in one process); all_terms: evaluate every term of
    the dynamics even where the vehicle's coefficients are zero (default: only the groups it has, exact).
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
    ) -> None:
        if not isinstance(params, QuadParams):
            raise ValueError(f"params must be a QuadParams, got {type(params).__name__}")
        if not (isinstance(dt, (int, float)) and 0 < dt < float("inf")):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        params.validate()
        self.dt = float(dt)
        self.substeps = default_substeps(params, dt) if substeps is None else int(substeps)
        if self.substeps < 1:
            raise ValueError(f"substeps must be ≥ 1, got {substeps!r}")
        self.params = params
        self.generator = generator
        self.all_terms = all_terms
        self._period = torch.compile(control_period, fullgraph=True, dynamic=False) if compile else control_period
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
        self._buf_len = 1 if lat is None else int(lat.max()) + 1 if lat.numel() else 1

    # ------------------------------------------------------------------ episode control
    def reset(self, env_ids: Tensor | None = None, state: QuadState | None = None) -> QuadState:
        """Restart the given envs (index tensor or bool mask; None: all) at `state` (a `QuadState` of the
        selected envs, or of the whole batch; default: hover at the origin). Clock, divergence flag,
        latency buffer (filled with the hover command) and wind of those envs restart too."""
        B = self.batch_size
        mask = self._mask(env_ids)
        hover = QuadState.hover(self.params).detach()
        if state is None:
            new = hover
        else:
            state.validate()
            if state.batch_size == B:
                new = state
            else:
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
            self._buf = hover.rotor[None].expand(self._buf_len, B, 4).clone()
            self.steps = 0
            self.last_command = hover.rotor.clone()
        else:
            self.state = QuadState.where(mask, new, self.state)
            self.k = torch.where(mask, torch.zeros_like(self.k), self.k)
            self.diverged = self.diverged & ~mask
            self._buf = torch.where(mask[None, :, None], hover.rotor[None], self._buf)
            self.last_command = torch.where(mask[:, None], hover.rotor, self.last_command)
        if self.disturbances.wind is not None:
            self.disturbances.wind.reset(None if env_ids is None else mask.nonzero().squeeze(-1))
        self._wind = torch.zeros(B, 3, device=self.device, dtype=self.dtype)
        return self.state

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

    def step(self, command: Tensor) -> QuadState:
        """Apply rotor-speed command [B,4] (rad/s; delayed by the latency buffer, clipped, held for dt) and
        advance one control period. Returns the new state."""
        d = self.disturbances
        cmd = command.to(self.device, self.dtype)
        if self._latency is not None:
            head = self.steps % self._buf_len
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
