#!/usr/bin/env bash
# Every GPU measurement of one lease, in parts (one device call each, each under 10 minutes).
# Usage on the GPU machine, after installing the wheels (../shared/tools/gpu-wheels; see benchmarks/README):
#   bash benchmarks/gpu_session.sh PART
#   encoder: card facts; 20,000 + 2,000 pair scenes recorded on CUDA; the paper preset (ResNet-18, 100^3,
#            pool 3x1x1, batch 256, bf16) trained for a few epochs; the held-out table of relembed eval;
#            a small CUDA-trained checkpoint written to $OUT to be loaded on a CPU
#   tasks:   make-task on CUDA (physics and ray casting) for the cutting and unstacking paper presets
#   bench:   the relsim recording benchmark (8192 worlds) and the relembed training benchmark
set -uo pipefail
export PYTHONUNBUFFERED=1
out=${OUT:-/tmp/out}
mkdir -p "$out" /tmp/gpu
case "${1:-encoder}" in
  encoder)
    nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv,noheader | tee "$out/card.txt"
    python3 -c "import torch, warp, newton; print('torch', torch.__version__, 'warp', warp.__version__, 'newton', newton.__version__)" 2>&1 | tee -a "$out/card.txt"
    nproc | tee -a "$out/card.txt"
    timeout 540 python3 benchmarks/relembed_learning.py --folder /tmp/gpu/learning --train-scenes 20000 --held-scenes 2000 \
      --preset paper --epochs "${EPOCHS:-3}" --device cuda:0 --json "$out/paper_table.json" 2>&1 | grep -v "it/s\|batch/s\|scene/s" | tee "$out/paper_table.txt"
    timeout 120 python3 -m relembed train --data /tmp/gpu/learning/held-2000.mcap --out /tmp/gpu/small --preset cpu-small \
      --epochs 1 --device cuda:0 --no-progress 2>&1 | tail -3 | tee "$out/small.txt"
    cp /tmp/gpu/small/checkpoint.pt "$out/cuda_small_checkpoint.pt"
    ;;
  tasks)
    for task in cut unstack; do
      /usr/bin/time -f "$task: %e s wall, %M kB" timeout 280 python3 -m relprecond make-task "$task" --preset paper \
        --out-dir /tmp/gpu --device cuda:0 --no-progress 2>&1 | grep -v "^Warning: Steel" | tail -3 | tee -a "$out/tasks.txt"
    done
    ;;
  bench)
    timeout 300 python3 benchmarks/relsim_vs_mujoco.py --device cuda:0 --worlds 8192 --scenes 16384 --mujoco-scenes 0 2>&1 | tee "$out/relsim_gpu.txt"
    timeout 200 python3 benchmarks/relembed_train.py --device cuda:0 --model resnet18 --grid 100 --batch-size 256 --steps 20 2>&1 | tee "$out/relembed_gpu.txt"
    ;;
esac
