#!/usr/bin/env bash
# The GPU plan from session 4 on (one device call; docs/STATUS.md): the runs objects2 (`synthetic`,
# 16 pairs per step) and scenes2 (`synthetic-scenes`, 4 pairs per step), fine-tuned from the
# session-3 weights at their first chunk and continued after that (runs/ on a warm machine,
# .whl/state/<run>.pth on a fresh one, whichever machine trained them last: CPU chunks of objects2
# continue the same run). First call on a machine: the CUDA quick tests and a throughput sweep of one
# process vs 4 ranks sharing the GPU (SKIP_SWEEP=1 skips it once a sweep has shown 4 ranks work);
# the runs use 4 ranks each where the sweep's 4-rank case trained, else one process each (the
# stored pairs per step are split over the ranks either way).
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/out}
export TRAIN_SECONDS=${TRAIN_SECONDS:-300} WORKERS=${WORKERS:-12}
ranks=4
if [ -z "${SKIP_SWEEP:-}" ] && [ ! -f runs/objects2/last.pth ]; then
  SWEEP_SECONDS=${SWEEP_SECONDS:-25} bash tools/gpu_run.sh setup quicktests sweep
  grep -q "^objects_r4b4: rc 0, [0-9]" "$OUT/sweep.txt" 2>/dev/null || {
    echo "4 ranks did not train: one process per run"; ranks=1; }
else
  bash tools/gpu_run.sh setup quicktests
fi
OBJECTS_RUN=objects2 OBJECTS_RANKS=$ranks SCENES_RUN=scenes2 SCENES_RANKS=$ranks \
OBJECTS_ARGS="--batch-size $((16 / ranks)) --init-weights .whl/state/objects.pth train.lr=4e-4 train.grad_clip=10 train.iterations_per_epoch=1000 train.val_max_pairs=48 backbone.neighbor_limits=[13,23,33]" \
SCENES_ARGS="--batch-size $((4 / ranks)) --init-weights .whl/state/scenes.pth train.lr=3e-4 train.grad_clip=10 train.iterations_per_epoch=500 train.val_max_pairs=24 backbone.neighbor_limits=[33,30,32,33]" \
  bash tools/gpu_run.sh both pack
