#!/usr/bin/env bash
# Every GPU measurement of one lease, in order; each step's output is also kept under $OUT.
# Usage on the GPU machine (after installing the wheels): bash benchmarks/gpu_session.sh PART
#   PART 1: card facts, relvox benchmark, CPU-vs-CUDA physics check (also compiles the CUDA kernels)
#   PART 2: the relsim recording benchmark
set -uo pipefail
export PYTHONUNBUFFERED=1
out=${OUT:-/tmp/out}
mkdir -p "$out"
case "${1:-1}" in
  1)
    nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv,noheader | tee "$out/card.txt"
    python3 -c "import torch, warp, newton; print('torch', torch.__version__, 'warp', warp.__version__, 'newton', newton.__version__)" | tee -a "$out/card.txt"
    python3 benchmarks/relvox_voxels.py --pairs 100 --scenes 3 --batch 256 2>&1 | tee "$out/relvox.txt"
    python3 benchmarks/relvox_voxels.py --pairs 10 --scenes 1 --batch 1024 2>&1 | tail -4 | tee -a "$out/relvox.txt"
    python3 benchmarks/relsim_cuda_check.py --scenes 64 2>&1 | tee "$out/cuda_check.txt"
    ;;
  2)
    python3 benchmarks/relsim_vs_mujoco.py --device cuda:0 --worlds 4096 16384 --scenes 16384 --mujoco-scenes 100 2>&1 | tee "$out/relsim_gpu.txt"
    ;;
esac
