#!/usr/bin/env bash
# The lift comparison and the Table-4 ablations of docs/ablation.md: every row trains the tiny preset
# on the same synthetic split (800 frames, seed 1) with the same steps, batch, schedule and seed(s),
# and is evaluated on the same validation split (60 frames, seed 1000, never trained on).
#   STEPS=4000 SEEDS="0 1" ROWS="gaussian projection" bash scripts/ablation.sh
# Rows: gaussian (the model as shipped), projection (Simple-BEV-style lift), no_early (no early
# supervision), no_depth (no depth loss), no_offset (no 3D offset), no_rotation (identity rotation).
# TRAIN / VAL point at existing splits instead (e.g. build/default_model/{train,val}, made by
# scripts/build_default_model.sh with the same seeds and sizes). A finished run (its metrics.jsonl
# has the final line) is kept and a part-way one resumes from its last.pt (checkpointed every 500
# steps), so an interrupted sweep goes on by running the same command again. Each 4000-step gaussian
# row is ~50 min on 2 CPU cores (bf16, compiled compositing), each projection row ~110 min.
# PRECISION=auto (the default) is bf16 where it is native, else fp32 (emulated bf16 is ~8x slower on an
# AVX2-only CPU); the rows of docs/ablation.md ran in bf16 on an AMX Xeon, PRECISION=bf16 forces it.
# Needs the training extras: pip install torch==2.13.0 && pip install -e ".[train,fast]"
set -euo pipefail
cd "$(dirname "$0")/.."
WORK="${WORK:-build/ablation}"
STEPS="${STEPS:-4000}"
SEEDS="${SEEDS:-0 1}"
ROWS="${ROWS:-gaussian projection no_early no_depth no_offset no_rotation}"
THREADS="${THREADS:-2}"
PRECISION="${PRECISION:-auto}"
TABLE="${TABLE:-1}"  # TABLE=0 skips the closing table, e.g. for two sweeps side by side at THREADS=1
TRAIN="${TRAIN:-$WORK/train}"
VAL="${VAL:-$WORK/val}"
mkdir -p "$WORK"
[ -f "$TRAIN/calib.json" ] || gbev synth --out "$TRAIN" --frames 800 --seed 1 --workers 2 --overwrite
[ -f "$VAL/calib.json" ] || gbev synth --out "$VAL" --frames 60 --seed 1000 --workers 2 --overwrite
flags() {
  case "$1" in
    gaussian) echo "" ;;
    projection) echo "--lift projection" ;;
    no_early) echo "--no-early-supervision" ;;
    no_depth) echo "--no-depth-supervision" ;;
    no_offset) echo "--no-offset-head" ;;
    no_rotation) echo "--no-rotation-head" ;;
    *) echo "unknown row '$1'" >&2; exit 2 ;;
  esac
}
for seed in $SEEDS; do
  for row in $ROWS; do
    out="$WORK/runs/$row-seed$seed"
    if [ -f "$out/metrics.jsonl" ] && grep -q '"final"' "$out/metrics.jsonl"; then continue; fi
    # a row stopped part-way (a session ended) continues from its last checkpoint, bit for bit
    if [ -f "$out/last.pt" ]; then start=--resume; else start=--overwrite; fi
    # shellcheck disable=SC2046
    gbev train --data "$TRAIN" --val-data "$VAL" --preset tiny --out "$out" "$start" \
      --steps "$STEPS" --batch-size 2 --lr 1e-3 --threads "$THREADS" --workers 1 --seed "$seed" \
      --val-every 500 --log-every 20 --precision "$PRECISION" --no-progress $(flags "$row")
  done
done
if [ "$TABLE" = 1 ]; then python scripts/ablation_table.py --runs "$WORK/runs" --val-data "$VAL"; fi
