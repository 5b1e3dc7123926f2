#!/usr/bin/env bash
# Session 14's GPU plan (docs/STATUS.md): issue 7's equal-budget comparison at the paper's width.
# The full `synthetic` preset (OAAFormer) and its all-modules-off GeoTransformer configuration,
# both from scratch, side by side on the one GPU, with the same data stream, seed, schedule and
# pairs per step (4, split over RANKS ranks); only the three switches differ. MAX_STEPS gives both
# the same number of optimiser steps: the faster GeoTr arm stops there and waits for the other.
# OBJECTS_ALL=1 also fine-tunes the bundled objects weights on both crop settings
# (data.train_overlap=all: p_keep ~ U[0.5, 0.7]; SPEC D19 trains on 0.7 only) as run objects14-all,
# for the synthetic-lo target (validated on lo pairs); MAX_STEPS does not apply to it.
#   first call:   bash tools/gpu_session14.sh
#   later calls:  MAX_STEPS=N TRAIN_SECONDS=480 bash tools/gpu_session14.sh   (continue from runs/)
# ABL_PREFIX=ablc continues the CPU arms runs/ablc-{full,geotr} instead (session 15): their fp16
# states travel as .whl/state/ablc-{full,geotr}.pth and resume with their stored configs.
set -uo pipefail
cd "$(dirname "$0")/.."
export TRAIN_SECONDS=${TRAIN_SECONDS:-400} LOG_EVERY=${LOG_EVERY:-10}
set --                     # source the stage functions only (no stage arguments)
source tools/gpu_run.sh
[ "${DEVICE:-cuda}" = cpu ] || setup   # DEVICE=cpu: a dry run here with the installed package
RANKS=${RANKS:-4}
common="--batch-size $(( 4 / RANKS )) train.grad_clip=10 train.iterations_per_epoch=250 train.val_max_pairs=32
  backbone.neighbor_limits=[13,23,33]"
geotr_off="model.soft_matching=false model.overlap_detection=false model.linear_transformer=false"
prefix=${ABL_PREFIX:-ablw}
# ABLATION=0: the objects14-all fine-tune alone
abl=$([ "${ABLATION:-1}" = 0 ] || echo "$prefix-full $prefix-geotr")
objects_all=$([ "${OBJECTS_ALL:-0}" = 1 ] && echo objects14-all)
arms=$(wc -w <<< "$abl $objects_all")
w=$(( ${WORKERS:-14} / (arms * RANKS) )); [ "$w" -lt 1 ] && w=1
log "arms $abl $objects_all, $RANKS ranks x $w workers each, $TRAIN_SECONDS s, max steps ${MAX_STEPS:-none}"
if [ -n "$abl" ]; then
  train "$prefix-full" "$w" "$common" "$RANKS" > "$OUT/$prefix-full_stdout.txt" 2>&1 &
  train "$prefix-geotr" "$w" "$common $geotr_off" "$RANKS" > "$OUT/$prefix-geotr_stdout.txt" 2>&1 &
fi
if [ -n "$objects_all" ]; then
  MAX_STEPS= train objects14-all "$w" "--init-weights oaaformer/weights/objects.pth $common data.train_overlap=all data.overlap=lo" \
    "$RANKS" > "$OUT/objects14-all_stdout.txt" 2>&1 &
fi
wait
for run in $abl $objects_all; do  # last step and the validation rows of each arm
  python3 - "runs/$run/history.jsonl" "$run" <<'PY'
import json, sys
path, name = sys.argv[1:]
rows = [json.loads(l) for l in open(path)]
train = [r for r in rows if r["tag"] == "train"]
val = [r for r in rows if r["tag"] == "val"]
last = train[-1] if train else {}
print(name, "last step", last.get("step"), "pairs/s", round(last.get("pairs_per_s", 0), 2))
for r in val:
    print(name, "val", {k: r[k] for k in ("step", "epoch", "RR", "IR", "FMR") if k in r})
PY
done
run_stage pack
log done
