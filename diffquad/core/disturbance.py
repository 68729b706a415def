"""What `QuadSim` applies at run time: the per-env disturbance inputs and their on/off schedules.

Scenario classes (`diffquad.scenarios`) sample these; the simulator only consumes them, so no scenario is
coded twice (docs/architecture.md). Frames: force in world axes at the COM (N), torque in body axes (N m), wind
velocity in world axes (m/s), payload offset in body axes from the body-frame origin (m).

Time-varying inputs: `KnotProfile` is a vector [B,3] linearly interpolated between knots [B,G,3] spaced
`knot_dt` s apart (held at the last knot after the grid ends). As `Disturbances.force_profile` /
`torque_profile` it is added to the constant force / torque (unswitched); `ProfileWind` turns one into a
`WindModel`. Each is differentiable in its knots (the adversarial search of `diffquad.optim.adversary`
moves them).

Several batches in one: `concat_disturbances` puts the disturbances of batches of B_1, B_2, … envs side by
side (env order: the first batch's envs, then the next …) with neutral values where a batch lacks a part
(zero force / torque / payload, switched off; latency 0; zero wind from `ConcatWind`, zero profile from
`ConcatProfile`), so that each batch's envs fly exactly as they would alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from diffquad.core.batch import Batched


def schedule_active(switch_times: Tensor, t: Tensor) -> Tensor:
    """On/off state [B] of schedules that start off and toggle at each of `switch_times` [B,K] (s, +inf =
    unused slot), evaluated at per-env time t [B]."""
    n = (switch_times <= t[:, None]).sum(-1)
    return (n % 2) == 1


class WindModel(Protocol):
    """A batched wind field. `step(dt)` advances it by one control period and returns the wind velocity
    [B,3] (m/s, world) held over that period; `reset(env_ids)` restarts the given envs (None: all);
    `batch_size` is B."""

    batch_size: int

    def reset(self, env_ids: Tensor | None = None) -> None: ...

    def step(self, dt: float) -> Tensor: ...


class KnotProfile:
    """A vector profile v(t) [B,3] linear between `knots` [B,G,3] at t = 0, knot_dt, …, (G−1)·knot_dt s and
    constant at the last knot after that (also for t < 0: the first). Units and frame are the caller's (force
    N world, torque N m body, wind m/s world). If every knot satisfies ‖v‖ ≤ r so does every interpolated
    value (the ball is convex). Differentiable in `knots`."""

    def __init__(self, knots: Tensor, knot_dt: float) -> None:
        if not isinstance(knots, Tensor) or knots.dim() != 3 or knots.shape[-1] != 3 or knots.shape[1] < 1:
            got = tuple(knots.shape) if isinstance(knots, Tensor) else type(knots).__name__
            raise ValueError(f"KnotProfile knots must be a tensor [B, G ≥ 1, 3], got {got}")
        if not (float(knot_dt) > 0 and float(knot_dt) < float("inf")):
            raise ValueError(f"KnotProfile knot_dt must be a finite number > 0 s, got {knot_dt!r}")
        self.knots, self.knot_dt = knots, float(knot_dt)
        self.batch_size = knots.shape[0]

    def __call__(self, t: Tensor) -> Tensor:
        """v at per-env times t [B] (s) → [B,3]."""
        G = self.knots.shape[1]
        u = (t.to(self.knots.dtype) / self.knot_dt).clamp(0.0, float(G - 1))
        i0 = u.floor().long().clamp(max=max(G - 2, 0))
        w = (u - i0.to(u.dtype))[:, None]
        i1 = (i0 + 1).clamp(max=G - 1)
        a = self.knots.gather(1, i0[:, None, None].expand(-1, 1, 3)).squeeze(1)
        b = self.knots.gather(1, i1[:, None, None].expand(-1, 1, 3)).squeeze(1)
        return a + w * (b - a)

    def repeat(self, copies: int) -> "KnotProfile":
        """The profile of `copies` tiled copies of the batch (env j·B + i follows env i)."""
        return KnotProfile(self.knots.repeat(copies, 1, 1), self.knot_dt)


class ProfileWind:
    """`WindModel` whose wind (m/s, world) follows a `KnotProfile` of each env's time since its reset: the
    wind held over the period [t, t + dt) is the profile at t."""

    def __init__(self, profile: KnotProfile) -> None:
        self.profile = profile
        self.batch_size = profile.batch_size
        self._k = torch.zeros(self.batch_size, dtype=torch.long, device=profile.knots.device)
        self._dt = None

    def reset(self, env_ids: Tensor | None = None) -> None:
        if env_ids is None:
            self._k = torch.zeros_like(self._k)
            return
        ids = torch.as_tensor(env_ids, device=self._k.device)
        mask = ids if ids.dtype == torch.bool else torch.zeros_like(self._k, dtype=torch.bool).index_fill(
            0, ids.long().reshape(-1), True)
        self._k = torch.where(mask, torch.zeros_like(self._k), self._k)

    def step(self, dt: float) -> Tensor:
        w = self.profile(self._k.to(self.profile.knots.dtype) * float(dt))
        self._k = self._k + 1
        return w

    def repeat(self, copies: int) -> "ProfileWind":
        return ProfileWind(self.profile.repeat(copies))


class TiledWind:
    """`WindModel` of `copies` tiled copies of a batch of `batch` envs: every copy sees the inner model's gusts
    (env j·batch + i gets the wind of env i)."""

    def __init__(self, inner: WindModel, copies: int, batch: int) -> None:
        self.inner, self.copies, self.batch = inner, copies, batch
        self.batch_size = copies * batch

    def reset(self, env_ids: Tensor | None = None) -> None:
        if env_ids is None:
            self.inner.reset(None)
        else:
            ids = torch.as_tensor(env_ids)
            ids = ids.nonzero().reshape(-1) if ids.dtype == torch.bool else ids.long().reshape(-1)
            self.inner.reset(torch.unique(ids % self.batch))

    def step(self, dt: float) -> Tensor:
        return self.inner.step(dt).repeat(self.copies, 1)


@dataclass
class Disturbances(Batched):
    """Per-env disturbance inputs for a batch of B envs; every part is optional.

    force [B,3] N (world) active per `force_switch` [B,K] (None: always on); torque [B,3] N m (body) per
    `torque_switch`; payload point mass `payload_mass` [B] kg at `payload_offset` [B,3] m (body, from the
    origin), attached per `payload_switch` (None: attached from the start); `wind` a `WindModel`;
    `latency_steps` [B] integer control periods of actuation delay (sensors undelayed);
    `motor_noise_std` rad/s of Gaussian noise added to the rotor speeds every control period;
    `force_profile` / `torque_profile`: a `KnotProfile` (any callable t [B] s → [B,3] with `batch_size` and
    `repeat(k)`) added to the force (N, world) / torque (N m, body) at every instant, never switched; like the
    wind model it is batch-wide (a reset keeps the installed one).
    """

    force: Tensor | None = None
    force_switch: Tensor | None = None
    torque: Tensor | None = None
    torque_switch: Tensor | None = None
    payload_mass: Tensor | None = None
    payload_offset: Tensor | None = None
    payload_switch: Tensor | None = None
    wind: WindModel | None = None
    latency_steps: Tensor | None = None
    motor_noise_std: float = 0.0
    motor_noise_clip: bool = False  # clip the noisy rotor speeds to [omega_min, omega_max]
    force_profile: KnotProfile | None = None
    torque_profile: KnotProfile | None = None

    def _map_other(self, name: str, value, fn_name: str, *args):
        if name == "wind" and value is not None and fn_name == "repeat":
            return TiledWind(value, args[0], value.batch_size)
        if name in ("force_profile", "torque_profile") and value is not None and fn_name == "repeat":
            return value.repeat(args[0])
        return value

    def validate(self, batch: int) -> "Disturbances":
        """Check shapes and values at the API boundary; raise `ValueError` naming the field."""
        shapes = {
            "force": (batch, 3), "torque": (batch, 3), "payload_mass": (batch,), "payload_offset": (batch, 3),
            "latency_steps": (batch,),
        }
        for name, shape in shapes.items():
            v = getattr(self, name)
            if v is None:
                continue
            if not isinstance(v, Tensor) or tuple(v.shape) != shape:
                got = tuple(v.shape) if isinstance(v, Tensor) else type(v).__name__
                raise ValueError(f"Disturbances.{name} must be a tensor of shape {shape}, got {got}")
            if v.is_floating_point() and not bool(torch.isfinite(v).all()):
                raise ValueError(f"Disturbances.{name} has non-finite values")
        for name in ("force_switch", "torque_switch", "payload_switch"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, Tensor) or v.dim() != 2 or v.shape[0] != batch):
                raise ValueError(f"Disturbances.{name} must be a tensor of shape ({batch}, K)")
        for name in ("force_profile", "torque_profile"):
            v = getattr(self, name)
            if v is not None and (not callable(v) or getattr(v, "batch_size", None) != batch):
                raise ValueError(f"Disturbances.{name} must be a profile (t [B] → [B,3]) of batch {batch}")
        if (self.payload_mass is None) != (self.payload_offset is None):
            raise ValueError("Disturbances.payload_mass and payload_offset must be given together")
        if self.payload_mass is not None and not bool((self.payload_mass >= 0).all()):
            raise ValueError("Disturbances.payload_mass must be ≥ 0")
        if self.latency_steps is not None:
            if self.latency_steps.is_floating_point() or not bool((self.latency_steps >= 0).all()):
                raise ValueError("Disturbances.latency_steps must be non-negative integers")
        if not (self.motor_noise_std >= 0 and self.motor_noise_std < float("inf")):
            raise ValueError(f"Disturbances.motor_noise_std must be finite and ≥ 0, got {self.motor_noise_std}")
        return self


# ---------------------------------------------------------------------- several batches in one
def _check_parts(kind: str, parts: Sequence, sizes: Sequence[int]) -> list[int]:
    """`sizes` as ints; `ValueError` unless there is one per part and every part that is there (not None) has
    that batch."""
    if not parts or len(parts) != len(sizes):
        raise ValueError(f"{kind} needs one size per part, got {len(parts)} parts and {len(sizes)} sizes")
    for j, (p, n) in enumerate(zip(parts, sizes)):
        if p is not None and getattr(p, "batch_size", n) != n:
            raise ValueError(f"{kind} part {j} has batch {p.batch_size}, expected {n}")
    return [int(n) for n in sizes]


def _part_masks(env_ids, sizes: Sequence[int], device) -> list[Tensor]:
    """Per part, the bool mask [B_j] of its envs among `env_ids` (index tensor or bool mask of the whole)."""
    total = sum(sizes)
    ids = torch.as_tensor(env_ids, device=device)
    if ids.dtype != torch.bool:
        ids = torch.zeros(total, dtype=torch.bool, device=device).index_fill(0, ids.long().reshape(-1), True)
    return list(torch.split(ids, list(sizes)))


class ConcatWind:
    """`WindModel` of batches side by side: part j (a `WindModel` of `sizes[j]` envs, or None: no wind, zero
    m/s) drives envs sum(sizes[:j]) … ; each part steps its own model (its own gusts and generator), exactly
    as it would alone."""

    def __init__(self, parts: Sequence[WindModel | None], sizes: Sequence[int], *, device=None,
                 dtype: torch.dtype = torch.float32) -> None:
        self.parts, self.sizes = list(parts), _check_parts("ConcatWind", parts, sizes)
        self.batch_size = sum(self.sizes)
        self.device, self.dtype = torch.device(device or "cpu"), dtype
        self._zeros = {j: torch.zeros(n, 3, device=self.device, dtype=dtype)
                       for j, (w, n) in enumerate(zip(self.parts, self.sizes)) if w is None}

    def reset(self, env_ids: Tensor | None = None) -> None:
        if env_ids is None:
            for w in self.parts:
                if w is not None:
                    w.reset(None)
            return
        for w, m in zip(self.parts, _part_masks(env_ids, self.sizes, self.device)):
            if w is not None and bool(m.any()):
                w.reset(m)

    def step(self, dt: float) -> Tensor:
        return torch.cat([self._zeros[j] if w is None else w.step(dt).to(self.device, self.dtype)
                          for j, w in enumerate(self.parts)], 0)


class ConcatProfile:
    """A profile (t [B] s → [B,3]) of batches side by side: part j (a profile of `sizes[j]` envs, or None:
    zero) evaluated on its own envs' times."""

    def __init__(self, parts: Sequence, sizes: Sequence[int], *, device=None,
                 dtype: torch.dtype = torch.float32) -> None:
        self.parts, self.sizes = list(parts), _check_parts("ConcatProfile", parts, sizes)
        self.batch_size = sum(self.sizes)
        self.device, self.dtype = device, dtype

    def __call__(self, t: Tensor) -> Tensor:
        out = [torch.zeros(tt.shape[0], 3, device=tt.device, dtype=self.dtype) if p is None else p(tt)
               for p, tt in zip(self.parts, torch.split(t, self.sizes))]
        return torch.cat([x.to(self.dtype) for x in out], 0)

    def repeat(self, copies: int) -> ConcatProfile:
        return ConcatProfile(self.parts * copies, self.sizes * copies, device=self.device,
                             dtype=self.dtype)


