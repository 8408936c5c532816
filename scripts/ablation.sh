#!/usr/bin/env bash
# The lift comparison and the Table-4 ablations of docs/ablation.md: every row trains the tiny preset
# on the same synthetic split (800 frames, seed 1) with the same steps, batch, schedule and seed(s),
# and is evaluated on the same validation split (60 frames, seed 1000, never trained on).
#   STEPS=4000 SEEDS="0 1" ROWS="gaussian projection" bash scripts/ablation.sh
# Rows: gaussian (the model as shipped), projection (Simple-BEV-style lift), no_early (no early
# supervision), no_depth (no depth loss), no_offset (no 3D offset), no_rotation (identity rotation);
# the gaussian lift's levers (docs/ablation.md, "Levers"): ground (--depth-init ground), pixel_scale
# (--scale-mode pixel), ground_pixel (both), ground_pixel_k3 (both, 3 gaussians per pixel), true_depth (ground_pixel with the ground-truth depth where known: a probe), ground_pixel_teacher
# (ground_pixel with depth teacher forcing to step 1000, --depth-teacher 1000), wide_heads (--head-hidden 64, the tiny preset's is 32),
# ground_pixel_wide (ground_pixel with --head-hidden 64).
# STOP_AFTER=N stops every row at step N of its STEPS-step schedule (checkpointed); running again
# without it (or with a larger one) resumes the rows to the end, so a probe of the first N steps is the
# start of the full row. FRAME_CACHE=dir decodes each training image once (the same samples). GBEV names the gbev command to run (default: gbev).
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
STOP_AFTER="${STOP_AFTER:-}"
GBEV="${GBEV:-gbev}"
FRAME_CACHE="${FRAME_CACHE:-}"  # a directory: decode each training JPEG once (gbev train --frame-cache), same samples
TRAIN="${TRAIN:-$WORK/train}"
VAL="${VAL:-$WORK/val}"
mkdir -p "$WORK"
[ -f "$TRAIN/calib.json" ] || $GBEV synth --out "$TRAIN" --frames 800 --seed 1 --workers 2 --overwrite
[ -f "$VAL/calib.json" ] || $GBEV synth --out "$VAL" --frames 60 --seed 1000 --workers 2 --overwrite
flags() {
  case "$1" in
    gaussian) echo "" ;;
    projection) echo "--lift projection" ;;
    no_early) echo "--no-early-supervision" ;;
    no_depth) echo "--no-depth-supervision" ;;
    no_offset) echo "--no-offset-head" ;;
    no_rotation) echo "--no-rotation-head" ;;
    ground) echo "--depth-init ground" ;;
    pixel_scale) echo "--scale-mode pixel" ;;
    ground_pixel) echo "--depth-init ground --scale-mode pixel" ;;
    ground_pixel_k3) echo "--depth-init ground --scale-mode pixel --gaussians-per-pixel 3" ;;
    true_depth) echo "--depth-init ground --scale-mode pixel --true-depth" ;;  # a probe: ground-truth depth where known
    ground_pixel_teacher) echo "--depth-init ground --scale-mode pixel --depth-teacher 1000" ;;  # true depth for a share falling to 0 at step 1000
    wide_heads) echo "--head-hidden 64" ;;
    ground_pixel_wide) echo "--depth-init ground --scale-mode pixel --head-hidden 64" ;;
    *) echo "unknown row '$1'" >&2; exit 2 ;;
  esac
}
finished() { python scripts/run_finished.py "$1"; }  # at the end of its schedule (not a --stop-after stop)
for seed in $SEEDS; do
  for row in $ROWS; do
    out="$WORK/runs/$row-seed$seed"
    if finished "$out"; then continue; fi
    # a row stopped part-way (a session ended) continues from its last checkpoint, bit for bit
    if [ -f "$out/last.pt" ]; then start=--resume; else start=--overwrite; fi
    stop=(); [ -n "$STOP_AFTER" ] && stop=(--stop-after "$STOP_AFTER")
    cache=(); [ -n "$FRAME_CACHE" ] && cache=(--frame-cache "$FRAME_CACHE")
    # shellcheck disable=SC2046
    $GBEV train --data "$TRAIN" --val-data "$VAL" --preset tiny --out "$out" "$start" \
      --steps "$STEPS" --batch-size 2 --lr 1e-3 --threads "$THREADS" --workers 1 --seed "$seed" \
      --val-every 500 --log-every 20 --autocast "$PRECISION" --no-progress "${stop[@]}" "${cache[@]}" $(flags "$row")
  done
done
if [ "$TABLE" = 1 ]; then python scripts/ablation_table.py --runs "$WORK/runs" --val-data "$VAL"; fi
