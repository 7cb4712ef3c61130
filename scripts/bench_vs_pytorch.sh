#!/usr/bin/env bash
# Our geometry estimator against its plain-PyTorch twin (scripts/bench_pytorch/), same machine,
# same run, same random weights and frames, 2 threads each, alternating ours / PyTorch ROUNDS
# times per configuration (the VM's timings drift between processes); prints the medians and
# their ratio as a Markdown table. Every round the twin also checks its outputs against ours
# (and, once, against the StreamVGGT fixture): a mismatch fails the script.
#
#   scripts/bench_vs_pytorch.sh [CONFIGS=tiny,small] [ROUNDS=3]
#
# NEMOSPLAT_BENCH_ARGS adds arguments to `nemosplat bench model` (the twin reads the settings
# back from the export), e.g. for `full`: "--batch-frames 2 --batch-runs 1 --steps 2".
#
# PyTorch comes from PyPI (torch 2.15.0, the version the fixtures were made with) into a venv
# under ~/.cache/nemosplat/torch-venv; `full` needs ~15 GiB (its 4.3 GiB of weights are
# written to safetensors once per round), so it is not in the default list.
set -euo pipefail
cd "$(dirname "$0")/.."
configs="${1:-tiny,small}"
rounds="${2:-3}"
threads=2
venv="${NEMOSPLAT_TORCH_VENV:-$HOME/.cache/nemosplat/torch-venv}"
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c "import torch, safetensors" 2>/dev/null; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet "torch==2.15.0" "safetensors==0.8.0" "numpy==2.4.6"
fi
cargo build --release --locked -p nemosplat-cli >&2
bin=target/release/nemosplat
fixture="$(realpath -m "${NEMOSPLAT_FIXTURES:-../shared/fixtures}")/streamvggt/tiny_batch.safetensors"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
export RAYON_NUM_THREADS=$threads
for r in $(seq 1 "$rounds"); do
    # shellcheck disable=SC2086 # the extra arguments are words
    "$bin" bench model --configs "$configs" --max-stream-s 0 --json --export "$work/w" \
        ${NEMOSPLAT_BENCH_ARGS:-} > "$work/ours.$r.json"
    extra=()
    if [ "$r" = 1 ] && [ -f "$fixture" ] && [[ ",$configs," == *",tiny,"* ]]; then
        extra=(--fixture "$fixture")
    fi
    (cd scripts/bench_pytorch && OMP_NUM_THREADS=$threads MKL_NUM_THREADS=$threads \
        "$venv/bin/python" bench.py "$work/w" ${configs//,/ } --threads $threads "${extra[@]}") \
        > "$work/torch.$r.jsonl"
done
"$venv/bin/python" - "$work" "$rounds" "$threads" "$bin" <<'PY'
import json, statistics, sys, torch
work, rounds, threads, binary = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
ours, theirs, fixture = {}, {}, None
for r in range(1, rounds + 1):
    doc = json.load(open(f"{work}/ours.{r}.json"))
    machine = doc["machine"]
    for row in doc["rows"]:
        ours.setdefault(row["config"], []).append(row)
    for line in open(f"{work}/torch.{r}.jsonl"):
        row = json.loads(line)
        if "fixture" in row:
            fixture = row
        else:
            theirs.setdefault(row["config"], []).append(row)
print(machine)
print(f"torch {torch.__version__} ({torch.backends.cpu.get_cpu_capability()}), {threads} threads each; "
      f"medians of {rounds} alternating rounds; ratio = ours / PyTorch (below 1: ours faster)")
if fixture:
    e = fixture["max_rel_err"]
    print(f"twin vs the StreamVGGT fixture (tiny): max rel. error pose {e['pose_enc']:.1e}, depth {e['depth']:.1e}, conf {e['depth_conf']:.1e}")
print()
print("| config | input | mode | ours s/frame | PyTorch s/frame | ratio | max rel. error (pose / depth) |")
print("|---|---|---|---:|---:|---:|---|")
for c, rows in ours.items():
    t = theirs[c]
    err = max(x["max_rel_err"]["pose_enc"] for x in t), max(x["max_rel_err"]["depth"] for x in t)
    for mode, key in (("batch of %d" % t[0]["batch_frames"], "batch_s_per_frame"), ("stream", "stream_s_per_frame")):
        a = statistics.median(x[key] for x in rows)
        b = statistics.median(x[key] for x in t)
        print(f"| {c} | {rows[0]['input']} | {mode} | {a:.4f} | {b:.4f} | {a / b:.2f} | {err[0]:.1e} / {err[1]:.1e} |")
PY
