#!/usr/bin/env bash
# Session 8's GPU plan (one H100; docs/STATUS.md): settle why scene runs collapse on the GPU while
# the objects run continues.
#   objects4      continues from .whl/state/objects4.pth, else the bundled oaaformer/weights/objects.pth
#   scenes8-bf16  synthetic-scenes from scratch as session 6's collapsed run (bf16 autocast, lr 1e-4,
#                 4 pairs per step), on the v2 rooms plus 25 % crops of the real fragments in
#                 .whl/data/crops (redkitchen 21 and 34 only: real pairs 0-5 and 0-4 stay unseen)
#   scenes8-fp32  the same in float32 (train.amp=false)
#   scenes8-warm  the same in bf16 with the preset's linear warm-up from 1e-5 over 100 steps
#   scenes8-warmfp32  the warm-up in float32
# (on the CPU, a warm-up keeps the objects preset alive at a peak lr of 4e-4 that collapses it
# within 10 steps without one; docs/benchmarks.md, session 8)
# All side by side on the one GPU; `coarse_spread` is logged every LOG_EVERY steps. A call on a warm
# machine continues every run from runs/ (ARMS= picks the scene runs to go on with). Only objects4
# exports its weights unless EXPORT_SCENES=1 (the device returns at most 8 files).
#   first call:   bash tools/gpu_session8.sh
#   later calls:  ARMS="scenes8-warm" EXPORT_SCENES=1 TRAIN_SECONDS=500 bash tools/gpu_session8.sh
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
export TRAIN_SECONDS=${TRAIN_SECONDS:-400} LOG_EVERY=${LOG_EVERY:-5}
set --                     # source the stage functions only (no stage arguments)
source tools/gpu_run.sh
[ "${DEVICE:-cuda}" = cpu ] || setup   # DEVICE=cpu: a dry run here with the installed package
ARMS=${ARMS:-"scenes8-warm scenes8-warmfp32"}
# RANKS=N: every run as N torchrun ranks sharing the GPU (session 6: 4 ranks beat one process for
# these host-bound steps); the 4 pairs per step are split over them
RANKS=${RANKS:-1}
common="--batch-size $(( 4 / RANKS )) train.grad_clip=10 train.iterations_per_epoch=500 train.val_max_pairs=24
  backbone.neighbor_limits=[34,31,32,33] data.fragment_crops=$PWD/.whl/data/crops"
arm_args() {  # the preset's schedule has the warm-up; the -bf16 / -fp32 arms switch it off
  case "$1" in
    *-fp32) echo "$common train.amp=false train.warmup_steps=0" ;;
    *-bf16) echo "$common train.warmup_steps=0" ;;
    *-warmfp32) echo "$common train.amp=false" ;;
    *) echo "$common" ;;
  esac
}
[ -n "${EXPORT_SCENES:-}" ] || export NO_EXPORT="$ARMS"
# OBJECTS=0: the scene arms alone (e.g. while the objects run goes on elsewhere)
objects_run=$([ "${OBJECTS:-1}" = 0 ] || echo objects4)
runs=$(( RANKS * $(wc -w <<< "$objects_run $ARMS") ))
w=$(( ${WORKERS:-13} / runs )); [ "$w" -lt 2 ] && w=2
log "runs: $objects_run $ARMS, $w workers each, $TRAIN_SECONDS s"
[ -z "$objects_run" ] || train objects4 "$w" "" "$RANKS" > "$OUT/objects4_stdout.txt" 2>&1 &
for arm in $ARMS; do
  train "$arm" "$w" "$(arm_args "$arm")" "$RANKS" > "$OUT/${arm}_stdout.txt" 2>&1 &
done
wait
for run in $objects_run $ARMS; do  # step, losses and spread at a few points of each run
  python3 - "runs/$run/history.jsonl" "$run" <<'PY'
import json, sys
path, name = sys.argv[1:]
rows = [r for r in map(json.loads, open(path)) if "coarse_spread" in r]
if not rows:
    print(name, "no rows"); sys.exit()
pick = rows[:: max(1, len(rows) // 8)] + rows[-1:]
print(name, " | ".join(f"{r['step']}: c {r.get('coarse', 0):.3f} f {r.get('fine', 0):.2f} "
                      f"o {r.get('overlap', 0):.3f} s {r['coarse_spread']:.4f}" for r in pick))
PY
done
run_stage pack
log done
