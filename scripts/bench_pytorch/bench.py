"""Checks the PyTorch twin against what `nemosplat bench model --export DIR` wrote, then times it
the way `nemosplat bench model` times ours (batch forwards of the same frames after one warm-up
run, median; streaming steps after one warm-up step, median), and prints one JSON line per configuration.

    python bench.py DIR CONFIG [CONFIG ...] [--threads 2] [--fixture tiny_batch.safetensors]

Exit status 1 when an output differs from ours by more than the tolerance (printed).
`--fixture` also checks the twin against the StreamVGGT fixture (reference outputs of the
upstream code) with the `tiny` configuration, so the twin is tied to the reference, not only to us.
"""

import argparse
import json
import statistics
import sys
import time

import torch
from safetensors.torch import load_file

from twin import GeometryTwin

# Ours and the twin differ by float32 summation order only (different matmul, softmax and
# LayerNorm kernels); these bound that, with a margin, on the random-weight nets.
TOL = {"pose_enc": 1e-3, "depth": 1e-3, "depth_conf": 1e-3}


def rel_err(a, b):
    """max |a - b| / max(1, |b|), elementwise max."""
    return ((a - b).abs() / b.abs().clamp(min=1.0)).max().item()


def compare(name, got, want, failures):
    errs = {}
    for k, g in got.items():
        e = rel_err(g, want[k])
        errs[k] = e
        if not e <= TOL[k]:
            failures.append(f"{name}.{k}: max relative error {e:.3g} > {TOL[k]}")
    return errs


def outputs(poses, depth, conf):
    return {"pose_enc": poses[-1], "depth": depth, "depth_conf": conf}


def run_config(d, name, failures):
    meta = json.load(open(f"{d}/{name}.json"))
    T = load_file(f"{d}/{name}.safetensors")
    weights = {k: v for k, v in T.items() if not (k.startswith("input.") or k.startswith("batch.") or k.startswith("stream."))}
    net = GeometryTwin(weights, meta["config"])
    images = T["input.images"]
    s = images.shape[1]
    runs = meta.get("batch_runs", 1)
    with torch.inference_mode():
        if runs > 1:
            net.forward_batch(images)
        times = []
        for _ in range(max(runs - 1, 1)):
            t = time.perf_counter()
            got = outputs(*net.forward_batch(images))
            times.append((time.perf_counter() - t) / s)
        batch_s = statistics.median(times)
        errs = {"batch": compare(f"{name}.batch", got, {k: T[f"batch.{k}"] for k in got}, failures)}
        st = net.stream()
        img = lambda i: images[0, i % s : i % s + 1]
        got = outputs(*net.stream_step(img(0), st))
        errs["stream.0"] = compare(f"{name}.stream.0", got, {k: T[f"stream.0.{k}"] for k in got}, failures)
        times = []
        for i in range(meta["steps"]):
            t = time.perf_counter()
            out = net.stream_step(img(i + 1), st)
            times.append(time.perf_counter() - t)
            got = outputs(*out)
            key = f"stream.{i + 1}"
            errs[key] = compare(f"{name}.{key}", got, {k: T[f"{key}.{k}"] for k in got}, failures)
    worst = {k: max(e[k] for e in errs.values()) for k in TOL}
    return {
        "config": name,
        "input": f"{images.shape[4]}x{images.shape[3]}",
        "batch_frames": s,
        "batch_s_per_frame": batch_s,
        "stream_s_per_frame": statistics.median(times),
        "max_rel_err": worst,
    }


def check_fixture(path, d, failures):
    """The twin with the `tiny` configuration on the StreamVGGT fixture's weights and images."""
    T = load_file(path)
    cfg = json.load(open(f"{d}/tiny.json"))["config"]
    weights = {k[len("weights.") :]: v for k, v in T.items() if k.startswith("weights.")}
    net = GeometryTwin(weights, cfg)
    with torch.inference_mode():
        got = outputs(*net.forward_batch(T["input.images"]))
    want = {"pose_enc": T["output.pose_enc"], "depth": T["output.depth"], "depth_conf": T["output.depth_conf"]}
    return compare("fixture", got, want, failures)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("configs", nargs="+")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--fixture")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    failures = []
    if a.fixture:
        print(json.dumps({"fixture": a.fixture, "max_rel_err": check_fixture(a.fixture, a.dir, failures)}))
    for c in a.configs:
        print(json.dumps(run_config(a.dir, c, failures)), flush=True)
    for f in failures:
        print(f"bench.py: {f}", file=sys.stderr)
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
