"""Closed-loop flight: simulator + controller + reference trajectory, recorded for metrics and plots.

One function, `fly`, used by the evaluation harness, tests and gain tuning. The loop is batched over envs and
free of host syncs; the controller sees the undelayed sensors, its command goes through the reference-model
allocation and the simulator's latency buffer.
"""

from __future__ import annotations

import types
import warnings
from dataclasses import dataclass, field

import torch
from torch import Tensor

from diffquad.control.allocation import Allocator
from diffquad.control.controller import Controller
from diffquad.control.sensors import SensorNoise, draw_noise, observe, observe_with
from diffquad.core.checks import first_line
from diffquad.core.params import QuadParams
from diffquad.core.rotation import yaw_from_quat
from diffquad.core.sim import QuadSim
from diffquad.core.state import QuadState
from diffquad.evaluation import artifact, period_autograd, period_graph, recorder, slots


@dataclass
class Recording:
    """Time series of a batched flight, sampled at every control instant k = 0..T (T+1 samples; the state
    before the first command first). pos/vel/pos_des [T+1,B,3] m, m/s world; yaw/yaw_des [T+1,B] rad;
    quat [T+1,B,4]; omega [T+1,B,3] rad/s body; rotor [T+1,B,4] rad/s; command [T,B,4] rad/s (as sent,
    before latency); wind [T,B,3] m/s; diverged [B] (state went non-finite); t [T+1] s; stats: the
    controller's per-env counters [B] (`controller.trial_stats()`, e.g. MPC solves and failures), empty if it
    has none."""

    t: Tensor
    pos: Tensor
    vel: Tensor
    quat: Tensor
    omega: Tensor
    rotor: Tensor
    pos_des: Tensor
    yaw: Tensor
    yaw_des: Tensor
    command: Tensor
    wind: Tensor
    diverged: Tensor
    stats: dict[str, Tensor] = field(default_factory=dict)

    def __getitem__(self, env_ids) -> "Recording":
        """Subset of envs."""
        out = {}
        for k, v in vars(self).items():
            if k == "stats":
                out[k] = {name: x[env_ids] for name, x in v.items()}
            else:
                out[k] = v if k == "t" else (v[env_ids] if k == "diverged" else v[:, env_ids])
        return Recording(**out)


def fly(
    sim: QuadSim,
    controller: Controller,
    trajectory,
    reference: QuadParams,
    duration: float,
    record: bool = True,
    sensor_noise: SensorNoise | None = None,
    sensor_generator: torch.Generator | None = None,
    compile: bool | str = False,
) -> Recording:
    """Fly `duration` seconds from the simulator's current state (call `sim.reset(...)` first).

    The controller is reset with the `reference` model; `trajectory(t)` gives the flat outputs at each env's
    time. Returns a `Recording` (if `record` is False only the final sample is kept in each series).
    A controller with `set_trajectory(traj)` (e.g. MPC, which needs the reference over its horizon) is given
    the trajectory (unwrapped from a harness wrapper's `.traj`) after its reset. The controller observes the
    simulator through `diffquad.control.sensors.observe` (with `sensor_noise` drawn from `sensor_generator`;
    None: ideal sensors).

    compile: run each period's sensors, controller and allocation (after the first period, eager) as one
    `torch.compile` graph (`compiled_control`; True: inductor, or the name of a `torch.compile` backend; noise
    draws and recording eager; the reference for many instants per call, `recorder.RefGrid`: the eager
    values). The simulator's own period is compiled when it was built with `QuadSim(compile=True)`. "aoti":
    every period after the first (sensors, controller, allocation and the simulator's step, its substeps and
    latency buffer included) as one AOTInductor graph, built on first use and loaded from the on-disk cache
    by later processes, the first period too where an earlier flight found that the graph serves it
    (`diffquad.evaluation.artifact`; the simulator's own `compile` is then not used; no autograd: no tensor
    of the flight may require grad); where the period cannot be captured it warns once and flies eagerly.
    "graph": every later period as one inductor graph of the exported period, with autograd
    (`diffquad.evaluation.period_autograd`: one fused forward and one fused backward per period; gradients
    flow to every tensor that requires grad; compiled once per process and key). False: the eager loop.
    """
    if compile in ("aoti", "graph"):
        return _fly_periods(sim, controller, trajectory, reference, duration, record, sensor_noise,
                            sensor_generator, compile)
    _prepare(controller, reference, trajectory)
    alloc = Allocator(reference)
    n = int(round(duration / sim.dt))
    rec = _Series(record)
    control = _compiled_loop(sim, controller, compile) if compile else None
    # compiled, the reference comes in chunks of instants (`recorder.RefGrid`, same floats); eager, per period
    refs = recorder.RefGrid(trajectory, sim, n, batch_major=False) if control is not None else None
    for k in range(n):
        ref = trajectory(sim.t) if refs is None else refs.at(k)
        rec.sample(sim, ref)
        # compiled, the first period still flies eagerly: what a controller or cache sets up lazily on its
        # first call, and the tensor layouts a step leaves, are then in place, so that one graph (its guards
        # check them) serves every later period
        if control is None or k == 0:
            obs = observe(sim, sensor_noise, sensor_generator)
            cmd = alloc.rotor_speeds(controller(obs, ref), controller.output_level)
        else:
            draws = draw_noise(sensor_noise, sim.batch_size, sim.device, sim.dtype, sensor_generator)
            cmd = control(sim, controller, alloc, ref, sensor_noise, draws)
        sim.step(cmd)
        rec.keep("command", cmd)
        rec.keep("wind", sim.wind)
    rec.sample(sim, trajectory(sim.t) if refs is None else refs.at(n))
    return rec.recording(sim, controller)


