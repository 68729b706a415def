"""The data a `QuadSim` steps, and its partial resets: whole-batch installs, masked merges and row scatters.

Two records, both batch-first (B envs, `L` = latency ring length = largest latency + 1):

* `Rows` — what each env flies with, installed by `QuadSim(...)`, `set_disturbances` and `reset(params=...,
  disturbances=...)`; the step reads it and never writes it:
  params `QuadParams` [B] (the true vehicle, payload excluded); disturbances `Disturbances` (tensors [B, ...]);
  terms (the dynamics' term groups, fixed at install); model_base `VehicleModel` [B] of params; model_loaded
  `VehicleModel` [B] with the payload attached (None: no payload); force [B,3] N (world) and torque [B,3] N m
  (body) before their on/off schedules; latency [B] long, control periods (None: no latency buffer);
  buf_len = L.
* `Episode` — what a step advances: state `QuadState` [B]; k [B] long, periods since reset; diverged [B] bool;
  buf [L,B,4] rad/s, the latency ring of commands; last_command [B,4] rad/s; wind [B,3] m/s (world).

Every function here is pure (returns new records, never writes a simulator) and free of host syncs, except
where noted: a mask path (`with_params`, `with_disturbances`, `restart_masked`) merges whole-batch tensors
with `torch.where`; a row path (`with_rows`, `restart_rows`) computes the n selected rows and scatters them
in with `index_copy` (cost ∝ n).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from diffquad.core.batch import merge_envs
from diffquad.core.disturbance import Disturbances
from diffquad.core.dynamics import ALL_TERMS, Terms, VehicleModel, terms_for, vehicle_model
from diffquad.core.params import QuadParams, attach_point_mass
from diffquad.core.state import QuadState


@dataclass(frozen=True)
class Rows:
    """What each env flies with (see the module docstring for the shapes)."""

    params: QuadParams
    disturbances: Disturbances
    terms: Terms
    model_base: VehicleModel
    model_loaded: VehicleModel | None
    force: Tensor
    torque: Tensor
    latency: Tensor | None
    buf_len: int


class Episode(NamedTuple):
    """What a step advances (see the module docstring for the shapes)."""

    state: QuadState
    k: Tensor
    diverged: Tensor
    buf: Tensor
    last_command: Tensor
    wind: Tensor


# ---------------------------------------------------------------------- whole batch
def install(params: QuadParams, d: Disturbances, all_terms: bool, max_latency_steps: int | None) -> Rows:
    """`Rows` of the vehicles `params` [B] under disturbances `d` (validated here, which reads values). The
    term set is all terms if `all_terms`, else the groups the vehicles (and a payload) need; the latency ring
    holds `max_latency_steps` + 1 commands (None: the largest latency of `d` + 1)."""
    B, dev, dt = params.batch_size, params.device, params.dtype
    d.validate(B)
    z = torch.zeros(B, 3, device=dev, dtype=dt)
    force = z if d.force is None else d.force.to(dev, dt)
    torque = z if d.torque is None else d.torque.to(dev, dt)
    terms = ALL_TERMS if all_terms else terms_for(params, payload=d.payload_mass is not None)
    lat = d.latency_steps
    latency = None if lat is None else lat.to(device=dev, dtype=torch.long)
    need = 0 if lat is None or not lat.numel() else int(lat.max())
    if max_latency_steps is not None:
        if need > max_latency_steps:
            raise ValueError(f"Disturbances.latency_steps reach {need}, above max_latency_steps={max_latency_steps}")
        need = max_latency_steps
        if latency is None and need > 0:
            latency = torch.zeros(B, device=dev, dtype=torch.long)
    return Rows(params, d, terms, vehicle_model(params), loaded_model(params, d), force, torque, latency, need + 1)


def loaded_model(params: QuadParams, d: Disturbances) -> VehicleModel | None:
    """The vehicle model [B] of `params` with `d`'s payload attached (None when `d` has no payload)."""
    if d.payload_mass is None:
        return None
    p = params
    return vehicle_model(attach_point_mass(p, d.payload_mass.to(p.device, p.dtype), d.payload_offset.to(p.device, p.dtype)))


def hover_states(n: int, hover_rotor: Tensor) -> QuadState:
    """n envs at rest at the origin, level, rotors at `hover_rotor` [n,4] rad/s."""
    dev, dt = hover_rotor.device, hover_rotor.dtype
    z3 = torch.zeros(n, 3, device=dev, dtype=dt)
    quat = torch.nn.functional.pad(torch.ones(n, 1, device=dev, dtype=dt), (0, 3))
    return QuadState.unchecked(z3, z3, quat, z3, hover_rotor)


