#!/usr/bin/env bash
# The "w/o media head" ablation: stages 1-4 of configs/small.toml (or a copy of the shipped
# run's checkpoint after stage 4), then stage 5 with configs/small_no_media.toml (water baked
# into the Gaussians), then the benchmark on the first held-out sequence of each preset.
# Usage: scripts/ablation_no_media.sh [MAIN_RUN] [RUN] [EVAL_OUT]
set -euo pipefail
cd "$(dirname "$0")/.."
MAIN=${1:-out/train_small}
RUN=${2:-out/train_small_no_media}
OUT=${3:-out/eval_default}
BIN=target/release/nemosplat
cargo build --release -p nemosplat-cli
if [ ! -f "$RUN/checkpoint.json" ]; then
  if grep -q '"global_step": 780' "$MAIN/checkpoint.json" 2>/dev/null; then
    cp -r "$MAIN" "$RUN"
  else
    "$BIN" train --config configs/small.toml --data out/train_data --out "$RUN" --max-steps 780
  fi
fi
"$BIN" train --config configs/small_no_media.toml --data out/train_data --out "$RUN" --resume
# Its own mask threshold, chosen on the validation sequences as the shipped model's was.
scripts/calibrate_tau.sh "$RUN/model.safetensors" "$RUN/calibrate"
mkdir -p "$OUT/no_media"
for name in boulder_201 coral_201 deepsea_201; do
  "$BIN" reconstruct "$OUT/gt/$name" --model "$RUN/model.safetensors" --novel-stamps-from "$OUT/gt/$name" \
    --out "$OUT/no_media/$name" --force
done
echo "== ablation: without the media head (water baked into the Gaussians)"
"$BIN" benchmark --pred "$OUT/no_media" --gt "$OUT/gt" --out "$OUT/no_media"
echo "scripts/evaluate_default.sh (run after this) puts it in the ablation table"
