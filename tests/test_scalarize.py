"""The exported period rewritten on per-env components (`diffquad.core.fuse.scalarize`): the same values as
the graph it rewrites, and a graph whose ops act on [B] vectors only (the form inductor's CPU loops
vectorise along the batch)."""

import os

import pytest
import torch

from diffquad import Disturbances, QuadParams, QuadSim
from diffquad.control.allocation import Allocator
from diffquad.control.registry import make_controller
from diffquad.control.sensors import SensorNoise
from diffquad.core.fuse.scalarize import MIN_BATCH, scalarized
from diffquad.evaluation import period_graph as pg
from diffquad.evaluation import slots as sl
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import make_trajectory

B = MIN_BATCH + 8


class _Ops(torch.nn.Module):
    """Every structural rule, reductions, products, broadcasting with a constant and a fallback op."""

    def forward(self, x, R, q, v):
        g = torch.tensor((0.5, -1.0, 2.0))
        a = x[:, 3:6] * g + torch.linalg.cross(x[:, :3], v, dim=-1)
        M = R.transpose(-1, -2) @ R + torch.stack((a, v, a - v), -2)
        n = torch.linalg.vector_norm(q, dim=-1, keepdim=True)
        s = (M * a.unsqueeze(-2)).sum(-1) / n + torch.where(a > 0, a, 0.1 * a).amax(-1, keepdim=True)
        flat = torch.cat((s, M.flatten(-2), q / n), -1)
        back = flat[:, 3:12].unflatten(-1, (3, 3)).reshape(B, 9)
        mixed = back - back.mean(0)  # mixes envs: runs as a tensor op
        toggles = (x[:, :5] > 0).sum(-1)  # a sum of bools counts (int64), it is not a logical or
        return (s, torch.zeros_like(a) + 1.0, mixed, (M.amin(-2) * 2).clamp(-1.0, 1.0), torch.isfinite(flat).all(-1),
                toggles, toggles % 2 == 1)


def test_rules_give_the_values_of_the_graph_on_vectors_of_the_batch():
    gen = torch.Generator().manual_seed(0)
    args = (torch.randn(B, 17, generator=gen), torch.randn(B, 3, 3, generator=gen), torch.randn(B, 4, generator=gen),
            torch.randn(B, 3, generator=gen))
    ep = torch.export.export(_Ops(), args, strict=False)
    fn = scalarized(ep.module(), B)
    for got, want in zip(fn(*args), ep.module()(*args)):
        assert got.shape == want.shape and got.dtype == want.dtype
        assert torch.allclose(got, want, rtol=1e-5, atol=1e-6) if got.is_floating_point() else torch.equal(got, want)
    rewritten = torch.export.export(_Wrap(fn), args, strict=False)
    shapes = [tuple(n.meta["val"].shape) for n in rewritten.graph.nodes if n.op == "call_function"
              and isinstance(n.meta.get("val"), torch.Tensor) and n.target not in _REBUILDS]
    wide = [s for s in shapes if len(s) > 1 and s[0] == B]
    assert wide == [], wide  # every op on [B] vectors: only the fallback's operand is stacked into a tensor
    assert any(n.target == _a.mean.dim for n in rewritten.graph.nodes)


_a = torch.ops.aten
_REBUILDS = (_a.stack.default, _a.expand.default, _a.reshape.default, _a.view.default, _a.permute.default,
             _a.select.int, _a.slice.Tensor, _a.unsqueeze.default)


class _Wrap(torch.nn.Module):
    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, *a):
        return self.fn(*a)


def test_component_wise_period_flies_as_the_eager_loop():
    """geo with latency, external force and torque switched on and off (schedules of 3 and 2 switch times
    within the flight), motor and sensor noise: 0.5 s through the rewritten graph (run as an exported
    program) against the eager `fly`: the same flight to float32 round-off."""
    noise = SensorNoise(accel=0.05, gyro=0.005, rotor=1.0)

    def setup():
        p = QuadParams.large_quad(batch=B)
        gen = torch.Generator().manual_seed(2)
        d = Disturbances(force=3.0 * torch.randn(B, 3, generator=gen), torque=0.05 * torch.randn(B, 3, generator=gen),
                         force_switch=torch.rand(B, 3, generator=gen).sort(-1).values * 0.5,
                         torque_switch=torch.rand(B, 2, generator=gen).sort(-1).values * 0.5,
                         latency_steps=torch.arange(B) % 2, motor_noise_std=5.0)
        sim = QuadSim(p, disturbances=d, generator=torch.Generator().manual_seed(3))
        return sim, make_controller("geo"), make_trajectory("random", B, generator=torch.Generator().manual_seed(0)), p

    sim, ctrl, traj, p = setup()
    ref = fly(sim, ctrl, traj, p, 0.5, sensor_noise=noise, sensor_generator=torch.Generator().manual_seed(1))
    sim, ctrl, traj, p = setup()
    pos = [sim.state.pos]
    with sim.traced_steps():
        ctrl.reset(p)
        roots = pg.roots_of(sim, ctrl, Allocator(p), traj(sim.t), noise, torch.Generator().manual_seed(1))
        specs = []
        with pg.record_draws(pg.generator_paths(roots, sl.walk(roots)), specs):
            pg.one_period(roots)
        roots["ref"] = traj(sim.t)
        pos.append(sim.state.pos)
        ep, layout, _ = pg.trace(roots, specs, scalarize=True)
        assert not any(n.target == torch.ops.aten.bmm.default for n in ep.graph.nodes)
        run = pg.Runner(roots, layout, pg.boxed(ep.module()))
        for _ in range(49):
            run.period(traj(sim.t))
            pos.append(sim.state.pos)
    err = (torch.stack(pos) - ref.pos).abs().max()
    assert 0 <= err < 1e-5