def fresh_episode(state: QuadState, hover_rotor: Tensor, buf_len: int) -> Episode:
    """Every env restarted at `state` [B]: clock 0, not diverged, latency ring full of `hover_rotor` [B,4]."""
    B = hover_rotor.shape[0]
    dev, dt = hover_rotor.device, hover_rotor.dtype
    return Episode(state, torch.zeros(B, device=dev, dtype=torch.long), torch.zeros(B, dtype=torch.bool, device=dev),
                   hover_rotor[None].expand(buf_len, B, 4).clone(), hover_rotor.clone(),
                   torch.zeros(B, 3, device=dev, dtype=dt))


# ---------------------------------------------------------------------- masked merges
def reset_state(state: QuadState | None, mask: Tensor, hover_rotor: Tensor) -> QuadState:
    """The whole-batch state [B] a reset installs where `mask` [B]: `state` given for the whole batch (shapes
    checked, no values read), for the masked envs only (looks their indices up: a host sync), or hover."""
    B = mask.shape[0]
    hover = hover_states(B, hover_rotor)
    if state is None:
        return hover
    if not isinstance(state, QuadState):
        raise ValueError(f"reset state must be a QuadState, got {type(state).__name__}")
    dev, dt = hover_rotor.device, hover_rotor.dtype
    if state.batch_size == B:
        check_shapes(state, B)  # shapes only: a non-finite value is caught by the divergence mask
        return state.to(dev, dt)
    state.validate()
    idx = mask.nonzero().squeeze(-1)
    if state.batch_size != idx.numel():
        raise ValueError(f"reset state has batch {state.batch_size}; expected {B} or {idx.numel()}")
    new = hover.map(torch.clone)
    for name in ("pos", "vel", "quat", "omega", "rotor"):
        getattr(new, name)[idx] = getattr(state, name).to(dev, dt)
    return new.to(dev, dt)


def restart_masked(ep: Episode, mask: Tensor, state: QuadState, hover_rotor: Tensor) -> Episode:
    """`ep` with the envs of `mask` [B] restarted at `state` [B] (see `fresh_episode`); the others untouched."""
    return Episode(QuadState.where(mask, state, ep.state), torch.where(mask, torch.zeros_like(ep.k), ep.k),
                   ep.diverged & ~mask, torch.where(mask[None, :, None], hover_rotor[None], ep.buf),
                   torch.where(mask[:, None], hover_rotor, ep.last_command),
                   torch.where(mask[:, None], torch.zeros_like(ep.wind), ep.wind))


def with_params(rows: Rows, mask: Tensor, everything: bool, params: QuadParams) -> Rows:
    """`rows` with the vehicle of the envs of `mask` [B] from `params` [B] (all of it if `everything`); the
    term set stays the installed one."""
    if not isinstance(params, QuadParams):
        raise ValueError(f"params must be a QuadParams, got {type(params).__name__}")
    old = rows.params
    if params.batch_size != old.batch_size:
        raise ValueError(f"reset params have batch {params.batch_size}; expected the whole batch "
                         f"{old.batch_size} (only the selected envs are used)")
    p = params.to(old.device, old.dtype)
    if not everything:
        p = QuadParams(**{k: merge_envs(mask, v, getattr(old, k)) for k, v in p.as_dict().items()})
    return dataclasses.replace(rows, params=p, model_base=vehicle_model(p), model_loaded=_loaded(p, rows.disturbances))


def _loaded(params: QuadParams, d: Disturbances) -> VehicleModel | None:
    """`loaded_model` of disturbances already on the vehicles' device and dtype."""
    return None if d.payload_mass is None else vehicle_model(attach_point_mass(params, d.payload_mass, d.payload_offset))


