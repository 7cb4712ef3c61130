#!/usr/bin/env bash
# The test-time refinement (reconstruct --refine) on the 6 held-out synthetic sequences of
# scripts/evaluate_default.sh (seeds 201 and 202 of each preset, 48 frames at 320x240), scored
# by `nemosplat benchmark` against the same baselines, with the feed-forward reconstruction as
# an ablation row when OUT/full holds it (scripts/evaluate_default.sh writes it), and the
# refinement's own ablations (no medium, no camera refinement, no split update) on the seed-201
# sequences with ABLATIONS=1.
# Usage: scripts/evaluate_refined.sh [MODEL] [OUT]
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL=${1:-models/small/model.safetensors.gz}
OUT=${2:-out/eval_default}
BIN=target/release/nemosplat
cargo build --release -p nemosplat-cli
mkdir -p "$OUT/gt" "$OUT/refined"
for preset in boulder coral deepsea; do
  for seed in 201 202; do
    name="${preset}_${seed}"
    gt="$OUT/gt/$name"
    [ -f "$gt/sequence.json" ] || "$BIN" synth --preset "$preset" --seed "$seed" --frames 48 \
      --size 320x240 --heldout-every 4 --out "$gt" > /dev/null
    /usr/bin/time -f "$name: %e s wall, %M KiB peak RSS" "$BIN" reconstruct "$gt" --model "$MODEL" \
      --novel-stamps-from "$gt" --refine --out "$OUT/refined/$name" --force
    if [ "${ABLATIONS:-0}" = 1 ] && [ "$seed" = 201 ]; then
      for ab in medium camera; do
        "$BIN" reconstruct "$gt" --model "$MODEL" --novel-stamps-from "$gt" --refine \
          "--refine-$ab" off --out "$OUT/refined_no_$ab/$name" --force
      done
      "$BIN" reconstruct "$gt" --model "$MODEL" --novel-stamps-from "$gt" --refine \
        --refine-split off --out "$OUT/refined_no_split/$name" --force
    fi
  done
done
ablations=()
[ -d "$OUT/full" ] && ablations+=(--ablation "feed-forward=$OUT/full")
if [ "${ABLATIONS:-0}" = 1 ]; then
  for ab in medium camera; do ablations+=(--ablation "no $ab=$OUT/refined_no_$ab"); done
  ablations+=(--ablation "no split update=$OUT/refined_no_split")
fi
"$BIN" benchmark --pred "$OUT/refined" --gt "$OUT/gt" --out "$OUT/refined" "${ablations[@]}"
