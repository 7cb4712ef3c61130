#!/usr/bin/env bash
# Trains the shipped default model: synthesises the training set (every preset, seeds 101-103,
# never used for evaluation), trains `small` with configs/small.toml and copies the exported
# model to models/small/. Usage: scripts/train_default.sh [DATA_DIR] [RUN_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${1:-out/train_data}
RUN=${2:-out/train_small}
scripts/fetch_lpips.sh
scripts/fetch_minilm.sh
cargo build --release -p nemosplat-cli
BIN=target/release/nemosplat
mkdir -p "$DATA"
for preset in boulder coral deepsea; do
  for seed in 101 102 103; do
    dir="$DATA/${preset}_${seed}"
    [ -f "$dir/sequence.json" ] || "$BIN" synth --preset "$preset" --seed "$seed" --frames 48 \
      --size 320x240 --heldout-every 0 --out "$dir"
  done
done
resume=()
[ -f "$RUN/checkpoint.json" ] && resume=(--resume)
/usr/bin/time -v "$BIN" train --config configs/small.toml --data "$DATA" --out "$RUN" "${resume[@]}" \
  2> >(tee "$RUN.time.txt" >&2)
mkdir -p models/small
# Shipped gzip-compressed (the f16 weights shrink by about a tenth; the loader reads .gz).
gzip -9 -n -c "$RUN/model.safetensors" > models/small/model.safetensors.gz
cp "$RUN/model.json" models/small/model.json
cp "$RUN/loss_curve.png" models/small/loss_curve.png
cp configs/small.toml models/small/train_config.toml
echo "models/small/model.safetensors.gz: $(du -h models/small/model.safetensors.gz | cut -f1)"
# The dynamic-mask threshold, chosen on validation sequences (written into model.json).
scripts/calibrate_tau.sh models/small/model.safetensors.gz out/calibrate_small
cp out/calibrate_small/calibration.md models/small/calibration.md
