#!/usr/bin/env bash
# Every GPU measurement, in parts of under 10 minutes each.
# Usage on a GPU machine, after installing warp-lang and newton (README.md, "Speed on the GPU"):
#   bash benchmarks/gpu_session.sh PART
#   encoder: card facts; 20,000 + 2,000 pair scenes recorded on CUDA; the paper preset (ResNet-18, 100^3,
#            pool 3x1x1, batch 256, bf16) trained for a few epochs; the held-out table of relembed eval;
#            a small CUDA-trained checkpoint written to $OUT to be loaded on a CPU
#   tasks:   make-task on CUDA (physics and ray casting) for the cutting and unstacking paper presets
#   bench:   the relsim recording benchmark (8192 worlds) and the relembed training benchmark
#   scale:   the batched voxelizer; relembed training speed-ups one by one (cudnn benchmark, fused Adam,
#            torch.compile) and embedding rates; a CUDA-trained checkpoint for the CPU; two torchrun ranks
#            recording shards on the one GPU against one process (DATA: a relsim dataset to train on)
#   record:  relsim record on CUDA: the pipeline (16,384 scenes, 8,192 worlds) against MuJoCo C on all host cores,
#            and the plain path it replaced (one batch of 8,192: it is slow)
#   paper:   the paper's 100,000 scenes by the command itself, killed after 75 s (the first batch is written at
#            about 45 s on an H100), finished with --resume, checked
#   mjwarp:  relsim against MuJoCo Warp (Newton's SolverMuJoCo) on the same cuboid scenes and card
#   full:    the paper's 100,000 scenes by the command itself, uninterrupted, and checked
#   resume:  40,000 scenes killed after 45 s, resumed, checked (crash safety on CUDA)
#   train:   ResNet-18 at 100^3, the plain stem against the space-to-depth one, a profile, embedding rates (DATA)
#   stem:    the stem convolution alone in every way of computing it, then s2d and s2d32 trained and embedding
#   compile: the model (STEM, default s2d32) trained and embedding, also under torch.compile
#   s2d2d:   the stem alone as s2d32 and in its 2D forms, then training and embedding with s2d32 against the 2D
#            form (s2d2d)
#   inductor: the stem alone as s2d32 against the same compiled in max-autotune mode (Inductor's Triton templates)
#   gather:  no warp needed (DATA: a relsim dataset carried in): the stem alone with its input put into blocks by
#            the Triton kernel against torch's copies (checked equal), then training and embedding with the
#            stem's options added one by one (gather, poolfirst, poolkernel), and a profile of the last
#   pool:    no warp needed (DATA): the stem's pool kernel checked and timed against torch's ops, the gather's
#            block sizes, then the stem's options added one by one to its 2D form and to its 3D form
#   kernels: no warp needed (DATA): the stem's Triton kernels checked and timed per block size, then training and
#            embedding with the stem's options added one by one, after the 3D form (s2d32), and a profile
#   chain:   no warp needed (DATA): training and embedding with every stem option added one by one after s2d32,
#            then torch.compile, in one table
#   final:   no warp needed (DATA): the 3D form (s2d32), the default stem with a profile that tells where a step's
#            time goes (and a Chrome trace), then the default stem against it compiled, each in its own process
#   s2d:     ResNet-18 at 100^3 with the stem as a space-to-depth convolution against the plain one
#   learn:   issue 12's held-out table for the small model trained long on CUDA-recorded scenes
#            (HELD: the held-out dataset; SCENES, EPOCHS)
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
  scale)
    nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv,noheader | tee "$out/card.txt"
    python3 -c "import torch, warp, newton; print('torch', torch.__version__, 'warp', warp.__version__, 'newton', newton.__version__)" 2>&1 | tee -a "$out/card.txt"
    nproc | tee -a "$out/card.txt"
    timeout 150 python3 benchmarks/relvox_voxels.py --grid 100 --pairs 20 --batch 256 1024 --scenes 0 2>&1 | tee "$out/voxels.txt"
    timeout 300 python3 benchmarks/relembed_train.py --device cuda:0 --data "$DATA" --variants baseline,cudnn,fused,prefetch,compile \
      --steps 10 --json "$out/train.json" 2>&1 | grep -v "^W1\|warn" | tail -20 | tee "$out/train.txt"
    timeout 90 python3 -m relembed train --data "$DATA" --out /tmp/gpu/small --preset cpu-small --epochs 1 --device cuda:0 \
      --no-progress 2>&1 | tail -3 | tee "$out/small.txt"
    cp /tmp/gpu/small/checkpoint.pt "$out/cuda_small_checkpoint.pt"
    flags="--scenes 4096 --worlds 1024 --device cuda:0 --no-progress"
    ( time timeout 150 python3 -m torch.distributed.run --standalone --nproc-per-node 2 -m relsim record /tmp/gpu/sh.mcap $flags ) 2>&1 | tail -6 | tee "$out/shards.txt"
    ( time timeout 150 python3 -m relsim record /tmp/gpu/one.mcap $flags ) 2>&1 | tail -5 | tee -a "$out/shards.txt"
    python3 -m relsim check /tmp/gpu/sh.shards.json 2>&1 | tee -a "$out/shards.txt"
    python3 -c "
