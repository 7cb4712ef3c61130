#!/usr/bin/env bash
# Long fuzzing run of every file reader (crates/cli/tests/fuzz.rs: seeded mutations of valid
# PLY, .splat, .spz, safetensors, .pth, the lpips pickle, camera.json, sequence.json, TUM, COLMAP,
# PNG and JPEG inputs). Usage: scripts/fuzz.sh [SECONDS] (default 600, split over the parsers).
# The last line gives the inputs tried per parser and the crashes found; inputs that panicked
# are saved under target/fuzz-crashes/.
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS_TOTAL=${1:-600}
NEMOSPLAT_FUZZ_SECONDS="$SECONDS_TOTAL" RUST_BACKTRACE=0 \
  cargo test --release --locked -p nemosplat-cli --test fuzz -- --nocapture 2>&1 \
  | grep -a -v "^skipping: unsupported storage type" | grep -a "^fuzz:\|^test result\|panicked"
