#!/usr/bin/env bash
# Every GPU measurement of bench/ and the CUDA correctness tests in one go (budget: under 8 minutes on one
# GPU; each step has its own time limit so one slow step cannot eat the rest). Without a CUDA device it says
# so and exits 0 having run nothing.
#
#   bash bench/gpu_check.sh [OUTDIR]        # PYTHON=... to choose the interpreter (default: python)
#
# Writes each step's output to OUTDIR (default: gpu_check_<date>) and prints it.
set -u
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
if ! "$PY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)" 2>/dev/null; then
    echo "gpu_check: no CUDA device here (torch.cuda.is_available() is False); nothing was run"
    exit 0
fi
OUT=${1:-gpu_check_$(date +%Y%m%d_%H%M%S)}
mkdir -p "$OUT"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
status=0
step() {  # step NAME SECONDS COMMAND...: run with a time limit, tee to OUT/NAME.txt, remember a failure
    local name=$1 limit=$2
    shift 2
    echo "== $name (limit ${limit}s): $*"
    local t0=$SECONDS
    timeout "$limit" "$@" 2>&1 | tee "$OUT/$name.txt"
    local rc=${PIPESTATUS[0]}
    echo "== $name: exit $rc after $((SECONDS - t0)) s"
    [ "$rc" -eq 0 ] || status=1
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
"$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.get_device_name())" \
    | tee -a "$OUT/gpu.txt"
step tests 120 "$PY" -m pytest -q -n 0 -p no:cacheprovider tests/test_cuda.py
# open loop, large_quad, 1 substep (paper terms and every term), eager and compiled, B up to 2^20
step open_loop 150 "$PY" bench/sim_throughput.py --device cuda --batch 4096 65536 1048576 --threads 1 --steps 50 \
    --no-rotorpy
# closed loop of geo (the paper's vehicle, default substeps), eager against compiled
step closed_loop 120 "$PY" bench/closed_loop.py --device cuda --compile --vehicle aqb_quad --batch 4096 65536 \
    --controllers geo --repeats 2 --duration 0.5
exit $status