def _prepare(controller: Controller, reference: QuadParams, trajectory) -> None:
    """Reset the controller with the reference model; give it the trajectory where it wants one (MPC)."""
    controller.reset(reference)
    if hasattr(controller, "set_trajectory"):
        controller.set_trajectory(getattr(trajectory, "traj", trajectory))


def _fly_periods(sim: QuadSim, controller: Controller, trajectory, reference: QuadParams, duration: float,
                 record: bool, sensor_noise: SensorNoise | None, sensor_generator, how: str) -> Recording:
    """`fly` with compile="aoti" or "graph": the first period eager (recording its random draws), the others
    through the cached artifact's or the compiled period's `Runner` (or eagerly where there is none); "aoti"
    flies the first period through the artifact too where an earlier flight of the same objects found that it
    serves it (`artifact.first_period`). The reference is evaluated for many periods per call and the
    recording kept in the graph's layout (`diffquad.evaluation.recorder`)."""
    _prepare(controller, reference, trajectory)
    alloc = Allocator(reference)
    n = int(round(duration / sim.dt))
    module = artifact if how == "aoti" else period_autograd
    refs = recorder.RefGrid(trajectory, sim, n, module.scalarizes(sim.batch_size),
                            keep=("pos", "yaw") if record else ())
    rec = recorder.BatchMajorSeries(record)
    roots = period_graph.roots_of(sim, controller, alloc, None, sensor_noise, sensor_generator)
    specs: list = []
    runner = first = None
    with sim.traced_steps():
        for k in range(n):
            ref = refs.at(k)
            rec.sample(sim)
            roots["ref"] = ref
            if k == 0 and how == "aoti":
                runner, first = artifact.first_period(roots, _kind(controller))
            elif k == 1 and runner is None:
                runner = module.period_runner(roots, specs, _kind(controller))
                artifact.remember_first(first, roots, runner)
            cmd = None
            if runner is not None:
                cmd = runner.period(ref) if k > 1 or how == "aoti" else _first_call(runner, ref, controller)
                runner = runner if cmd is not None else None
            if cmd is None and k == 0:
                with period_graph.record_draws(period_graph.generator_paths(roots, slots.walk(roots)), specs):
                    cmd = period_graph.one_period(roots)
            elif cmd is None:
                cmd = period_graph.one_period(roots)
            rec.keep("command", cmd)
            rec.keep("wind", sim.wind)
    last = refs.at(n)
    rec.sample(sim)
    series = rec.stacked()
    if record:
        series["pos_des"], series["yaw_des"] = refs.series("pos"), refs.series("yaw")
    else:
        series["pos_des"], series["yaw_des"] = last.pos.unsqueeze(0), last.yaw.unsqueeze(0)
    return _recording(series, sim, controller)


def _first_call(runner, ref, controller) -> Tensor | None:
    """The first period through a `torch.compile`d runner (where it compiles), or None where compiling
    fails (warned once per controller kind: the flight goes on eagerly)."""
    try:
        return runner.period(ref)
    except Exception as e:  # noqa: BLE001 - a compile failure; a genuine error reappears in eager
        warnings.warn(f"torch.compile of the period of {_kind(controller)} failed ({first_line(e)}); "
                      "flying it eagerly", RuntimeWarning, stacklevel=4)
        period_autograd._failed.add(_kind(controller))
        return None


