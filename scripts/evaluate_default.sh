#!/usr/bin/env bash
# Scores a trained model (default: the shipped models/small) on 6 held-out synthetic sequences
# (2 per preset, seeds 201 and 202, never used in training) against the baselines of
# `nemosplat benchmark`, and the "without disentangler" ablation (every Gaussian static) on
# the seed-201 sequences.
# Usage: scripts/evaluate_default.sh [MODEL] [OUT]
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL=${1:-models/small/model.safetensors.gz}
OUT=${2:-out/eval_default}
BIN=target/release/nemosplat
cargo build --release -p nemosplat-cli
mkdir -p "$OUT/gt" "$OUT/full" "$OUT/all_static"
for preset in boulder coral deepsea; do
  for seed in 201 202; do
    name="${preset}_${seed}"
    gt="$OUT/gt/$name"
    [ -f "$gt/sequence.json" ] || "$BIN" synth --preset "$preset" --seed "$seed" --frames 48 \
      --size 320x240 --heldout-every 4 --out "$gt" > /dev/null
    "$BIN" reconstruct "$gt" --model "$MODEL" --novel-stamps-from "$gt" --out "$OUT/full/$name" --force
    # The ablation on the first held-out sequence of each preset (its reconstructions take
    # as long as the model's).
    if [ "$seed" = 201 ]; then
      "$BIN" reconstruct "$gt" --model "$MODEL" --novel-stamps-from "$gt" --partition all-static \
        --out "$OUT/all_static/$name" --force
    fi
  done
done
echo "== full model against the baselines, and the ablations"
ablations=(--ablation "all static=$OUT/all_static")
# The media-head ablation when scripts/ablation_no_media.sh has made it.
[ -d "$OUT/no_media" ] && ablations+=(--ablation "no media head=$OUT/no_media")
"$BIN" benchmark --pred "$OUT/full" --gt "$OUT/gt" --out "$OUT/full" "${ablations[@]}"
