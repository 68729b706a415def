"""bench/gpu_check.sh without a CUDA device: it says so and exits 0 having run nothing."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present: the script would run")
def test_gpu_check_without_cuda_exits_cleanly(tmp_path):
    env = dict(os.environ, PYTHON=sys.executable, CUDA_VISIBLE_DEVICES="")
    script = str(ROOT / "bench" / "gpu_check.sh")
    r = subprocess.run(["bash", script, str(tmp_path / "out")], env=env, check=False, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "no CUDA device" in r.stdout
    assert not (tmp_path / "out").exists()
