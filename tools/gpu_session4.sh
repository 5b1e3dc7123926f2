#!/usr/bin/env bash
# The GPU plan from session 4 on (one device call; docs/STATUS.md). First time: measure training
# throughput for one process vs 4 ranks sharing the GPU, then train. With 4 working ranks the runs
# move to larger effective batches as new runs fine-tuned from the session-3 weights (objects2:
# 4 ranks x 4 pairs, scenes2: 4 ranks x 1 pair); otherwise the session-3 runs continue unchanged.
# Once objects2 exists (runs/ on a warm machine, .whl/state/ on a fresh one) it just continues.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/out}
export TRAIN_SECONDS=${TRAIN_SECONDS:-300} WORKERS=${WORKERS:-12}
four_ranks() {
  OBJECTS_RUN=objects2 OBJECTS_RANKS=4 SCENES_RUN=scenes2 SCENES_RANKS=4 \
  OBJECTS_ARGS="--batch-size 4 --init-weights .whl/state/objects.pth train.lr=4e-4 train.grad_clip=10 train.iterations_per_epoch=1000 train.val_max_pairs=48 backbone.neighbor_limits=[13,23,33]" \
  SCENES_ARGS="--batch-size 1 --init-weights .whl/state/scenes.pth train.lr=3e-4 train.grad_clip=10 train.iterations_per_epoch=500 train.val_max_pairs=24 backbone.neighbor_limits=[33,30,32,33]" \
    bash tools/gpu_run.sh both pack
}
if [ -f .whl/state/objects2.pth ] || [ -f runs/objects2/last.pth ]; then
  bash tools/gpu_run.sh setup quicktests && four_ranks
  exit
fi
SWEEP_SECONDS=${SWEEP_SECONDS:-25} bash tools/gpu_run.sh setup quicktests sweep
if grep -q "^objects_r4b4: rc 0, [0-9]" "$OUT/sweep.txt" 2>/dev/null; then
  four_ranks
else
  echo "4 ranks did not train: the session-3 runs continue in one process each"
  bash tools/gpu_run.sh both pack
fi