def with_disturbances(rows: Rows, mask: Tensor, new: Disturbances, refresh: bool = True) -> Rows:
    """`rows` with `new` (whole-batch tensors) merged into the installed disturbances for the envs of `mask`
    [B]; a missing part means none for those envs. The wind model and the motor-noise level are batch-wide:
    `new` must carry the installed ones (or no wind). Latencies are clipped to the ring. `refresh`: rebuild
    the loaded model (else it is left as it was, for `with_rows` to scatter)."""
    old, B = rows.disturbances, rows.params.batch_size
    _check_mergeable(rows, new, B)
    dev, dt = rows.params.device, rows.params.dtype
    zero3 = torch.zeros(B, 3, device=dev, dtype=dt)

    def pick(new_v: Tensor | None, old_v: Tensor | None, fill: Tensor) -> Tensor:
        a = fill if new_v is None else new_v.to(dev, fill.dtype)
        b = fill if old_v is None else old_v.to(dev, fill.dtype)
        return merge_envs(mask, a, b)

    force, torque = pick(new.force, rows.force, zero3), pick(new.torque, rows.torque, zero3)
    merged = Disturbances(wind=old.wind, motor_noise_std=old.motor_noise_std, motor_noise_clip=old.motor_noise_clip,
                          force_profile=old.force_profile, torque_profile=old.torque_profile)
    merged.force, merged.torque = force, torque
    for name in ("force_switch", "torque_switch", "payload_switch"):
        setattr(merged, name, merge_switch(mask, getattr(new, name), getattr(old, name), B, dev, dt))
    if new.payload_mass is not None or old.payload_mass is not None:
        merged.payload_mass = pick(new.payload_mass, old.payload_mass, torch.zeros(B, device=dev, dtype=dt))
        merged.payload_offset = pick(new.payload_offset, old.payload_offset, zero3)
    latency = rows.latency
    if latency is not None or new.latency_steps is not None:
        if latency is None:
            raise ValueError("this QuadSim has no latency buffer: construct it with max_latency_steps ≥ the "
                             "largest latency reset will install")
        lat = torch.zeros(B, device=dev, dtype=torch.long) if new.latency_steps is None else new.latency_steps
        lat = lat.to(dev, torch.long).clamp(0, rows.buf_len - 1)
        latency = merge_envs(mask, lat, latency)
        merged.latency_steps = latency
    loaded = _loaded(rows.params, merged) if refresh else rows.model_loaded
    return dataclasses.replace(rows, disturbances=merged, force=force, torque=torque, latency=latency,
                               model_loaded=loaded)