def _cat_vectors(parts: Sequence[Disturbances], sizes, name: str, width: int | None, like: Tensor):
    """Field `name` of every part concatenated, zeros ([B_j] or [B_j, width]) where a part lacks it."""
    out = []
    for d, n in zip(parts, sizes):
        v = getattr(d, name)
        out.append(v.to(like.device, like.dtype) if v is not None else
                   torch.zeros((n,) if width is None else (n, width), device=like.device, dtype=like.dtype))
    return torch.cat(out, 0)


def _cat_switches(parts: Sequence[Disturbances], sizes, name: str, value: str, like: Tensor) -> Tensor:
    """Schedules `name` side by side, padded with +inf (unused slots) to the widest: where a part has the
    value but no schedule, always on (one switch at 0 s); where it lacks the value, never on."""
    cols = []
    for d, n in zip(parts, sizes):
        sw = getattr(d, name)
        if sw is None:
            sw = torch.full((n, 1), 0.0 if getattr(d, value) is not None else math.inf, device=like.device,
                            dtype=like.dtype)
        cols.append(sw.to(like.device, like.dtype))
    K = max(c.shape[1] for c in cols)
    return torch.cat([torch.cat((c, torch.full((c.shape[0], K - c.shape[1]), math.inf, device=like.device,
                                               dtype=like.dtype)), 1) for c in cols], 0)


