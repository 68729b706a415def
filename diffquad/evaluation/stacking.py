"""Flying several controllers on the same trials: one fresh simulator each, or all stacked in one batch.

Stacked (the default): controller k drives envs k·B … (k+1)·B − 1 of a simulator whose batch is the trials
tiled K times; identical, to rounding, to one simulator per controller, and about twice as fast on a CPU.
With motor noise each controller's block gets the same noise sequence, the one an unstacked flight draws.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence

import torch
from torch import Tensor

from diffquad.control.allocation import Allocator
from diffquad.control.controller import ROTOR_SPEEDS, Command, Controller, Observation
from diffquad.core.batch import repeat_envs
from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.core.sim import QuadSim
from diffquad.core.state import QuadState
from diffquad.evaluation.closed_loop import Recording, fly
from diffquad.evaluation.config import InputError, derive_seed
from diffquad.evaluation.recorder import evaluate_grid
from diffquad.trajectories import FlatRef, Trajectory

#: a controller factory (zero arguments → fresh `Controller`) or a `Controller` instance
ControllerSpec = Callable[[], Controller] | Controller


def resolve_controller(spec: ControllerSpec, name: str, dt: float) -> Controller:
    """A fresh controller from a factory, or the instance itself; its period must be `dt`."""
    ctrl = spec() if isinstance(spec, type) or not isinstance(spec, Controller) else spec
    if not isinstance(ctrl, Controller):
        raise TypeError(f"controller {name!r}: expected a Controller or a factory returning one, got "
                        f"{type(ctrl).__name__}")
    if abs(float(ctrl.dt) - dt) > 1e-12:
        raise InputError(f"controller {name!r} runs at dt = {ctrl.dt} s but the simulation at dt = {dt} s")
    return ctrl


def check_controllers(controllers: Mapping[str, ControllerSpec]) -> dict[str, ControllerSpec]:
    """The controllers argument of the experiments as a dict (non-empty)."""
    if not isinstance(controllers, Mapping) or not controllers:
        raise InputError("controllers must be a non-empty dict name → factory (or Controller)")
    return dict(controllers)


class StackedController:
    """K controllers side by side: controller k drives envs k·B … (k+1)·B − 1. Each allocates with its own
    slice of the reference model, so the stack outputs rotor speeds."""

    name = "stack"
    output_level = ROTOR_SPEEDS

    def __init__(self, controllers: Sequence[Controller], batch: int) -> None:
        self.controllers = list(controllers)
        self.batch = batch
        self.dt = float(self.controllers[0].dt)
        self.slices = [slice(k * batch, (k + 1) * batch) for k in range(len(self.controllers))]
        self.allocators: list[Allocator] = []

    def reset(self, reference_params: QuadParams, env_ids: Tensor | None = None) -> None:
        if env_ids is not None:
            raise NotImplementedError("the stacked controller only resets all envs")
        self.allocators = []
        for c, sl in zip(self.controllers, self.slices):
            ref = reference_params[sl]
            c.reset(ref)
            self.allocators.append(Allocator(ref))

    def set_trajectory(self, trajectory) -> None:
        for c in self.controllers:
            if hasattr(c, "set_trajectory"):
                c.set_trajectory(trajectory)

    def trial_stats(self) -> dict[str, Tensor]:
        """Per-env counters of the controllers that have them (NaN in the other controllers' envs)."""
        per = [c.trial_stats() if hasattr(c, "trial_stats") else {} for c in self.controllers]
        keys = sorted({k for d in per for k in d})
        out = {}
        for k in keys:
            parts = []
            for d in per:
                v = d.get(k)
                parts.append(torch.full((self.batch,), float("nan")) if v is None else v.detach().cpu().double())
            out[k] = torch.cat(parts, 0)
        return out

    def __call__(self, obs: Observation, ref: FlatRef) -> Command:
        out = []
        for c, sl, alloc in zip(self.controllers, self.slices, self.allocators):
            o = Observation(state=obs.state[sl], specific_force=obs.specific_force[sl],
                            rotor_speeds=obs.rotor_speeds[sl], t=obs.t[sl])
            out.append(alloc.rotor_speeds(c(o, ref[sl]), c.output_level))
        return Command(rotor_speeds=torch.cat(out, 0))


class TiledTrajectory:
    """A trajectory evaluated for K tiled copies of its batch (per-env time of the whole tiled batch); ticks an
    optional progress bar once per call (`fly` calls it once per control step)."""

    def __init__(self, traj, copies: int, bar=None) -> None:
        self.traj, self.copies, self.bar = traj, copies, bar
        self.batch = traj.batch_size * copies

    def __call__(self, t) -> FlatRef:
        if self.bar is not None:
            self.bar.update(1)
        if self.copies == 1:
            return self.traj(t)
        B = self.traj.batch_size
        t = torch.as_tensor(t)
        ref = self.traj(t if t.dim() == 0 else t[:B])  # every copy runs on the same clock
        return ref.repeat(self.copies)

    def at_grid(self, t: Tensor) -> FlatRef:
        """At the times t [M, copies·B] (`Trajectory.at_grid`); ticks the bar once per instant. A tiled field
        [M, copies·B, *inner] is stored with the batch fastest (the layout `recorder.RefGrid` keeps: no
        second copy there)."""
        if self.bar is not None:
            self.bar.update(t.shape[0])
        B = self.traj.batch_size
        ref = evaluate_grid(self.traj, t[:, :B])
        return ref if self.copies == 1 else ref.map(self._tiled)

    def _tiled(self, x: Tensor) -> Tensor:
        if x.dim() <= 2:
            return x.repeat(1, self.copies)
        return x.movedim(1, -1).repeat(*([1] * (x.dim() - 1)), self.copies).movedim(-1, 1)


class ConcatTrajectory:
    """Several trajectories side by side in one batch (env order: first trajectory's envs, then the next …)."""

    def __init__(self, parts: Sequence[Trajectory]) -> None:
        self.parts = list(parts)
        self.sizes = [p.batch_size for p in self.parts]
        self.batch_size = sum(self.sizes)
        self.duration = max(p.duration for p in self.parts)

    def __call__(self, t) -> FlatRef:
        t = torch.as_tensor(t)
        if t.dim() == 0:
            refs = [p(t) for p in self.parts]
        else:
            refs = [p(tt) for p, tt in zip(self.parts, torch.split(t, self.sizes))]
        return FlatRef.cat(refs)

    def at_grid(self, t: Tensor) -> FlatRef:
        """At the times t [M,B] (`Trajectory.at_grid`)."""
        refs = [evaluate_grid(p, tt) for p, tt in zip(self.parts, torch.split(t, self.sizes, 1))]
        first = refs[0]
        return dataclasses.replace(first, **{
            f.name: torch.cat([getattr(r, f.name) for r in refs], 1)
            for f in dataclasses.fields(first) if isinstance(getattr(first, f.name), Tensor)})


#: a block of a joint flight's motor noise: (rows, tiles, run seed), `tiles` copies of `rows` envs that see the
#: noise of their own run's flight (its generator on `derive_seed(run seed, "sim")`)
NoiseRun = tuple[int, int, int]


def _sim_generator(device: torch.device, seed: int) -> torch.Generator:
    g = torch.Generator(device=device)
    g.manual_seed(derive_seed(seed, "sim"))
    return g


def make_sim(true_params: QuadParams, dt: float, d: Disturbances, seed: int, init: QuadState | None,
             sim_class: type[QuadSim] = QuadSim, noise_runs: Sequence[NoiseRun] | None = None,
             **options) -> QuadSim:
    """A fresh simulator of trials (vehicles `true_params` [B], disturbances `d`), its motor-noise generator
    on the run's "sim" seed stream (`derive_seed(seed, "sim")`), reset to `init` (None: hover at the origin).
    `noise_runs`: the motor noise in blocks instead (`QuadSim(noise_blocks=...)`), each from a fresh generator
    on its own run seed's stream. `sim_class` (a `QuadSim` subclass) and `options` (its further constructor
    arguments) choose the kind."""
    dev = true_params.device
    if noise_runs is None:
        sim = sim_class(true_params, dt, disturbances=d, generator=_sim_generator(dev, seed), **options)
    else:
        blocks = [(rows, tiles, _sim_generator(dev, s)) for rows, tiles, s in noise_runs]
        sim = sim_class(true_params, dt, disturbances=d, noise_blocks=blocks, **options)
    sim.reset(state=init)
    return sim


def recording_to_cpu(rec: Recording) -> Recording:
    """A detached CPU copy of a recording."""
    return Recording(**{k: ({n: x.detach().cpu() for n, x in v.items()} if k == "stats" else v.detach().cpu())
                        for k, v in vars(rec).items()})


def fly_controllers(
    controllers: Mapping[str, ControllerSpec],
    *,
    true_params: QuadParams,
    reference_params: QuadParams,
    disturbances: Callable[[], Disturbances],
    trajectory: Trajectory,
    dt: float,
    duration: float,
    seed: int = 0,
    init_state: QuadState | None = None,
    stack: bool = True,
    progress=None,
    compile: bool | str = False,
    noise_tiles: int = 1,
    noise_runs: Sequence[NoiseRun] | None = None,
) -> dict[str, Recording]:
    """Fly every controller on the same batch (fresh simulator and controller each, or all stacked in one
    simulator) and return its `Recording` (on the device). `disturbances()` builds a fresh `Disturbances`.
    `progress`: an optional tqdm-like bar, ticked once per control step of each flight. `compile`: the
    compiled closed loop (True: `QuadSim(compile=True)` and `fly(..., compile=True)`; "aoti": `fly(...,
    compile="aoti")`); default the eager one. `noise_tiles`: the batch is that many blocks of equal size that
    each see the motor noise of one block's own flight (trials of several runs side by side,
    `diffquad.evaluation.concat`); `noise_runs`: the batch as blocks of runs with their own noise instead
    (`make_sim`; then `noise_tiles` must be 1)."""
    if noise_runs is not None and noise_tiles != 1:
        raise InputError("give noise_tiles or noise_runs, not both")
    names = list(controllers)
    ctrls = {n: resolve_controller(controllers[n], n, dt) for n in names}
    if len({id(c) for c in ctrls.values()}) < len(ctrls):
        raise InputError("the same controller instance appears under several names; pass factories instead")
    B = true_params.batch_size
    d0 = disturbances()
    if stack and len(names) > 1:
        K = len(names)
        # noise_tiles: every controller sees the motor noise of an unstacked flight
        sim = make_sim(true_params.repeat(K), dt, d0.repeat(K), seed,
                       None if init_state is None else init_state.map(lambda t: repeat_envs(t, K)),
                       noise_tiles=K * noise_tiles, noise_runs=noise_runs,
                       **({"compile": True} if compile is True else {}))
        stacked = StackedController([ctrls[n] for n in names], B)
        try:
            rec = fly(sim, stacked, TiledTrajectory(trajectory, K, progress), reference_params.repeat(K), duration,
                      compile=compile)
        finally:
            close_controllers(ctrls.values())
        return {n: rec[slice(k * B, (k + 1) * B)] for k, n in enumerate(names)}
    out = {}
    try:
        for i, n in enumerate(names):
            d = d0 if i == 0 else disturbances()
            sim = make_sim(true_params, dt, d, seed, init_state, noise_tiles=noise_tiles, noise_runs=noise_runs,
                           **({"compile": True} if compile is True else {}))
            out[n] = fly(sim, ctrls[n], TiledTrajectory(trajectory, 1, progress), reference_params, duration,
                         compile=compile)
    finally:
        close_controllers(ctrls.values())
    return out


def close_controllers(controllers) -> None:
    """Release controller resources (e.g. MPC worker processes) once their flights are done."""
    for c in controllers:
        if hasattr(c, "close"):
            c.close()


def steps_per_flight(duration: float, dt: float) -> int:
    """Calls of the trajectory per `fly` (one per control step plus the final sample): for progress bars."""
    return round(duration / dt) + 1


__all__ = [
    "ConcatTrajectory",
    "ControllerSpec",
    "NoiseRun",
    "StackedController",
    "TiledTrajectory",
    "check_controllers",
    "close_controllers",
    "fly_controllers",
    "make_sim",
    "recording_to_cpu",
    "resolve_controller",
    "steps_per_flight",
]
