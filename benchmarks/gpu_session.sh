#!/usr/bin/env bash
# Every GPU measurement of one lease, in two parts (one device call each, each well under 10 minutes).
# Usage on the GPU machine, after installing the wheels: bash benchmarks/gpu_session.sh PART
#   A: card facts, relvox benchmark, CPU-vs-CUDA physics check (which also compiles the CUDA kernels)
#   B: the relsim recording benchmark (8192 and 16384 worlds), the relembed training benchmark (resnet18, 100^3, batch 256)
set -uo pipefail
export PYTHONUNBUFFERED=1
out=${OUT:-/tmp/out}
mkdir -p "$out"
case "${1:-A}" in
  A)
    nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv,noheader | tee "$out/card.txt"
    python3 -c "import torch, warp, newton; print('torch', torch.__version__, 'warp', warp.__version__, 'newton', newton.__version__)" 2>&1 | tee -a "$out/card.txt"
    python3 benchmarks/relvox_voxels.py --pairs 100 --scenes 3 --batch 256 2>&1 | tee "$out/relvox.txt"
    python3 benchmarks/relvox_voxels.py --pairs 10 --scenes 1 --batch 1024 2>&1 | tail -4 | tee -a "$out/relvox.txt"
    python3 benchmarks/relsim_cuda_check.py --scenes 32 2>&1 | tee "$out/cuda_check.txt"
    ;;
  B)
    python3 benchmarks/relsim_vs_mujoco.py --device cuda:0 --worlds 8192 16384 --scenes 16384 --mujoco-scenes 50 2>&1 | tee "$out/relsim_gpu.txt"
    python3 benchmarks/relembed_train.py --device cuda:0 --model resnet18 --grid 100 --batch-size 256 --steps 20 2>&1 | tee "$out/relembed_gpu.txt"
    ;;
esac