def concat_disturbances(parts: Sequence[Disturbances], sizes: Sequence[int]) -> Disturbances:
    """The disturbances of batches of `sizes[j]` envs side by side in one batch (module docstring): each part
    present in one batch is neutral in the others. The batch-wide motor noise (std, clip) must be the same in
    every part. Part j's own batch must be `sizes[j]` (`validate`d); `ValueError` otherwise."""
    parts = list(parts)
    sizes = _check_parts("concat_disturbances", [None] * len(parts), sizes)
    for j, (d, n) in enumerate(zip(parts, sizes)):
        d.validate(n)
        if (d.motor_noise_std, d.motor_noise_clip) != (parts[0].motor_noise_std, parts[0].motor_noise_clip):
            raise ValueError(f"concat_disturbances: part {j} has motor noise (std {d.motor_noise_std}, clip "
                             f"{d.motor_noise_clip}), part 0 (std {parts[0].motor_noise_std}, clip "
                             f"{parts[0].motor_noise_clip}); the motor noise is batch-wide and must agree")
    dev, dtype = _device_dtype(parts)
    like = torch.empty(0, device=dev, dtype=dtype)
    has = lambda name: any(getattr(d, name) is not None for d in parts)
    out = Disturbances(motor_noise_std=parts[0].motor_noise_std, motor_noise_clip=parts[0].motor_noise_clip)
    for value, switch in (("force", "force_switch"), ("torque", "torque_switch")):
        if has(value):
            setattr(out, value, _cat_vectors(parts, sizes, value, 3, like))
        if has(switch):
            setattr(out, switch, _cat_switches(parts, sizes, switch, value, like))
    if has("payload_mass"):
        out.payload_mass = _cat_vectors(parts, sizes, "payload_mass", None, like)
        out.payload_offset = _cat_vectors(parts, sizes, "payload_offset", 3, like)
        if has("payload_switch") or any(d.payload_mass is None for d in parts):
            out.payload_switch = _cat_switches(parts, sizes, "payload_switch", "payload_mass", like)
    if has("latency_steps"):
        out.latency_steps = torch.cat([torch.zeros(n, dtype=torch.long, device=dev) if d.latency_steps is None
                                       else d.latency_steps.to(dev) for d, n in zip(parts, sizes)], 0)
    if has("wind"):
        out.wind = ConcatWind([d.wind for d in parts], sizes, device=dev, dtype=dtype)
    for name in ("force_profile", "torque_profile"):
        if has(name):
            profiles = [getattr(d, name) for d in parts]
            setattr(out, name, ConcatProfile(profiles, sizes, device=dev, dtype=dtype))
    return out.validate(sum(sizes))


def _device_dtype(parts: Sequence[Disturbances]) -> tuple[torch.device, torch.dtype]:
    """Device and float dtype of the parts: those of their first floating tensor, else of the first wind
    model that names them (else the latency's device, float32)."""
    for d in parts:
        for name in ("force", "torque", "payload_mass", "payload_offset"):
            v = getattr(d, name)
            if v is not None:
                return v.device, v.dtype
    for d in parts:
        if d.wind is not None and isinstance(getattr(d.wind, "dtype", None), torch.dtype):
            return torch.device(getattr(d.wind, "device", "cpu")), d.wind.dtype
    lat = next((d.latency_steps for d in parts if d.latency_steps is not None), None)
    return (lat.device if lat is not None else torch.device("cpu")), torch.float32
