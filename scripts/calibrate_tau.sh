#!/usr/bin/env bash
# Chooses a trained model's dynamic-mask threshold tau on 3 validation sequences (one per
# preset, seed 301: neither trained on, seeds 101-103, nor reported, seeds 201-202) and writes
# it into the model's model.json (`fusion.tau`), which `nemosplat reconstruct` then uses.
# Usage: scripts/calibrate_tau.sh [MODEL] [OUT]
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL=${1:-models/small/model.safetensors.gz}
OUT=${2:-out/calibrate_small}
BIN=target/release/nemosplat
cargo build --release -p nemosplat-cli
mkdir -p out/val_gt "$OUT/pred"
for preset in boulder coral deepsea; do
  name="${preset}_301"
  gt="out/val_gt/$name"
  [ -f "$gt/sequence.json" ] || "$BIN" synth --preset "$preset" --seed 301 --frames 48 \
    --size 320x240 --heldout-every 4 --out "$gt" > /dev/null
  # At tau 0.5 whatever the model holds, so that a rerun calibrates the same predictions.
  "$BIN" reconstruct "$gt" --model "$MODEL" --tau 0.5 --out "$OUT/pred/$name" --force
done
"$BIN" calibrate --pred "$OUT/pred" --gt out/val_gt --out "$OUT" --set-model "$(dirname "$MODEL")/$(basename "${MODEL%.gz}" .safetensors).json"
