#!/usr/bin/env bash
# The GPU benchmarks, one part per command (each under 10 minutes on one H100), from the repository root:
#   bash benchmarks/run_gpu.sh PART
# with warp-lang, newton and a CUDA build of torch installed (README.md, "With a GPU"). Logs and JSON go to
# $OUT (default runs/gpu/out), datasets to $WORK (default runs/gpu). DATA: a relsim dataset to train on
# (default: the one `record` writes). benchmarks/README.md gives each benchmark's latest table.
#   card:    the GPU, the host's cores, the versions
#   voxels:  the batched pair voxelizer at 100^3 (benchmarks/relvox_voxels.py)
#   record:  relsim record on CUDA against MuJoCo C on every host core (benchmarks/relsim_vs_mujoco.py)
#   mjwarp:  relsim against MuJoCo Warp on the same cuboid scenes and card (benchmarks/relsim_vs_mujoco_warp.py)
#   paper:   the paper's 100,000 pair scenes by the command itself, then checked
#   train:   ResNet-18 at 100^3, batch 256, bf16: training and embedding rates, plain and compiled
#   stem:    the stem's first convolution alone, every way of computing it (benchmarks/relembed_stem.py)
#   predict: a saved precondition model answering for one 7-object scene (benchmarks/relprecond_predict.py)
#   relations-data:  SCENES (default 50,000) pair scenes of each record preset (paper, relations), and 4,000
#                    held-out scenes of each (seed 1)
#   relations-train: the paper-preset encoder on them, EPOCHS (default 2) each, in the variants VARIANTS
#                    (default: paper data; relations data with and without augmentation and support triplets)
#   relations-probe: each variant's held-out table (relembed eval) and its probe on the task files TASKS
#                    (relprecond probe): docs/design/probe.md
#   decision-speed: relation pairs/s, relational cells, make-task and a ResNet-18's step on CUDA
#                    (benchmarks/relprecond_speed.py) on the unstacking task file UNSTACK, the cells on the
#                    relations of the encoder CELL_ENCODER; then the CUDA tests of the stacked trainer
#   make-batches:   make-task of sweeping's paper-preset pools cut to SCENES (default 32) a pool, with 4 and 8
#                    processes and 16 and 64 scenes a batch (benchmarks/relprecond_speed.py; its stepping waits
#                    for the card with 8 processes of 16)
#   worlds:         one physics model of 16 to 1,024 candidates of each task: build (first and fastest) and step seconds
#   make-rounds:    make-task of the whole paper preset (timed), then sweeping's pools cut to SCENES (default
#                    40) a pool with the rounds' shared candidates and without (--round-candidates 0)
#   cnn-cells:      the CNN baselines' paper-scale cells (ResNet-18, ResNet-34, VGG*) on split 345-7 of UNSTACK,
#                    tested on TEST7 (benchmarks/relprecond_speed.py), their steps, and the CUDA tests of the CNNs
#   host-cells:     relprecond reproduce --preset demo on CUDA with its small models' cells on the host, then
#                    all on the card (--no-host-cells), each from nothing
#   relations-unstack: the precondition protocol (benchmarks/relprecond_protocol.py) on the unstacking task
#                    file UNSTACK with each variant's encoder, cells on every host core
set -euo pipefail
export PYTHONUNBUFFERED=1
out=${OUT:-runs/gpu/out}
work=${WORK:-runs/gpu}
data=${DATA:-$work/record.mcap}
mkdir -p "$out" "$work"
case "${1:-card}" in
  card)
    nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv,noheader | tee "$out/card.txt"
    python3 -c "import torch, warp, newton; print('torch', torch.__version__, 'warp', warp.__version__, 'newton', newton.__version__)" \
      | tee -a "$out/card.txt"
    nproc | tee -a "$out/card.txt"
    ;;
  voxels)
    python3 benchmarks/relvox_voxels.py --grid 100 --pairs 20 --batch 256 1024 --scenes 0 | tee "$out/voxels.txt"
    ;;
  record)
    python3 benchmarks/relsim_vs_mujoco.py --device cuda:0 --worlds 8192 --scenes 16384 --workers "$(nproc)" \
      --mujoco-scenes 256 --paths pipeline | tee "$out/record.txt"
    python3 -m relsim record "$data" --scenes 16384 --device cuda:0 --no-progress --force | tee -a "$out/record.txt"
    ;;
  mjwarp)
    python3 benchmarks/relsim_vs_mujoco_warp.py --device cuda:0 --worlds 8192 --actions 2 --json "$out/mjwarp.json" \
      | tee "$out/mjwarp.txt"
    ;;
  paper)
    ( time python3 -m relsim record "$work/paper.mcap" --scenes 100000 --device cuda:0 --no-progress --force ) 2>&1 \
      | tail -6 | tee "$out/paper.txt"
    ( time python3 -m relsim check "$work/paper.mcap" ) 2>&1 | tail -9 | tee -a "$out/paper.txt"
    ;;
  train)
    python3 benchmarks/relembed_train.py --device cuda:0 --data "$data" --variants poolkernel --steps 10 \
      --json "$out/train.json" | tee "$out/train.txt"
    python3 benchmarks/relembed_train.py --device cuda:0 --data "$data" --variants poolkernel,compile --steps 10 \
      --json "$out/train_compile.json" | tee "$out/train_compile.txt"
    ;;
  stem)
    python3 benchmarks/relembed_stem.py --device cuda:0 --kernels --repeats 3 --json "$out/stem.json" | tee "$out/stem.txt"
    ;;
  predict)
    card=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1 | grep -o '[A-Z][0-9]\{2,4\}' | head -1 | tr A-Z a-z)
    python3 benchmarks/relprecond_predict.py --device cuda:0 --encoders cpu-small paper --repeats 20 --throughput-scenes 100 \
      --out "benchmarks/results/relprecond_predict-cuda-$card.md"
    ;;
  relations-data)
    for preset in paper relations; do
      ( time python3 -m relsim record "$work/$preset.mcap" --preset "$preset" --scenes "${SCENES:-50000}" --device cuda:0 \
          --no-progress --force ) 2>&1 | tail -5 | tee "$out/record-$preset.txt"
      python3 -m relsim record "$work/$preset-heldout.mcap" --preset "$preset" --scenes 4000 --seed 1 --device cuda:0 \
        --no-progress --force | tail -1 | tee -a "$out/record-$preset.txt"
    done
    ;;
  relations-train)
    for variant in ${VARIANTS:-paper relations relations-exact relations-nosupport}; do
      case "$variant" in
        paper) flags=(--data "$work/paper.mcap" --augment none) ;;
        relations) flags=(--data "$work/relations.mcap") ;;
        relations-exact) flags=(--data "$work/relations.mcap" --augment none) ;;
        relations-nosupport) flags=(--data "$work/relations.mcap" --support-triplet 0) ;;
        *) echo "unknown variant $variant" >&2; exit 2 ;;
      esac
      ( time python3 -m relembed train --preset paper --epochs "${EPOCHS:-2}" --device cuda:0 --no-progress \
          --out "$work/encoder-$variant" "${flags[@]}" ) 2>&1 | tail -8 | tee "$out/train-$variant.txt"
    done
    ;;
  relations-probe)
    for variant in ${VARIANTS:-paper relations relations-exact relations-nosupport}; do
      python3 -m relembed eval --checkpoint "$work/encoder-$variant/checkpoint.pt" --device cuda:0 \
        --data "$work/paper-heldout.mcap" --json "$out/eval-$variant-paper.json" > "$out/eval-$variant-paper.txt"
      python3 -m relembed eval --checkpoint "$work/encoder-$variant/checkpoint.pt" --device cuda:0 \
        --data "$work/relations-heldout.mcap" --json "$out/eval-$variant-relations.json" > "$out/eval-$variant-relations.txt"
      python3 -m relprecond probe --task ${TASKS:?the task files to probe on} --encoder "$work/encoder-$variant/checkpoint.pt" \
        --device cuda:0 --no-progress --out "$out/probe-$variant.json" | tee "$out/probe-$variant.txt"
    done
    ;;
  decision-speed)
    card=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1 | grep -o '[A-Z][0-9]\{2,4\}' | head -1 | tr A-Z a-z)
    python3 benchmarks/relprecond_speed.py --device cuda:0 --parts pairs cells make --task "${UNSTACK:?the unstacking task file}" \
      --encoder untrained:paper --cell-encoder "${CELL_ENCODER:?the encoder of the cells}" --pair-scenes 100 \
      --trainers stacked --per-round 4 1 --out "$out/relprecond_speed-cuda-$card.md" | tee "$out/relprecond_speed.txt"
    python3 benchmarks/relprecond_speed.py --device cuda:0 --parts cnn-step --repeats 10 \
      --out "$out/relprecond_cnn_step-cuda-$card.md" | tee -a "$out/relprecond_speed.txt"
    python3 -m pytest -q -o addopts="" -p no:cacheprovider tests/relprecond/test_stacked.py | tail -2 | tee -a "$out/relprecond_speed.txt"
    ;;
  make-batches)
    card=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1 | grep -o '[A-Z][0-9]\{2,4\}' | head -1 | tr A-Z a-z)
    python3 -m relprecond make-task sweep --counts 3 --scenes 1 --device cuda:0 --out "$work/warm.mcap" --force --no-progress
    python3 benchmarks/relprecond_speed.py --device cuda:0 --parts make --make-tasks sweep --make-scenes "${SCENES:-32}" \
      --workers 4 8 --make-batch 16 64 --out "$out/relprecond_make-cuda-$card-batches.md" | tee "$out/make-batches.txt"
    ;;
  worlds)
    card=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1 | grep -o '[A-Z][0-9]\{2,4\}' | head -1 | tr A-Z a-z)
    python3 benchmarks/relprecond_speed.py --device cuda:0 --parts worlds --make-tasks sweep unstack cut \
      --worlds 16 64 256 1024 --repeats 2 --out "$out/relprecond_worlds-cuda-$card.md" | tee "$out/worlds.txt"
    ;;
  make-rounds)
    card=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1 | grep -o '[A-Z][0-9]\{2,4\}' | head -1 | tr A-Z a-z)
    # A warm-up of every object count of the preset: on CUDA Newton's solver compiles some kernels for a
    # model's sizes, which the timed run would otherwise pay. One scene a count makes small models only: the
    # kernel a model of many worlds compiles (56 s for 512 unstacking worlds on an H200, docs/design/tasks.md)
    # is not warmed by it.
    for t in cut unstack sweep; do
      counts=$(python3 -c "from relprecond.splits import preset_pools; print(*sorted({p.count for p in preset_pools('$t', 'paper')}))")
      python3 -m relprecond make-task "$t" --counts $counts --scenes 1 --device cuda:0 --out "$work/warm.mcap" --force --no-progress
    done
    ( time python3 -m relprecond make-task --preset paper --out-dir "$work/tasks" --device cuda:0 --no-progress --force ) \
      2>&1 | tail -40 | tee "$out/relprecond_make-cuda-$card-paper.txt"
    for shared in default 0; do
      flags=(); [ "$shared" = 0 ] && flags=(--round-candidates 0)
      python3 benchmarks/relprecond_speed.py --device cuda:0 --parts make --make-tasks sweep --make-scenes "${SCENES:-40}" \
        --workers 8 "${flags[@]}" --out "$out/relprecond_make-cuda-$card-sweep-rounds-$shared.md" | tee -a "$out/make-rounds.txt"
    done
    ;;
  cnn-cells)
    card=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1 | grep -o '[A-Z][0-9]\{2,4\}' | head -1 | tr A-Z a-z)
    python3 -m pytest -q -o addopts="" -p no:cacheprovider tests/relprecond/test_cnn.py | tail -2 | tee "$out/cnn-cells.txt"
    for cnn in resnet18 vgg; do
      python3 benchmarks/relprecond_speed.py --device cuda:0 --parts cnn-step --cnn "$cnn" --repeats 5 \
        --out "$out/relprecond_speed-cuda-$card-cnn-step-$cnn.md" | tee -a "$out/cnn-cells.txt"
    done
    python3 benchmarks/relprecond_speed.py --device cuda:0 --parts cells --task "${UNSTACK:?the unstacking task file}" \
      --split 345-7 --test-task "${TEST7:?the 7-block test file}" --plugins resnet18 resnet34 vgg --trainers stacked \
      --repeats 1 --out "$out/relprecond_speed-cuda-$card-cells-cnn.md" | tee -a "$out/cnn-cells.txt"
    ;;
  host-cells)
    for flag in --host-cells --no-host-cells; do
      rm -rf "$work/demo$flag"
      ( time python3 -m relprecond reproduce --preset demo --device cuda:0 "$flag" --no-progress --out "$work/demo$flag" ) 2>&1 \
        | tail -4 | tee -a "$out/host-cells.txt"
      cat "$work/demo$flag/timings.json" | tee -a "$out/host-cells.txt"
    done
    ;;
  relations-unstack)
    for variant in ${VARIANTS:-paper relations relations-exact relations-nosupport}; do
      python3 benchmarks/relprecond_protocol.py --task "${UNSTACK:?the unstacking task file}" \
        --encoder "$work/encoder-$variant/checkpoint.pt" --device cuda:0 --cell-device cpu \
        --splits 345-7 3457-6 67-4 345-diff --plugins gnn_sparse gnn rn discrete_rel centroid_box \
        --processes "$(nproc)" --out "$out/protocol-$variant" > "$out/protocol-$variant.txt"
      tail -3 "$out/protocol-$variant.txt"
    done
    ;;
  *)
    echo "unknown part '$1': card, voxels, record, mjwarp, paper, train, stem, predict, relations-data," \
      "relations-train, relations-probe, decision-speed, make-batches, cnn-cells, host-cells or relations-unstack" >&2
    exit 2
    ;;
esac
