#!/usr/bin/env bash
# Is either lift more robust on other rigs (docs/rigs.md, "The projection lift")? Trains the Simple-BEV-style
# projection lift and the gaussian lift of the default model's first stage (`ground_pixel`: --depth-init ground
# --scale-mode pixel) with docs/ablation.md's protocol (tiny preset, 4000 steps from scratch, peak lr 1e-3,
# batch 2, seed 0, the default model's train / val splits), the two side by side at 1 torch thread each, then
# measures both on every rig of docs/rigs.md (torch evaluation of last.pt; the projection lift has no export).
# Resumable: finished rows are kept, a stopped one resumes from its last.pt (every 500 steps) bit for bit, and
# a row already measured is not measured again; run the same command to continue. ~2 h (gaussian) and
# ~3.5 h (projection) on 2 AVX2-only cores in float32.
#   nohup bash scripts/rig_lifts.sh > build/rig_lifts.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/.."
WORK="${WORK:-build/ablation}"
export TRAIN="${TRAIN:-build/default_model/train}" VAL="${VAL:-build/default_model/val}"
[ -f "$TRAIN/calib.json" ] || gbev synth --out "$TRAIN" --frames 800 --seed 1 --workers 1 --overwrite
[ -f "$VAL/calib.json" ] || gbev synth --out "$VAL" --frames 60 --seed 1000 --workers 1 --overwrite
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
pids=()
for row in ground_pixel projection; do
  WORK="$WORK" ROWS="$row" SEEDS=0 THREADS=1 TABLE=0 bash scripts/ablation.sh &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done
for row in ground_pixel projection; do
  run="$WORK/runs/$row-seed0"
  if ! python scripts/run_finished.py "$run"; then
    echo "$run: stopped before the end of its schedule; run this script again to continue" >&2
    exit 0
  fi
  flags=$([ "$row" = projection ] && echo "--lift projection" || echo "--depth-init ground --scale-mode pixel")
  python scripts/rig_transfer.py --model "$run/last.pt" --label "lift $row, 4000 steps" --section ablation \
    --extra "{\"steps\": 4000, \"lr\": 0.001, \"flags\": \"$flags\", \"init\": null, \"train\": \"bash scripts/rig_lifts.sh\"}"
done
