"""What `fly(..., compile="aoti")` does outside its graph, in bulk (`diffquad.evaluation.recorder`): the reference
evaluated for many control instants per call (the same floats as one call per instant) and the recording
kept in the graph's layout (the eager flight's values to float32 round-off). The artifact itself is replaced
here by the exported program it is compiled from (an AOTInductor build takes minutes)."""

import pytest
import torch

from diffquad import Disturbances, QuadParams, QuadSim
from diffquad.control.registry import make_controller
from diffquad.control.sensors import SensorNoise
from diffquad.core.fuse.scalarize import MIN_BATCH
from diffquad.evaluation import artifact
from diffquad.evaluation import period_graph as pg
from diffquad.evaluation.closed_loop import fly
from diffquad.evaluation.recorder import RefGrid
from diffquad.evaluation.stacking import ConcatTrajectory, TiledTrajectory
from diffquad.trajectories import make_trajectory

B = MIN_BATCH + 8
NOISE = SensorNoise(accel=0.05, gyro=0.005, rotor=1.0)


def _trajectories(n):
    g = torch.Generator().manual_seed(0)
    random = make_trajectory("random", n, generator=g, random_yaw=True)
    parts = [make_trajectory("circle", n // 2), make_trajectory("primitive", n - n // 2, generator=g, duration=0.4)]

    def plain(t):  # a callable without `at_grid`: evaluated one instant at a time
        return random(t)

    return {"random": random, "lemniscate": make_trajectory("lemniscate", n), "hover": make_trajectory("hover", n),
            "tiled": TiledTrajectory(make_trajectory("random", n // 4, generator=g), 4),
            "concat": ConcatTrajectory(parts), "plain": plain}


@pytest.mark.parametrize("batch_major", [False, True])
def test_reference_grid_gives_the_floats_of_one_call_per_instant(batch_major):
    sim = QuadSim(QuadParams.large_quad(batch=B))
    sim.k = torch.arange(B) % 3 + 5  # per-env clocks that differ
    n = 70  # two chunks, the second partial, past the 0.4-s primitive's end
    for name, traj in _trajectories(B).items():
        grid = RefGrid(traj, sim, n, batch_major, keep=("pos", "yaw"), chunk=64)
        want = []
        for j in range(n + 1):
            got, exp = grid.at(j), traj((sim.k + j).to(sim.dtype) * sim.dt)
            want.append(exp)
            for f in ("pos", "vel", "acc", "jerk", "snap", "yaw", "yaw_rate", "yaw_acc"):
                assert torch.equal(getattr(got, f), getattr(exp, f)), (name, j, f)
            if batch_major and j == 0:
                assert got.pos.stride() == (1, B)  # the graph's input layout: no copy in the Runner
        assert torch.equal(grid.series("pos"), torch.stack([r.pos for r in want]))
        assert torch.equal(grid.series("yaw"), torch.stack([r.yaw for r in want]))


def _setup():
    """geo on B envs flying a trajectory of B / 2 envs tiled twice (as the harness tiles a stack)."""
    p = QuadParams.large_quad(batch=B)
    d = Disturbances(force=0.3 * torch.randn(B, 3, generator=torch.Generator().manual_seed(2)),
                     latency_steps=torch.arange(B) % 2, motor_noise_std=5.0)
    sim = QuadSim(p, disturbances=d, generator=torch.Generator().manual_seed(3))
    traj = TiledTrajectory(make_trajectory("random", B // 2, generator=torch.Generator().manual_seed(0),
                                           random_yaw=True), 2)
    return sim, make_controller("geo"), traj, p


_built: dict = {}  # key → (exported module, layout): the artifact cache's part here


def _exported_runner(roots, specs, kind):
    """The Runner `artifact.period_runner` gives, on the exported program instead of its compiled library."""
    key = artifact.key_of(artifact.key_parts(roots, specs))
    if key not in _built:
        ep, layout, _ = pg.trace(roots, specs, scalarize=artifact.scalarizes(roots["sim"].batch_size))
        _built[key] = ep.module(), layout
    module, layout = _built[key]
    return artifact.ArtifactRunner(roots, layout, pg.boxed(module))


def test_aoti_flight_records_the_eager_flight(monkeypatch):
    """geo with latency, force, motor and sensor noise on a tiled trajectory: the whole recording, and the
    last sample alone (`record=False`). Through the row-major graph (tracing the component-wise one takes
    minutes on one core; its flight is tests/test_scalarize.py's, the batch-major reference above)."""
    monkeypatch.setenv("DIFFQUAD_AOTI_SCALARIZE", "0")
    monkeypatch.setattr(artifact, "period_runner", _exported_runner)
    gen = torch.Generator
    sim, ctrl, traj, p = _setup()
    ref = fly(sim, ctrl, traj, p, 0.4, sensor_noise=NOISE, sensor_generator=gen().manual_seed(1))
    sim, ctrl, traj, p = _setup()
    rec = fly(sim, ctrl, traj, p, 0.4, sensor_noise=NOISE, sensor_generator=gen().manual_seed(1), compile="aoti")
    for f in ("t", "pos", "vel", "quat", "omega", "rotor", "pos_des", "yaw", "yaw_des", "command", "wind",
              "diverged"):
        a, b = getattr(rec, f), getattr(ref, f)
        assert a.shape == b.shape and a.dtype == b.dtype and a.is_contiguous(), f  # the eager loop's layout
        if f in ("t", "pos_des", "yaw_des", "diverged"):
            assert torch.equal(a, b), f
        else:
            scale = 1e-2 if f in ("command", "rotor") else 1e-5
            assert 0 <= (a - b).abs().max() < scale, f
    sim, ctrl, traj, p = _setup()
    last = fly(sim, ctrl, traj, p, 0.4, record=False, sensor_noise=NOISE, sensor_generator=gen().manual_seed(1),
               compile="aoti")
    assert last.pos.shape == (1, B, 3) and last.command.shape == (1, B, 4)
    assert torch.equal(last.pos_des[0], ref.pos_des[-1]) and torch.equal(last.pos[0], rec.pos[-1])


def test_open_loop_benchmark_flies_the_simulator_through_the_period_graph(monkeypatch):
    """bench/sim_throughput.py --aoti: a constant-command controller makes the open-loop period the graph
    (sensors unused); full and paper terms give the stateful simulator's states."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "sim_throughput.py"
    spec = importlib.util.spec_from_file_location("sim_throughput_bench", path)
    st = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(st)
    monkeypatch.setattr(artifact, "period_runner", _exported_runner)
    monkeypatch.setenv("DIFFQUAD_AOTI_SCALARIZE", "0")  # the row-major graph: its trace takes seconds
    for mode in ("paper", "full"):
        sim, ref = (st._open_loop_sim(B, mode, False, "cpu", torch.float32, 1) for _ in range(2))
        ctrl = st.HoverCommand(sim.params.hover_rotor_speeds() * 1.001)
        st.fly(sim, ctrl, st.Hover(B, duration=1e3), sim.params, 0.2, record=False, compile="aoti")
        for _ in range(20):
            ref.step(ctrl.cmd)
        assert sim.steps == 20 and 0 <= (sim.state.pos - ref.state.pos).abs().max() < 1e-6, mode
