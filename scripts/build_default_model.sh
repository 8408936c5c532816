#!/usr/bin/env bash
# Regenerate the synthetic data, retrain the tiny preset from scratch and ship it as the default
# model (runtime/default_model/ + docs/model-card.md). About 70 minutes on a 2-core CPU (bfloat16
# autocast on a CPU with AVX-512-BF16 / AMX; elsewhere pass PRECISION=fp32, ~1.35x slower).
# Then rebuild its INT8 twin: bash scripts/build_default_model_int8.sh
# Needs the training extras: pip install torch==2.13.0 && pip install -e ".[train,fast]"
set -euo pipefail
cd "$(dirname "$0")/.."
WORK="${WORK:-build/default_model}"
PRECISION="${PRECISION:-bf16}"
mkdir -p "$WORK"
gbev synth --out "$WORK/train" --frames 800 --seed 1 --workers 2 --overwrite
gbev synth --out "$WORK/val" --frames 60 --seed 1000 --workers 2 --overwrite
gbev train --data "$WORK/train" --val-data "$WORK/val" --preset tiny --out "$WORK/run" --overwrite \
  --steps 4000 --batch-size 2 --lr 1e-3 --threads 2 --workers 1 --seed 0 --val-every 500 --log-every 20 \
  --precision "$PRECISION"
python scripts/ship_default_model.py --run "$WORK/run" --train-data "$WORK/train" --val-data "$WORK/val"