from relsim.datasets.shards import open_dataset
a = dict(open_dataset('/tmp/gpu/sh.shards.json').iter_raw()); b = dict(open_dataset('/tmp/gpu/one.mcap').iter_raw())
print('scenes', len(a), len(b), 'byte-identical scenes', sum(a[i] == b.get(i) for i in a))" 2>&1 | tee -a "$out/shards.txt"
    ;;
  probe)
    timeout 100 python3 benchmarks/relembed_train.py --device cuda:0 --data "$DATA" --variants baseline,prefetch --steps 8 \
      --embed-batch 256 --contiguous 2>&1 | grep "^|\|embed" | tee "$out/train_ncdhw.txt"
    timeout 100 python3 benchmarks/relembed_train.py --device cuda:0 --data "$DATA" --variants prefetch --steps 8 \
      --batch-size 128 --embed-batch 0 2>&1 | grep "^|" | tee "$out/train_b128.txt"
    for run in a b; do timeout 60 python3 -m relsim record /tmp/gpu/det_$run.mcap --scenes 1024 --worlds 1024 --device cuda:0 --no-progress; done
    python3 -c "
from relsim.datasets.reader import DatasetReader
a = dict(DatasetReader('/tmp/gpu/det_a.mcap').iter_raw()); b = dict(DatasetReader('/tmp/gpu/det_b.mcap').iter_raw())
print('two one-process CUDA runs, same command:', sum(a[i] == b[i] for i in a), 'of', len(a), 'scenes byte-identical')" 2>&1 | tee "$out/cuda_determinism.txt"
    ;;
  record)
    nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv,noheader | tee "$out/card.txt"
    python3 -c "import torch, warp, newton; print('torch', torch.__version__, 'warp', warp.__version__, 'newton', newton.__version__)" 2>&1 | tee -a "$out/card.txt"
    nproc | tee -a "$out/card.txt"
    timeout 190 python3 benchmarks/relsim_vs_mujoco.py --device cuda:0 --worlds 8192 --scenes 16384 --workers "$(nproc)" \
      --mujoco-scenes 64 --paths pipeline 2>&1 | grep -v "Warning: Steel" | tee "$out/relsim_record.txt"
    timeout 110 python3 benchmarks/relsim_vs_mujoco.py --device cuda:0 --worlds 8192 --scenes 8192 --workers "$(nproc)" \
      --mujoco-scenes 0 --paths plain 2>&1 | grep -v "Warning: Steel" | tail -4 | tee -a "$out/relsim_record.txt"
    ;;
  paper)
    ( time timeout -s KILL 75 python3 -m relsim record /tmp/gpu/paper.mcap --scenes 100000 --device cuda:0 --no-progress ) 2>&1 | tail -4 | tee "$out/paper.txt"
    ( time timeout 240 python3 -m relsim record /tmp/gpu/paper.mcap --scenes 100000 --device cuda:0 --no-progress --resume ) 2>&1 | tail -6 | tee -a "$out/paper.txt"
    timeout 150 python3 -m relsim check /tmp/gpu/paper.mcap 2>&1 | tail -3 | tee -a "$out/paper.txt"
    ;;
  quick)
    # When little device time is left: the paper-scale command (killed and resumed), then the plain path on
    # one batch of the same size for comparison, with the one-batch profile.
    nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$out/card.txt"; nproc | tee -a "$out/card.txt"
    bash "$0" paper
    timeout 110 python3 benchmarks/relsim_vs_mujoco.py --device cuda:0 --worlds 8192 --scenes 8192 --workers "$(nproc)" \
      --mujoco-scenes 32 --paths plain 2>&1 | grep -v "Warning: Steel" | tail -8 | tee "$out/relsim_record.txt"
    ;;
  tiny)
    # Least device time: the pipeline on two batches by the command itself (its phase line), and the
    # one-batch profile.
    nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$out/card.txt"; nproc | tee -a "$out/card.txt"
    ( time timeout 150 python3 -m relsim record /tmp/gpu/two.mcap --scenes 16384 --device cuda:0 --no-progress ) 2>&1 \
      | grep -v "Warning: Steel" | tail -6 | tee "$out/tiny.txt"
    ;;
  full)
    # The paper's 100,000 scenes by the command itself, uninterrupted (its phase line), then checked.
    ( time timeout 300 python3 -m relsim record /tmp/gpu/full.mcap --scenes 100000 --device cuda:0 --no-progress ) 2>&1 \
      | grep -v "Warning: Steel" | tail -6 | tee "$out/full.txt"
    ( time timeout 200 python3 -m relsim check /tmp/gpu/full.mcap ) 2>&1 | tail -9 | tee -a "$out/full.txt"
    ;;
  resume)
    # Crash safety on CUDA: 40,000 scenes killed after 45 s (batches written by then), resumed, checked.
    ( time timeout -s KILL 45 python3 -m relsim record /tmp/gpu/cut.mcap --scenes 40000 --device cuda:0 --no-progress ) 2>&1 | tail -4 | tee "$out/resume.txt"
    ( time timeout 200 python3 -m relsim record /tmp/gpu/cut.mcap --scenes 40000 --device cuda:0 --no-progress --resume ) 2>&1 \
      | grep -v "Warning: Steel" | tail -6 | tee -a "$out/resume.txt"
    timeout 100 python3 -m relsim check /tmp/gpu/cut.mcap 2>&1 | tail -3 | tee -a "$out/resume.txt"
    ;;
  train)
    # ResNet-18 at 100^3, batch 256: the plain stem against the space-to-depth one, a profile of the latter's
    # step, embedding rates of both (DATA: a relsim dataset, e.g. the 16,384 scenes of `tiny`). The last
    # run of prefetch and stem8 needed more than 280 s (cudnn.benchmark warm-ups of 59 and 92 s).
    # Without DATA (or `tiny`'s file) it records 2,048 scenes itself: faster than decoding 16,384.
    data=${DATA:-/tmp/gpu/two.mcap}; [ -f "$data" ] && source="--data $data" || source="--scenes 2048"
    timeout 530 python3 benchmarks/relembed_train.py --device cuda:0 $source --variants prefetch,s2d \
      --steps 10 --profile 3 --json "$out/train256.json" 2>&1 | grep -v "^W1\|warn" | tee "$out/train256.txt"
    ;;
  stem)
    # The stem convolution alone, every way of computing it with its kernels, then training and embedding
    # with the two space-to-depth ways (2,048 scenes recorded first unless DATA).
    timeout 180 python3 benchmarks/relembed_stem.py --device cuda:0 --kernels --json "$out/stem.json" 2>&1 | tee "$out/stem.txt"
    data=${DATA:-/tmp/gpu/two.mcap}; [ -f "$data" ] && source="--data $data" || source="--scenes 2048"
    timeout 400 python3 benchmarks/relembed_train.py --device cuda:0 $source --variants s2d,s2d32 --steps 10 \
      --json "$out/train_s2d.json" 2>&1 | grep -v "^W1\|warn" | tee "$out/train_s2d.txt"
    ;;
  compile)
    # The model (STEM, default s2d32) trained and embedding, then the same under torch.compile (2,048 scenes
    # recorded first unless DATA). The stem alone is the s2d2d part's (both would not fit in one call).
    data=${DATA:-/tmp/gpu/two.mcap}; [ -f "$data" ] && source="--data $data" || source="--scenes 2048"
    timeout 460 python3 benchmarks/relembed_train.py --device cuda:0 $source --variants "${STEM:-s2d32}",compile --steps 10 \
      --json "$out/train_compile.json" 2>&1 | grep -v "^W1\|warn\|Warn" | tee "$out/train_compile.txt"
    ;;
  s2d2d)
    nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$out/card.txt"; nproc | tee -a "$out/card.txt"
    timeout 150 python3 benchmarks/relembed_stem.py --device cuda:0 --kernels --ways s2d32,s2d-2d,s2d32-2d --repeats 3 \
      --json "$out/stem.json" 2>&1 | grep -v Warn | tee "$out/stem.txt"
    data=${DATA:-/tmp/gpu/two.mcap}; [ -f "$data" ] && source="--data $data" || source="--scenes 2048"
    timeout 400 python3 benchmarks/relembed_train.py --device cuda:0 $source --variants s2d32,s2d2d --steps 10 \
      --json "$out/train_s2d2d.json" 2>&1 | grep -v "^W1\|warn\|Warn" | tee "$out/train_s2d2d.txt"
    ;;
  inductor)
    timeout 400 python3 benchmarks/relembed_stem.py --device cuda:0 --kernels --ways s2d32,s2d32-inductor \
      --json "$out/stem_inductor.json" 2>&1 | grep -v Warn | tail -8 | tee "$out/stem_inductor.txt"
    ;;
  gather)
    # Needs no warp: DATA, a relsim dataset carried in. The Triton gather checked against torch's copies and
    # timed in the stem alone, then the stem's options added one by one in training and embedding, a profile.
    nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$out/card.txt"; nproc | tee -a "$out/card.txt"
    python3 -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__)" 2>&1 | tee -a "$out/card.txt"
    timeout 150 python3 benchmarks/relembed_stem.py --device cuda:0 --kernels --ways s2d32-copies,s2d32,s2d-2d-copies,s2d-2d \
      --repeats 3 --json "$out/stem.json" 2>&1 | grep -v Warn | tee "$out/stem.txt"
    timeout 420 python3 benchmarks/relembed_train.py --device cuda:0 --data "$DATA" --variants s2d32,s2d2d,gather,poolfirst,poolkernel \
      --steps 10 --profile 2 --json "$out/train_gather.json" 2>&1 | grep -v "^W1\|warn\|Warn" | tee "$out/train_gather.txt"
    ;;
  pool)
    # Needs no warp (DATA carried in): the fused pool kernel checked and timed against torch's ops, the gather's
    # block sizes, then the stem's options added one by one to the 2D form and to the 3D one.
    nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$out/card.txt"; nproc | tee -a "$out/card.txt"
    timeout 120 python3 benchmarks/relembed_stem.py --device cuda:0 --ways s2d-2d --repeats 3 --pool \
      --gather-configs 512x4,1024x4,2048x4,2048x8,4096x8 --json "$out/stem_pool.json" 2>&1 | grep -v Warn | tee "$out/stem_pool.txt"
    timeout 230 python3 benchmarks/relembed_train.py --device cuda:0 --data "$DATA" --variants s2d2d,gather,poolfirst,poolkernel \
      --steps 10 --profile 2 --json "$out/train_2d.json" 2>&1 | grep -v "^W1\|warn\|Warn" | tee "$out/train_2d.txt"
    timeout 220 python3 benchmarks/relembed_train.py --device cuda:0 --data "$DATA" --variants s2d32,gather,poolfirst,poolkernel \
      --steps 10 --json "$out/train_3d.json" 2>&1 | grep -v "^W1\|warn\|Warn" | grep -v "^ \|^-\|Name" | tee "$out/train_3d.txt"
    ;;
  kernels)
    # Needs no warp (DATA carried in): the stem's Triton kernels checked against torch and timed per block size,
    # then the stem's options added one by one to its 2D form, after the 3D form as main had it, and a profile.
    nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$out/card.txt"; nproc | tee -a "$out/card.txt"
    timeout 150 python3 benchmarks/relembed_stem.py --device cuda:0 --ways s2d-2d --repeats 3 --gather-configs 1024x4,2048x4,2048x8,4096x8 \
      --pool-configs 16x4,16x8,8x4,32x8 --json "$out/stem_kernels.json" 2>&1 | grep -v Warn | tee "$out/stem_kernels.txt"
    timeout 330 python3 benchmarks/relembed_train.py --device cuda:0 --data "$DATA" --variants s2d32,s2d2d,gather,poolfirst,poolkernel \
      --steps 10 --profile 2 --json "$out/train_kernels.json" 2>&1 | grep -v "^W1\|warn\|Warn" | tee "$out/train_kernels.txt"
    ;;
  chain)
    # Needs no warp (DATA carried in): every stem option added one by one after the 3D form of the last session's
    # main (s2d32), then torch.compile on top, in one table, with the embedding rates.
    nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$out/card.txt"; nproc | tee -a "$out/card.txt"
    timeout 500 python3 benchmarks/relembed_train.py --device cuda:0 --data "$DATA" --variants s2d32,s2d2d,gather,poolfirst,poolkernel,compile \
      --steps 10 --json "$out/train_chain.json" 2>&1 | grep -v "^W1\|warn\|Warn" | grep "^|\|^embed\|^[a-z0-9]*: {" | tee "$out/train_chain.txt"
    ;;
  final)
    # Needs no warp (DATA carried in): the main code's training and embedding rates on this card, each in a process
    # of its own (variants given together share the stem named last among them): the 3D form (s2d32) as the
    # baseline, the default stem with a profile of where a step's time goes (and a Chrome trace), then the default
    # stem against it compiled.
    nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$out/card.txt"; nproc | tee -a "$out/card.txt"
    timeout 150 python3 benchmarks/relembed_train.py --device cuda:0 --data "$DATA" --variants s2d32 --steps 10 \
      --json "$out/train_s2d32.json" 2>&1 | grep -v "^W1\|warn\|Warn" | grep "^|\|^embed\|^[a-z0-9]*: {" | tee "$out/train_s2d32.txt"
    timeout 150 python3 benchmarks/relembed_train.py --device cuda:0 --data "$DATA" --variants poolkernel --steps 10 \
      --embed-batch 0 --profile 2 --trace "$out/trace_poolkernel.json.gz" --json "$out/train_profile.json" 2>&1 \
      | grep -v "^W1\|warn\|Warn" | tee "$out/train_profile.txt"
    timeout 260 python3 benchmarks/relembed_train.py --device cuda:0 --data "$DATA" --variants poolkernel,compile --steps 10 \
      --json "$out/train_compile.json" 2>&1 | grep -v "^W1\|warn\|Warn" | grep "^|\|^embed\|^[a-z0-9]*: {" \
      | tee "$out/train_compile.txt"
    ;;
  s2d)
    # The ResNet stem as a space-to-depth convolution against the plain one (512 scenes recorded first).
    timeout 240 python3 benchmarks/relembed_train.py --device cuda:0 --scenes 512 --variants prefetch,s2d --steps 8 \
      --embed-batch 256 --embed-repeats 3 --json "$out/s2d.json" 2>&1 | grep -v "^W1\|warn\|Warning" | tee "$out/s2d.txt"
    ;;
  mjwarp)
    timeout 500 python3 benchmarks/relsim_vs_mujoco_warp.py --device cuda:0 --worlds 8192 --actions 2 \
      --json "$out/mjwarp.json" 2>&1 | grep -v "Warning" | tee "$out/mjwarp.txt"
    tar -czf "$out/warp-cache.tgz" -C ~/.cache warp
    ;;
  learn)
    timeout 560 python3 benchmarks/relembed_learning.py --folder /tmp/gpu/learn ${HELD:+--held-data "$HELD"} --train-scenes "${SCENES:-16000}" \
      --preset cpu-small --epochs "${EPOCHS:-20}" --orientation-loss "${ORIENTATION:-l1}" --device cuda:0 --json "$out/learn_table.json" 2>&1 | grep -v "it/s\|batch/s\|scene/s" | tee "$out/learn.txt"
    cp /tmp/gpu/learn/*/checkpoint.pt "$out/learn_checkpoint.pt" 2>/dev/null
    ;;
esac
