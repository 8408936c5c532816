#!/usr/bin/env bash
# Which rig augmentation buys what: fine-tune the shipped model with and without each
# augmentation, from the same init, on the same data, for the same steps, and measure every variant on
# every rig of docs/rigs.md (the validation splits of scripts/rig_transfer.py, torch evaluation of last.pt).
#   init:     default model v2's weights (its runtime/default_model/model.pt, the model shipped when the ablation
#             ran, taken from git: V2_COMMIT; its loss weights start at 0, for all alike)
#   data:     the default model's training split (default rig, seed 1, 800 frames: build_default_model.sh's)
#   recipe:   the shipped model's second stage (lift flags, pedestrian weight 30), STEPS steps at peak lr LR
#   variants: control (no rig augmentation), all, and each part alone: dropout, extrinsic, intrinsic
# Resumable: a finished variant is kept (and evaluated once; one whose records are in docs/rigs.json is kept
# even when its run dir is gone), a stopped one resumes from its last.pt bit for bit; run the same command
# again to continue. Results: docs/rigs.json ("ablation") and docs/rigs.md.
#   nohup bash scripts/rig_ablation.sh > build/rig_ablation.log 2>&1 &
# STEPS, LR, THREADS (torch threads, 1: the machine is shared), VARIANTS (a subset, in order), STOP_AFTER.
set -euo pipefail
cd "$(dirname "$0")/.."
WORK="${WORK:-build/rig_ablation}"
DATA="${DATA:-build/default_model/train}"
STEPS="${STEPS:-1500}"
LR="${LR:-2e-4}"
THREADS="${THREADS:-1}"
STOP_AFTER="${STOP_AFTER:-}"
VARIANTS="${VARIANTS:-control all dropout extrinsic intrinsic}"
V2_COMMIT=6448e08  # the commit that shipped v2; its intrinsic row became v3's third stage (docs/rigs.md)
INIT="${INIT:-$WORK/v2-model.pt}"
mkdir -p "$WORK"
[ -f "$INIT" ] || git show "$V2_COMMIT:runtime/default_model/model.pt" > "$INIT"
export OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS"
# Ranges from the transfer table (docs/rigs.md): turns past the jittered rig's +-3 deg and high6's +4-5 deg of
# extra pitch; shifts of the jitter's 10 cm (pose only: high6's +0.5 m cannot be shown to the images); focal
# +-20 %; principal point +-15 % of the input (+-17 rows), lowres6's 4:3 crop puts the horizon 22 rows higher.
EXTRINSIC=(--rig-turn 5,5,3 --rig-shift 0.1)      # yaw, pitch, roll degrees; x, y, z metres (pose only)
INTRINSIC=(--rig-focal 0.2 --rig-principal 0.15)
DROPOUT=(--camera-dropout 4)                      # 4-6 of the 6 cameras
flags() {
  case "$1" in
    control) ;;
    extrinsic) echo "${EXTRINSIC[@]}" ;;
    intrinsic) echo "${INTRINSIC[@]}" ;;
    dropout) echo "${DROPOUT[@]}" ;;
    all) echo "${EXTRINSIC[@]} ${INTRINSIC[@]} ${DROPOUT[@]}" ;;
    *) echo "unknown variant $1" >&2; exit 2 ;;
  esac
}
mkdir -p "$WORK/runs"
[ -f "$DATA/calib.json" ] || gbev synth --out "$DATA" --frames 800 --seed 1 --workers 1 --overwrite
COMMON=(--data "$DATA" --preset tiny --batch-size 2 --threads "$THREADS" --workers 0 --seed 0 --steps "$STEPS"
  --lr "$LR" --val-every 500 --log-every 20 --autocast auto --depth-init ground --scale-mode pixel
  --pos-weight 2.13,30,2.13,2.13 --init "$INIT" --no-progress)
finished() { python scripts/run_finished.py "$1"; }
# the shipped weights through the same (torch) evaluation, the reference row of the table
python scripts/rig_transfer.py --model "$INIT" --label "v2 (model.pt)" --section ablation \
  --extra '{"steps": 0, "flags": "", "init": null}'
for v in $VARIANTS; do
  out="$WORK/runs/$v"
  read -ra extra <<< "$(flags "$v")"
  if [ ! -d "$out" ] && python scripts/rig_common.py recorded "$v" "${extra[*]}"; then
    echo "== $v: measured on every rig in docs/rigs.json, its run dir gone: kept, not trained again"
    continue
  fi
  if ! finished "$out"; then
    start=--overwrite stop=()
    [ -f "$out/last.pt" ] && start=--resume
    [ -n "$STOP_AFTER" ] && stop=(--stop-after "$STOP_AFTER")
    echo "== $v: gbev train ${COMMON[*]} --out $out $start ${stop[*]} ${extra[*]}"
    gbev train "${COMMON[@]}" --out "$out" "$start" "${stop[@]}" "${extra[@]}"
    if ! finished "$out"; then
      echo "$out: stopped before the end of its schedule; run this script again to continue" >&2
      exit 0
    fi
  fi
  recipe=$(python -c 'import json, sys; print(json.dumps({"steps": int(sys.argv[1]), "lr": float(sys.argv[2]),
    "flags": " ".join(sys.argv[4:]), "init": sys.argv[3], "train": "bash scripts/rig_ablation.sh"}))' \
    "$STEPS" "$LR" "$INIT" "${extra[@]}")
  python scripts/rig_transfer.py --model "$out/last.pt" --label "$v" --section ablation --extra "$recipe"
done
python scripts/rig_common.py table ablation
