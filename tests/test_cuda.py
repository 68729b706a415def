"""CUDA correctness (skipped without a CUDA device; `bench/gpu_check.sh` runs it on a GPU machine): the
simulator, the closed loop and the compiled simulator on the GPU fly as on the CPU, to float32 round-off."""

import pytest
import torch

from diffquad import Disturbances, QuadParams, QuadSim
from diffquad.control.registry import make_controller
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import make_trajectory

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
B = 64


def _flight(device, sim_compile=False, compile=False, duration=2.0):
    p = QuadParams.preset("aqb_quad", B).to(device=device)
    traj = make_trajectory("random", B, generator=torch.Generator().manual_seed(0)).to(device)
    force = (0.3 * torch.randn(B, 3, generator=torch.Generator().manual_seed(2))).to(device)
    d = Disturbances(force=force, latency_steps=(torch.arange(B) % 2).to(device))
    sim = QuadSim(p, disturbances=d, compile=sim_compile)
    return fly(sim, make_controller("geo", device=device), traj, p, duration, compile=compile)


def test_closed_loop_on_cuda_matches_cpu():
    cpu, gpu = _flight("cpu"), _flight("cuda")
    assert not cpu.diverged.any() and not gpu.diverged.cpu().any()
    assert (gpu.pos.cpu() - cpu.pos).abs().max() < 1e-3


def test_compiled_simulator_and_loop_on_cuda_match_eager():
    eager, fast = _flight("cuda"), _flight("cuda", sim_compile=True, compile=True)
    assert (fast.pos - eager.pos).abs().max().item() < 1e-3


def test_open_loop_step_on_cuda_matches_cpu():
    out = []
    for device in ("cpu", "cuda"):
        p = QuadParams.large_quad(batch=B).to(device=device)
        sim = QuadSim(p, substeps=1)
        cmd = p.hover_rotor_speeds() * torch.linspace(0.98, 1.02, B, device=device)[:, None]
        for _ in range(100):
            sim.step(cmd)
        out.append(sim.state.flat().cpu())
    torch.testing.assert_close(out[1], out[0], rtol=1e-4, atol=1e-4)