def _check_mergeable(rows: Rows, new: Disturbances, B: int) -> None:
    """Raise `ValueError` where `new` cannot be merged into `rows` by `with_disturbances`."""
    old = rows.disturbances
    if not isinstance(new, Disturbances):
        raise ValueError(f"disturbances must be a Disturbances, got {type(new).__name__}")
    if new.wind is not None and new.wind is not old.wind:
        raise ValueError("reset cannot install a new wind model for some envs: pass the installed one or None "
                         "(use set_disturbances to replace it for the whole batch)")
    for name in ("force_profile", "torque_profile"):
        if getattr(new, name) is not None and getattr(new, name) is not getattr(old, name):
            raise ValueError(f"reset cannot install a new {name} for some envs: pass the installed one or None "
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
    if new.payload_mass is not None and not rows.terms.com:
        raise ValueError("this QuadSim was built without the COM-offset terms: construct it with "
                         "all_terms=True (or an initial payload) to install payloads on reset")


def merge_switch(mask: Tensor, new: Tensor | None, old: Tensor | None, B: int, dev, dt) -> Tensor | None:
    """Per-env on/off schedule [B,K]: `new` rows where mask, else `old`; None (always on) becomes one switch
    at −inf, and both are padded with +inf (unused) slots to the same width K."""
    if new is None and old is None:
        return None
    always = torch.full((B, 1), -float("inf"), device=dev, dtype=dt)
    a = always if new is None else new.to(dev, dt)
    b = always if old is None else old.to(dev, dt)
    K = max(a.shape[1], b.shape[1])
    a = torch.nn.functional.pad(a, (0, K - a.shape[1]), value=float("inf"))
    b = torch.nn.functional.pad(b, (0, K - b.shape[1]), value=float("inf"))
    return torch.where(mask[:, None], a, b)


# ---------------------------------------------------------------------- row scatters
def with_rows(rows: Rows, ids: Tensor, params: QuadParams | None, disturbances: Disturbances | None
              ) -> tuple[Rows, QuadParams]:
    """`rows` with the vehicles `params` [n] and disturbances `disturbances` (tensors [n, ...]) of the
    envs `ids` [n] scattered in (None: keep them). Returns the new rows and the n envs' vehicles."""
    dev, dt = rows.params.device, rows.params.dtype

    def put(full: Tensor, new: Tensor) -> Tensor:
        return full.index_copy(0, ids, new.to(full.device, full.dtype))

    if params is not None:
        sub = params.to(dev, dt)
        rows = dataclasses.replace(
            rows, params=QuadParams(**{k: put(v, getattr(sub, k)) for k, v in rows.params.as_dict().items()}),
            model_base=VehicleModel(*(put(a, b) for a, b in zip(rows.model_base, vehicle_model(sub)))))
    else:
        sub = rows.params[ids]
    if disturbances is not None:
        return _with_disturbance_rows(rows, ids, sub, disturbances, put), sub
    if params is not None and rows.model_loaded is not None:
        d = rows.disturbances
        loaded = vehicle_model(attach_point_mass(sub, d.payload_mass[ids], d.payload_offset[ids]))
        rows = dataclasses.replace(rows, model_loaded=VehicleModel(*(put(a, b) for a, b in
                                                                     zip(rows.model_loaded, loaded))))
    return rows, sub


def _with_disturbance_rows(rows: Rows, ids: Tensor, sub: QuadParams, new: Disturbances, put) -> Rows:
    """`with_rows`' disturbances: `new` given for the envs `ids` only, spread to whole-batch tensors (+inf
    schedule slots elsewhere), merged by `with_disturbances`; the loaded model of those rows scattered in."""
    B, dev = rows.params.batch_size, rows.params.device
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
    loaded_before = rows.model_loaded
    rows = with_disturbances(rows, mask, full, refresh=False)
    d = rows.disturbances
    if d.payload_mass is None:
        return rows
    if loaded_before is None:
        return dataclasses.replace(rows, model_loaded=_loaded(rows.params, d))
    loaded = vehicle_model(attach_point_mass(sub, d.payload_mass[ids], d.payload_offset[ids]))
    return dataclasses.replace(rows, model_loaded=VehicleModel(*(put(a, b) for a, b in zip(loaded_before, loaded))))


def restart_rows(ep: Episode, ids: Tensor, state: QuadState | None, hover_rotor: Tensor) -> Episode:
    """`ep` with the envs `ids` [n] restarted at `state` [n] (None: hover at `hover_rotor` [n,4] rad/s)."""
    n = ids.numel()
    if state is None:
        state = hover_states(n, hover_rotor)
    else:
        check_shapes(state, n)

    def put(full: Tensor, new: Tensor) -> Tensor:
        return full.index_copy(0, ids, new.to(full.device, full.dtype))

    return Episode(QuadState.unchecked(*(put(a, b) for a, b in zip(ep.state.as_tuple(), state.as_tuple()))),
                   ep.k.index_fill(0, ids, 0), ep.diverged.index_fill(0, ids, False),
                   ep.buf.index_copy(1, ids, hover_rotor[None].expand(ep.buf.shape[0], n, 4)),
                   put(ep.last_command, hover_rotor), ep.wind.index_fill(0, ids, 0.0))


# ---------------------------------------------------------------------- checks
def check_shapes(state: QuadState, B: int) -> None:
    """Shape check of a reset state of B envs (reads no values: no host sync)."""
    for name in ("pos", "vel", "quat", "omega", "rotor"):
        t = getattr(state, name)
        width = 4 if name in ("quat", "rotor") else 3
        if not isinstance(t, Tensor) or tuple(t.shape) != (B, width) or not t.is_floating_point():
            got = tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__
            raise ValueError(f"reset state field {name!r} must be a floating tensor of shape ({B}, {width}), got {got}")


def is_index(env_ids) -> bool:
    """Whether `env_ids` is an integer index tensor (not a bool mask, not None)."""
    return isinstance(env_ids, Tensor) and not env_ids.dtype.is_floating_point and env_ids.dtype != torch.bool


def batch_of(x) -> int:
    """Leading size of a QuadState, QuadParams or Disturbances (the first tensor field of the latter; −1 when
    it has none)."""
    if isinstance(x, (QuadState, QuadParams)):
        return x.batch_size
    for name in ("force", "torque", "payload_mass", "latency_steps", "force_switch", "torque_switch",
                 "payload_switch"):
        v = getattr(x, name, None)
        if isinstance(v, Tensor):
            return v.shape[0]
    return -1


__all__ = ["Episode", "Rows", "batch_of", "check_shapes", "fresh_episode", "hover_states", "install", "is_index",
           "loaded_model", "merge_switch", "reset_state", "restart_masked", "restart_rows", "with_disturbances",
           "with_params", "with_rows"]