class _Series:
    """The series of a `Recording`, appended once per control instant (or only the latest: `record` False)."""

    def __init__(self, record: bool) -> None:
        self.record = record
        self.series: dict[str, list[Tensor]] = {k: [] for k in ("pos", "vel", "quat", "omega", "rotor", "pos_des",
                                                                 "yaw", "yaw_des", "command", "wind")}

    def keep(self, key: str, value: Tensor) -> None:
        _keep(self.series, key, value, self.record)

    def sample(self, sim: QuadSim, ref) -> None:
        s = sim.state
        for k, v in (("pos", s.pos), ("vel", s.vel), ("quat", s.quat), ("omega", s.omega), ("rotor", s.rotor),
                     ("pos_des", ref.pos), ("yaw", yaw_from_quat(s.quat)), ("yaw_des", ref.yaw)):
            self.keep(k, v)

    def recording(self, sim: QuadSim, controller) -> Recording:
        return _recording({k: torch.stack(v, 0) for k, v in self.series.items()}, sim, controller)


def _recording(stacked: dict[str, Tensor], sim: QuadSim, controller) -> Recording:
    t = torch.arange(stacked["pos"].shape[0], dtype=sim.dtype, device=sim.device) * sim.dt
    stats = controller.trial_stats() if hasattr(controller, "trial_stats") else {}
    return Recording(t=t, diverged=sim.diverged.clone(), stats=dict(stats), **stacked)


def _keep(series: dict[str, list[Tensor]], key: str, value: Tensor, record: bool) -> None:
    """Append `value` to `series[key]` (`record`), or keep it as the series' only sample."""
    if record or not series[key]:
        series[key].append(value)
    else:
        series[key][-1] = value


def _compiled_loop(sim: QuadSim, controller: Controller, compile: bool | str):
    """The compiled control period of `fly` (`compiled_control`), with the simulator's state and last command
    put in the layout a step leaves (views of one [B,17] tensor, a contiguous command): what the controller
    computes from them then has one layout in every period (strides are guarded)."""
    control = compiled_control(controller, "inductor" if compile is True else compile)
    sim.state = QuadState.from_flat(sim.state.flat())
    sim.last_command = sim.last_command.contiguous()
    return control


def _control(sim: QuadSim, controller: Controller, alloc: Allocator, ref, noise: SensorNoise | None,
             draws: tuple) -> Tensor:
    """One control instant: sensors (with the unit noise `draws`), controller, allocation → rotor speed
    command [B,4] rad/s. The unit `compiled_control` compiles."""
    obs = observe_with(sim, noise, draws)
    return alloc.rotor_speeds(controller(obs, ref), controller.output_level)


_compiled: dict[tuple[str, str], object] = {}  # (controller kind, backend) → its compiled `_control`
_eager_only: set[tuple[str, str]] = set()  # (controller kind, backend) whose compile failed (warned once each)


def _kind(controller) -> str:
    subs = getattr(controller, "controllers", None)  # a stack of controllers compiles as one graph
    names = [type(c).__name__ for c in subs] if subs is not None else [type(controller).__name__]
    return "+".join(names)


def _own_code(fn):
    """A copy of function `fn` with a code object of its own. Dynamo keeps its compiled graphs and their guards
    on the code object, so each controller kind's `_control` gets its own cache: with one shared cache, geo
    flown after indi-a in one process met indi-a's cached graphs, the lookup raised AttributeError (indi-a's
    `G` on the geo controller) and the flight went to the eager loop (tests/test_compiled_loop.py)."""
    return types.FunctionType(fn.__code__.replace(), fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__)


def compiled_control(controller: Controller, backend: str = "inductor"):
    """`_control` through `torch.compile` (one full graph, static shapes: one compile per batch size and
    controller kind; inductor's graphs are cached across processes by its FX graph cache), or `_control`
    itself where that fails: the first call compiles, and if compiling raises (a graph break in the
    controller, no C++ compiler, ...) it warns once per controller kind, backend and process, naming the
    error, and runs eagerly."""
    kind = _kind(controller)
    if (kind, backend) in _eager_only:
        return _control
    if (kind, backend) not in _compiled:
        _compiled[kind, backend] = torch.compile(_own_code(_control), fullgraph=True, dynamic=False,
                                                 backend=backend)
    compiled = _compiled[kind, backend]
    chosen = None

    def call(*args):
        nonlocal chosen
        if chosen is not None:
            return chosen(*args)
        try:
            out = compiled(*args)
        except Exception as e:  # noqa: BLE001 - any compile failure; a genuine error reappears in eager below
            warnings.warn(f"torch.compile of the closed loop with {kind} failed ({first_line(e, 200)}); "
                          "flying it eagerly", RuntimeWarning, stacklevel=3)
            _eager_only.add((kind, backend))
            chosen = _control
            return _control(*args)
        chosen = compiled
        return out

    return call
