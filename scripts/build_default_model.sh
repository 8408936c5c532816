#!/usr/bin/env bash
# Regenerate the synthetic data, train the default model v2 in stages and ship it
# (runtime/default_model/ + docs/model-card.md). The lift: the gaussian lift with its depth
# started on the ground plane and its footprints tied to the pixel (--depth-init ground --scale-mode pixel,
# docs/ablation.md); the projection lift has no export, so the shipped model is a gaussian one.
#   stage 1: 4000 steps from scratch, one-cycle peak lr 1e-3, pedestrian BCE weight 10 (the preset's): the
#            ablation protocol's `ground_pixel` row, so STAGE1_FROM=build/ablation/runs/ground_pixel-seed0
#            adopts that finished run instead of training it again (scripts/adopt_run.py checks the recipe);
#   stage 2: 6000 steps fine-tuning from stage 1's last.pt (weights and learned loss weights), peak lr
#            5e-4, pedestrian weight 30 (docs/training.md, "Pedestrians").
#   stage 3: 1500 steps fine-tuning from stage 2's weights as v2 shipped them (float16, no loss weights), peak
#            lr 2e-4, with the rig augmentation that paid in docs/rigs.md's ablation (focal +-20 %, principal
#            point +-15 %): the ablation's `intrinsic` row, so STAGE3_FROM=build/rig_ablation/runs/intrinsic
#            adopts that finished run (its init was runtime/default_model/model.pt of v2: those very weights).
# Every stage passes the lift flags: `gbev train --init` refuses a checkpoint whose gaussians decode otherwise.
# PRECISION=auto (the default) takes bf16 only where it is native and fp32 elsewhere: on an AVX2-only CPU
# emulated bf16 is ~8x slower than fp32 (docs/training.md). STEPS1 / STEPS2 shorten a trial, THREADS sets
# torch's threads (2).
# Then the card's rig table (docs/rigs.md's rigs, scripts/model_card_rigs.py), run here last.
# Then rebuild its INT8 twin (and the card's INT8 section): bash scripts/build_default_model_int8.sh
# Needs the training extras: pip install torch==2.13.0 && pip install -e ".[train,fast]"
set -euo pipefail
cd "$(dirname "$0")/.."
WORK="${WORK:-build/default_model}"
PRECISION="${PRECISION:-auto}"
STEPS1="${STEPS1:-4000}"
STEPS2="${STEPS2:-6000}"
THREADS="${THREADS:-2}"
STAGE1_FROM="${STAGE1_FROM:-}"
STAGE3_FROM="${STAGE3_FROM:-}"
STEPS3="${STEPS3:-1500}"
RIG_AUGMENT=(--rig-focal 0.2 --rig-principal 0.15)  # docs/rigs.md: what paid; turns, shifts and dropout did not
# Resumable, stage by stage: a stage whose metrics.jsonl ends at its schedule's last step is kept, one stopped
# part-way (a session ended, or STOP_AFTER=N stopped it at step N) resumes from its last.pt bit for bit, and the
# next stage starts only when the one before has finished. To continue a build, run the same command again;
# to start over, remove $WORK/v2-stage*.
STOP_AFTER="${STOP_AFTER:-}"
# the lift above as ModelConfig fields, stated once: the stages get it as gbev train flags (field depth_init is
# flag --depth-init) and adopt_run.py checks an adopted run's config_overrides against it
LIFT_CONFIG='{"depth_init": "ground", "scale_mode": "pixel"}'
read -ra LIFT <<< "$(python -c 'import json, sys
print(" ".join("--" + k.replace("_", "-") + " " + str(v) for k, v in json.loads(sys.argv[1]).items()))' "$LIFT_CONFIG")"
mkdir -p "$WORK"
[ -f "$WORK/train/calib.json" ] || gbev synth --out "$WORK/train" --frames 800 --seed 1 --workers 2 --overwrite
[ -f "$WORK/val/calib.json" ] || gbev synth --out "$WORK/val" --frames 60 --seed 1000 --workers 2 --overwrite
COMMON=(--data "$WORK/train" --val-data "$WORK/val" --preset tiny --batch-size 2 --threads "$THREADS"
  --workers 1 --seed 0 --val-every 500 --log-every 20 --autocast "$PRECISION" "${LIFT[@]}")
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
S1="$WORK/v2-stage1"
S2="$WORK/v2-stage2"
if [ -n "$STAGE1_FROM" ] && [ ! -e "$S1" ]; then
  python scripts/adopt_run.py "$STAGE1_FROM" "$S1" --expect "{\"preset\": \"tiny\", \"steps\": $STEPS1,
    \"batch_size\": 2, \"lr\": 0.001, \"seed\": 0, \"init\": null, \"augment\": true, \"data\": \"$WORK/train\",
    \"config_overrides\": $LIFT_CONFIG}"
fi
stage "$S1" --steps "$STEPS1" --lr 1e-3
stage "$S2" --steps "$STEPS2" --lr 5e-4 --init "$S1/last.pt" --pos-weight 2.13,30,2.13,2.13
S3="$WORK/v2-stage3"
W2="$WORK/v2-stage2-weights.pt"  # what v2 shipped as model.pt, and the rig ablation started from
[ -f "$W2" ] || python scripts/ship_default_model.py --slim "$S2" "$W2"
if [ -n "$STAGE3_FROM" ] && [ ! -e "$S3" ]; then
  python scripts/adopt_run.py "$STAGE3_FROM" "$S3" --expect "{\"preset\": \"tiny\", \"steps\": $STEPS3,
    \"batch_size\": 2, \"lr\": 0.0002, \"seed\": 0, \"augment\": true, \"data\": \"$WORK/train\",
    \"rig_augment\": {\"focal\": 0.2, \"principal\": 0.15}, \"config_overrides\": {\"depth_init\": \"ground\",
    \"scale_mode\": \"pixel\", \"pos_weight\": [2.13, 30.0, 2.13, 2.13]}}"
fi
stage "$S3" --steps "$STEPS3" --lr 2e-4 --init "$W2" --pos-weight 2.13,30,2.13,2.13 "${RIG_AUGMENT[@]}"
python scripts/ship_default_model.py --run "$S1" --run "$S2" --run "$S3" --train-data "$WORK/train" \
  --val-data "$WORK/val"
# the card's per-rig table: the shipped model on every rig of docs/rigs.md (splits under build/rigs/)
python scripts/rig_transfer.py --probes
python scripts/model_card_rigs.py
