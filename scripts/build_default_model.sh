#!/usr/bin/env bash
# Regenerate the synthetic data, train the tiny preset from scratch in two stages and ship it as the
# default model (runtime/default_model/ + docs/model-card.md):
#   stage 1: 4000 steps from scratch, one-cycle peak lr 1e-3, pedestrian BCE weight 10 (the preset's);
#   stage 2: 6000 steps fine-tuning from stage 1's last.pt (weights and learned loss weights), peak lr
#            5e-4, pedestrian weight 30 (docs/training.md, "Pedestrians").
# About 150 minutes on a 2-core CPU with bfloat16 autocast (AVX-512-BF16 / AMX) and the [fast] extra's
# compiled compositing. PRECISION=auto (the default) takes bf16 only where it is native and fp32
# elsewhere: on an AVX2-only CPU emulated bf16 is ~8x slower than fp32 (docs/training.md). The shipped
# model was trained in bf16; PRECISION=bf16 forces it. STEPS1 / STEPS2 shorten a trial.
# Then rebuild its INT8 twin (and the card's INT8 section): bash scripts/build_default_model_int8.sh
# Needs the training extras: pip install torch==2.13.0 && pip install -e ".[train,fast]"
set -euo pipefail
cd "$(dirname "$0")/.."
WORK="${WORK:-build/default_model}"
PRECISION="${PRECISION:-auto}"
STEPS1="${STEPS1:-4000}"
STEPS2="${STEPS2:-6000}"
# Resumable, stage by stage: a stage whose metrics.jsonl ends at its schedule's last step is kept, one stopped
# part-way (a session ended, or STOP_AFTER=N stopped it at step N) resumes from its last.pt bit for bit, and the
# next stage starts only when the one before has finished. To continue a build, run the same command again;
# to start over, remove $WORK.
STOP_AFTER="${STOP_AFTER:-}"
mkdir -p "$WORK"
[ -f "$WORK/train/calib.json" ] || gbev synth --out "$WORK/train" --frames 800 --seed 1 --workers 2 --overwrite
[ -f "$WORK/val/calib.json" ] || gbev synth --out "$WORK/val" --frames 60 --seed 1000 --workers 2 --overwrite
COMMON=(--data "$WORK/train" --val-data "$WORK/val" --preset tiny --batch-size 2 --threads 2
  --workers 1 --seed 0 --val-every 500 --log-every 20 --precision "$PRECISION")
finished() { python scripts/run_finished.py "$1"; }  # at the end of its schedule (not a --stop-after stop)
stage() {  # stage OUT ARGS...: train OUT to the end of its schedule, resuming where it stopped
  local out="$1"; shift
  if finished "$out"; then echo "$out: finished, kept"; return 0; fi
  local start=--overwrite stop=()
  [ -f "$out/last.pt" ] && start=--resume
  [ -n "$STOP_AFTER" ] && stop=(--stop-after "$STOP_AFTER")
  gbev train "${COMMON[@]}" --out "$out" "$start" "${stop[@]}" "$@"
  if ! finished "$out"; then
    echo "$out: stopped before the end of its schedule; run this script again to continue" >&2
    exit 0
  fi
}
stage "$WORK/run" --steps "$STEPS1" --lr 1e-3
stage "$WORK/run2" --steps "$STEPS2" --lr 5e-4 --init "$WORK/run/last.pt" --pos-weight 2.13,30,2.13,2.13
python scripts/ship_default_model.py --run "$WORK/run" --run "$WORK/run2" --train-data "$WORK/train" --val-data "$WORK/val"
