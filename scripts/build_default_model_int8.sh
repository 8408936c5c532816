#!/usr/bin/env bash
# Rebuild runtime/default_model_int8/: the shipped float default model quantized by `gbev quantize`
# (INT8 QDQ, the default configuration, percentile calibration: both chosen in docs/performance.md), calibrated on 16
# frames of a synthetic split no model ever trained or validated on (seed 5000) and validated on the
# model card's validation split (seed 1000, 60 frames), whose IoUs go into its manifest and the
# card's INT8 section (scripts/model_card_int8.py). Torch-free,
# ~3 minutes on 2 cores. Needs the quantize extra: pip install -e ".[quantize]".
# The synthetic world's version is recorded in the manifest (calibration.scene_meta); the shipped
# INT8 model was calibrated and validated on the version the float model's card was measured on.
set -euo pipefail
cd "$(dirname "$0")/.."
WORK="${WORK:-build/default_model_int8}"
mkdir -p "$WORK"
gbev synth --out "$WORK/calib" --frames 32 --seed 5000 --workers 2 --overwrite
gbev synth --out "$WORK/val" --frames 60 --seed 1000 --workers 2 --overwrite
gbev quantize --model runtime/default_model --calib-data "$WORK/calib" --frames 16 --method percentile --val-data "$WORK/val" \
  --threads 2 --compact --force --out runtime/default_model_int8
python scripts/model_card_int8.py  # the card's INT8 section, from the manifest just written