class _Inverses(torch.nn.Module):
    def forward(self, G4, G3, G2):
        inv, info = torch.linalg.inv_ex(G4)
        return inv, info, torch.linalg.inv(G3), torch.linalg.inv_ex(G2)[0] * 2.0


def test_small_inverses_are_component_formulas_with_the_lu_inverse_values():
    """linalg.inv_ex / inv of [B,n,n] (n ≤ 4: indi-a's effectiveness matrix) by cofactors inside the fused
    graph, not an op on the stacked matrix; the values of torch.linalg.inv (well-conditioned matrices) and
    info 0 where the determinant is nonzero, 1 where it is zero."""
    gen = torch.Generator().manual_seed(0)
    args = [torch.eye(n) * 2.0 + 0.3 * torch.randn(B, n, n, generator=gen) for n in (4, 3, 2)]
    args[0][5] = torch.ones(4, 4)  # singular
    ep = torch.export.export(_Inverses(), tuple(args), strict=False)
    fn = scalarized(ep.module(), B)
    inv4, info, inv3, inv2 = fn(*args)
    ok = torch.arange(B) != 5
    assert torch.allclose(inv4[ok], torch.linalg.inv(args[0][ok]), rtol=1e-4, atol=1e-5)
    assert torch.allclose(inv3, torch.linalg.inv(args[1]), rtol=1e-4, atol=1e-5)
    assert torch.allclose(inv2, 2.0 * torch.linalg.inv(args[2]), rtol=1e-4, atol=1e-5)
    assert info.dtype == torch.int32 and info.tolist() == [0] * 5 + [1] + [0] * (B - 6)
    rewritten = torch.export.export(_Wrap(fn), tuple(args), strict=False)
    assert not any("inv" in str(n.target) for n in rewritten.graph.nodes if n.op == "call_function")


class _Stack(torch.nn.Module):
    """Two controllers' slices of the batch, each with its own tensors, their commands concatenated."""

    def forward(self, x, g0, g1):
        h = x.shape[0] // 2
        a = torch.linalg.cross(x[:h, :3], g0, dim=-1) * 2.0
        b = x[h:, 3:6] + g1.sum(-1, keepdim=True)
        return torch.cat((a, b), 0), torch.cat((a[:, 0], b[:, 1]), 0) * x[:, 0]


def test_a_stack_of_controllers_slices_and_concatenates_components():
    """Slices of the batch (each above MIN_BATCH envs) and their concatenation stay component-wise."""
    n = 2 * B
    gen = torch.Generator().manual_seed(0)
    args = (torch.randn(n, 6, generator=gen), torch.randn(B, 3, generator=gen), torch.randn(B, 2, generator=gen))
    ep = torch.export.export(_Stack(), args, strict=False)
    fn = scalarized(ep.module(), n)
    for got, want in zip(fn(*args), ep.module()(*args)):
        assert got.shape == want.shape and torch.allclose(got, want, rtol=1e-6, atol=1e-6)
    rewritten = torch.export.export(_Wrap(fn), args, strict=False)
    shapes = [tuple(n_.meta["val"].shape) for n_ in rewritten.graph.nodes if n_.op == "call_function"
              and isinstance(n_.meta.get("val"), torch.Tensor) and n_.target not in _REBUILDS]
    assert [s for s in shapes if len(s) > 1] == []


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("DIFFQUAD_TEST_AOTI") != "1", reason="set DIFFQUAD_TEST_AOTI=1 (minutes)")
def test_a_stacked_flight_is_component_wise_and_flies_as_the_eager_loop():
    """geo and indi-a stacked on 2 × 72 envs (as the harness stacks controllers): the rewritten period has no
    inverse op left (indi-a's 4×4 inverse is the cofactor formula) and flies 0.3 s as the eager loop."""
    from flights import traced_period_flight

    from diffquad.evaluation.stacking import StackedController, TiledTrajectory

    half = B

    def setup():
        p = QuadParams.large_quad(batch=2 * half)
        d = Disturbances(force=0.3 * torch.randn(2 * half, 3, generator=torch.Generator().manual_seed(2)),
                         motor_noise_std=5.0)
        sim = QuadSim(p, disturbances=d, generator=torch.Generator().manual_seed(3))
        ctrl = StackedController([make_controller("geo"), make_controller("indi-a")], half)
        return sim, ctrl, TiledTrajectory(make_trajectory("random", half, generator=torch.Generator().manual_seed(0)),
                                          2), p

    ref, pos, _, ep = traced_period_flight(setup, "pos", scalarize=True)
    assert not [n for n in ep.graph.nodes if "inv" in str(n.target)]
    assert 0 <= (pos - ref.pos).abs().max() < 1e-5
