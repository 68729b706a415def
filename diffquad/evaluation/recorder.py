"""The per-period work of `fly(..., compile="aoti")` outside its graph, done in bulk: the reference trajectory
evaluated for many control instants in one call, and the recording kept in the layout the graph returns.

`RefGrid` evaluates the trajectory at the times the simulator's clock will show (period j of the flight:
(k + j)·dt with k the per-env period counter at the start, computed as `QuadSim.t` computes it, so the times
are the same floats) for `chunk` instants at a time, through the trajectory's `at_grid(t)` (t [M,B] → a
`FlatRef` [M,B,…]) where it has one and one call per instant otherwise. Each field of a chunk is stored with
the batch fastest (`period_graph.batch_major` per instant), the layout the component-wise graph reads, so
the `Runner` passes it on without a copy.

`BatchMajorSeries` keeps each sample of a series as the graph returns it (a [B, *inner] view of batch-major
storage: no copy per period) and stacks them once at the end into one contiguous [T, B, *inner] tensor, the
layout of the eager loop's recording: the metrics then run the eager loop's reductions on it (a norm along a
strided last dimension is ≈ 7× slower on the CPU, and its float32 sums round differently).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from diffquad.core.rotation import yaw_from_quat

#: control instants the reference is evaluated for in one call (fewer where a chunk would exceed
#: `CHUNK_VALUES` env-instants: each of its [M,B,3] intermediates then stays within ≈ 1.5 MB, in cache; with
#: 1 << 20, 50 instants of 16384 envs, every elementwise op of a random-primitive chunk swept 10 MB of memory
#: and the chunk cost 2–3× as much per instant)
CHUNK = 50
CHUNK_VALUES = 1 << 17


def evaluate_grid(trajectory, t: Tensor):
    """The trajectory at the times t [M,B] → its FlatRef with a leading [M] (through `at_grid` where the
    trajectory has one, else one call per row, stacked)."""
    at_grid = getattr(trajectory, "at_grid", None)
    if at_grid is not None:
        return at_grid(t)
    refs = [trajectory(t[i]) for i in range(t.shape[0])]
    first = refs[0]
    return dataclasses.replace(first, **{
        f.name: torch.stack([getattr(r, f.name) for r in refs], 0)
        for f in dataclasses.fields(first) if isinstance(getattr(first, f.name), Tensor)})


def _batch_fastest(x: Tensor) -> Tensor:
    """x [M,B,*inner] stored as [M,*inner,B] (contiguous), returned as the [M,B,*inner] view."""
    if x.dim() <= 2:
        return x.contiguous()
    return x.movedim(1, -1).contiguous().movedim(-1, 1)


class RefGrid:
    """The reference at control instants 0 … n of a flight starting now (module docstring). `at(j)` is
    the FlatRef [B] of instant j (instants are asked for in increasing order); `series(name)` the field's
    samples 0 … n stacked ([n+1, B, …], contiguous) once every instant was asked for."""

    def __init__(self, trajectory, sim, n: int, batch_major: bool, keep: tuple[str, ...] = (),
                 chunk: int | None = None) -> None:
        self.traj, self.k0, self.dt, self.dtype = trajectory, sim.k, sim.dt, sim.dtype
        self.n, self.batch_major = n, batch_major
        self.chunk = chunk if chunk is not None else max(1, min(CHUNK, CHUNK_VALUES // sim.batch_size))
        self.start, self.cur = None, None
        self.kept: dict[str, list[Tensor]] = {name: [] for name in keep}

    def _load(self, j: int) -> None:
        m = min(self.chunk, self.n + 1 - j)
        steps = torch.arange(j, j + m, device=self.k0.device, dtype=self.k0.dtype)
        t = (self.k0.unsqueeze(0) + steps.unsqueeze(1)).to(self.dtype) * self.dt  # as QuadSim.t
        ref = evaluate_grid(self.traj, t)
        self.cur = ref.map(_batch_fastest) if self.batch_major else ref.map(Tensor.contiguous)
        self.start = j
        for name, parts in self.kept.items():
            parts.append(getattr(self.cur, name))

    def at(self, j: int):
        if self.start is None or not self.start <= j < self.start + self.cur.pos.shape[0]:
            self._load(j)
        i = j - self.start
        return self.cur.map(lambda x: x[i])

    def series(self, name: str) -> Tensor:
        return torch.cat(self.kept[name], 0).contiguous()


class BatchMajorSeries:
    """The state, command and wind series of a `Recording` (or only their latest sample: `record` False),
    kept as the graph returns them and stacked contiguous at the end; `yaw` computed once from the whole
    quaternion series."""

    STATE = ("pos", "vel", "quat", "omega", "rotor")

    def __init__(self, record: bool) -> None:
        self.record = record
        self.series: dict[str, list[Tensor]] = {k: [] for k in (*self.STATE, "command", "wind")}

    def keep(self, key: str, value: Tensor) -> None:
        if self.record or not self.series[key]:
            self.series[key].append(value)
        else:
            self.series[key][-1] = value

    def sample(self, sim) -> None:
        s = sim.state
        for k, v in zip(self.STATE, (s.pos, s.vel, s.quat, s.omega, s.rotor)):
            self.keep(k, v)

    def stacked(self) -> dict[str, Tensor]:
        # stacking the strided samples writes the contiguous [T, B, *inner] in one pass (faster than stacking
        # their components and transposing)
        out = {k: torch.stack(v, 0).contiguous() for k, v in self.series.items()}
        out["yaw"] = yaw_from_quat(out["quat"])
        return out
