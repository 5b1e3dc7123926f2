#!/usr/bin/env bash
# Superseded by tools/gpu_session8.sh (kept: docs/benchmarks.md records the session-6 runs made with it).
# The GPU plan (one device call; docs/STATUS.md): continue objects4 (`synthetic`, 4 pairs per step,
# SPEC's lr 1e-4; carried as .whl/state/objects4.pth) and start scenes7 (`synthetic-scenes`, the
# session-7 rooms plus 25 % crops of the real fragments in .whl/data/crops - redkitchen 21 and 34,
# so that pairs 0-5 and 0-4 stay unseen -, 4 pairs per step, lr 1e-4) from scratch (scenes-lr1e4,
# on the session-6 rooms, collapsed by step 60). Runs
# continue from runs/ on a warm machine, from .whl/state/<run>.pth on a fresh one (whichever is
# further on). First call on a machine: the CUDA quick tests and a throughput sweep of one
# process with the whole batch vs 4 ranks sharing the GPU (SKIP_SWEEP=1 skips it; RANKS=N
# forces the rank count); each run takes the faster (the stored pairs per step are split over
# the ranks either way).
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/out}
export TRAIN_SECONDS=${TRAIN_SECONDS:-300} WORKERS=${WORKERS:-12}
# ranks per preset: the faster of "one process, whole batch" and "4 ranks" in this machine's sweep
# (a case that failed counts as 0 pairs/s); without a sweep, 4 ranks (SKIP_SWEEP: shown to work)
pick() {  # preset -> ranks
  python3 - "$OUT/sweep.txt" "$1" <<'PY'
import re, sys
path, preset = sys.argv[1:]
rate = {}
try:
    for line in open(path):
        m = re.match(r"(\w+)_r(\d)b\d+: rc (\d+), ([0-9.]+)? ?", line)
        if m and m.group(1) == preset:  # a failed case counts as 0 pairs/s
            rate[int(m.group(2))] = float(m.group(4)) if m.group(3) == "0" and m.group(4) else 0.0
except OSError:
    pass
if not any(rate.values()):  # no sweep ran: 4 ranks; it ran but no case of this preset trained: 1
    import os
    print(1 if os.path.exists(path) else 4, end="")
    sys.exit()
print(4 if rate.get(4, 0.0) >= rate.get(1, 0.0) else 1, end="")
PY
}
if [ -z "${SKIP_SWEEP:-}" ] && [ ! -f runs/objects4/last.pth ]; then
  SWEEP_SECONDS=${SWEEP_SECONDS:-25} bash tools/gpu_run.sh setup quicktests sweep
else  # a follow-up chunk: the quick tests ran on this machine's first call
  bash tools/gpu_run.sh setup
fi
if [ -n "${RANKS:-}" ]; then ro=$RANKS; rs=$RANKS                 # given (e.g. a short call without a sweep)
elif [ -f runs/ranks.txt ]; then read -r ro rs < runs/ranks.txt  # this machine's earlier choice
else ro=$(pick objects); rs=$(pick scenes); mkdir -p runs; echo "$ro $rs" > runs/ranks.txt; fi
SCENES_RUN=${SCENES_RUN:-scenes7}
echo "ranks: objects4 $ro, $SCENES_RUN $rs"
OBJECTS_RUN=objects4 OBJECTS_RANKS=$ro SCENES_RUN=$SCENES_RUN SCENES_RANKS=$rs \
OBJECTS_ARGS="--batch-size $((4 / ro)) train.grad_clip=10 train.iterations_per_epoch=1000 train.val_max_pairs=48 backbone.neighbor_limits=[13,23,33]" \
SCENES_ARGS="--batch-size $((4 / rs)) train.grad_clip=10 train.iterations_per_epoch=500 train.val_max_pairs=24 backbone.neighbor_limits=[34,31,32,33] data.fragment_crops=$PWD/.whl/data/crops" \
  bash tools/gpu_run.sh both pack
