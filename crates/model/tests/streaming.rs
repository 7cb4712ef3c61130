//! Streaming: the cached aggregator equals the batch-causal one; the `Upstream` camera cache
//! reproduces the reference's streaming run (`tiny_stream`), `PerIteration` equals batch mode;
//! the caches hold what the reference's hold; the bounded cache keeps memory constant.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

mod common;

use candle_core::{DType, Tensor};
use common::{cases, check, config, tensors};
use nemosplat_model::nn::block::Rope;
use nemosplat_model::streamvggt::aggregator::positions;
use nemosplat_model::{CachePolicy, CameraStream, Checkpoint, GeometryNet};

fn load(
    name: &str,
    j: &serde_json::Value,
) -> (GeometryNet, std::collections::HashMap<String, Tensor>) {
    let t = tensors(name);
    let ck = Checkpoint::from_tensors("fixture", t.clone(), DType::F32).strip_prefix("weights");
    (GeometryNet::from_checkpoint(&ck, &config(j)).unwrap(), t)
}

#[test]
fn stream_cases_match_the_reference_streaming_run() {
    for (name, j) in cases("stream") {
        eprintln!("== {name}");
        // `weights_from` names the file holding the weights and images (first word).
        let from = j["weights_from"]
            .as_str()
            .and_then(|s| s.split_whitespace().next())
            .map(|s| s.trim_end_matches(".safetensors").to_string());
        let weights_case = from.unwrap_or_else(|| "tiny_batch".into());
        let (net, wt) = load(&weights_case, &j);
        let t = tensors(&name);
        let g = |k: &str| {
            t.get(k)
                .unwrap_or_else(|| panic!("{name}: no tensor {k}"))
                .clone()
        };
        let images = wt["input.images"].clone();
        let s = images.dim(1).unwrap();
        let mut st = net.stream(CameraStream::Upstream, CachePolicy::Unbounded);
        for f in 0..s {
            let img = images.get(0).unwrap().narrow(0, f, 1).unwrap();
            let out = net.stream_step(&img, &mut st).unwrap();
            for (i, tk) in out.tokens.iter().enumerate() {
                check(
                    &format!("frame{f} tokens.{i}"),
                    tk,
                    &g(&format!("output.frame{f}.aggregated_tokens.{i}")),
                    3e-5,
                    0.0,
                );
            }
            for (k, it) in out.pose_iterations.iter().enumerate() {
                check(
                    &format!("frame{f} pose_enc_iter.{k}"),
                    it,
                    &g(&format!("output.frame{f}.pose_enc_iter.{k}")),
                    1.5e-5,
                    0.0,
                );
            }
            check(
                &format!("frame{f} depth"),
                &out.depth,
                &g(&format!("output.frame{f}.depth")),
                0.0,
                3e-5,
            );
            check(
                &format!("frame{f} depth_conf"),
                &out.depth_conf,
                &g(&format!("output.frame{f}.depth_conf")),
                0.0,
                3e-5,
            );
        }
        // Aggregator caches: ours hold post-norm, post-RoPE keys; the reference the raw ones.
        let cfg = &net.config;
        let hw = (
            images.dim(3).unwrap() / cfg.patch_size,
            images.dim(4).unwrap() / cfg.patch_size,
        );
        for (i, c) in st.aggregator.caches.iter().enumerate() {
            let k: Vec<&Tensor> = c.entries.iter().map(|e| &e.0).collect();
            let v: Vec<&Tensor> = c.entries.iter().map(|e| &e.1).collect();
            let (k, v) = (Tensor::stack(&k, 2).unwrap(), Tensor::stack(&v, 2).unwrap());
            let raw_k = g(&format!("inter.kv_cache.aggregator.global_blocks.{i}.k"));
            check(
                &format!("aggregator cache {i} v"),
                &v,
                &g(&format!("inter.kv_cache.aggregator.global_blocks.{i}.v")),
                3e-5,
                0.0,
            );
            let attn = &net.aggregator.global_blocks[i].attn;
            let (b, h, sc, n, hd) = raw_k.dims5().unwrap();
            let flat = raw_k
                .permute((0, 2, 1, 3, 4))
                .unwrap()
                .reshape((b * sc, h, n, hd))
                .unwrap();
            let normed = attn.k_norm.as_ref().unwrap().forward(&flat).unwrap();
            let rope = Rope::new(
                &positions(cfg.patch_start(), hw.0, hw.1),
                hd,
                cfg.rope_freq,
                &normed,
            )
            .unwrap();
            let want = rope
                .apply(&normed)
                .unwrap()
                .reshape((b, sc, h, n, hd))
                .unwrap()
                .permute((0, 2, 1, 3, 4))
                .unwrap();
            check(
                &format!("aggregator cache {i} k (normed + RoPE)"),
                &k,
                &want,
                3e-5,
                0.0,
            );
        }
        // Camera caches: one entry per frame and iteration, in the reference's order.
        for (d, c) in st.camera.caches[0].iter().enumerate() {
            let k: Vec<&Tensor> = c.entries.iter().map(|e| &e.0).collect();
            let v: Vec<&Tensor> = c.entries.iter().map(|e| &e.1).collect();
            let want_k = g(&format!("inter.kv_cache.camera_head.trunk.{d}.k"));
            let want_v = g(&format!("inter.kv_cache.camera_head.trunk.{d}.v"));
            let (b, h, l, one, hd) = want_k.dims5().unwrap();
            assert_eq!((one, l), (1, k.len()), "4 entries per frame");
            check(
                &format!("camera cache {d} k"),
                &Tensor::cat(&k, 2).unwrap(),
                &want_k.reshape((b, h, l, hd)).unwrap(),
                3e-5,
                0.0,
            );
            check(
                &format!("camera cache {d} v"),
                &Tensor::cat(&v, 2).unwrap(),
                &want_v.reshape((b, h, l, hd)).unwrap(),
                3e-5,
                0.0,
            );
        }
    }
}

#[test]
fn streaming_equals_batch_causal_and_the_bounded_cache_stays_bounded() {
    let (_, j) = cases("batch").into_iter().next().unwrap();
    let name = j["name"].as_str().unwrap().to_string();
    let (net, t) = load(&name, &j);
    let images = t["input.images"].clone();
    let batch = net.forward_batch(&images).unwrap();
    let s = images.dim(1).unwrap();
    let mut st = net.stream(CameraStream::PerIteration, CachePolicy::Unbounded);
    for f in 0..s {
        let img = images.get(0).unwrap().narrow(0, f, 1).unwrap();
        let out = net.stream_step(&img, &mut st).unwrap();
        for (i, tk) in out.tokens.iter().enumerate() {
            check(
                &format!("stream vs batch frame{f} tokens.{i}"),
                tk,
                &batch.tokens[i].narrow(1, f, 1).unwrap(),
                1e-5,
                0.0,
            );
        }
        for (k, it) in out.pose_iterations.iter().enumerate() {
            check(
                &format!("per-iteration camera frame{f} it{k}"),
                it,
                &batch.pose_iterations[k].narrow(1, f, 1).unwrap(),
                1e-5,
                0.0,
            );
        }
        check(
            &format!("stream vs batch frame{f} depth"),
            &out.depth,
            &batch.depth.narrow(1, f, 1).unwrap(),
            0.0,
            1e-5,
        );
    }
    // Bounded: frame 0 plus 2 recent frames; the cache stops growing after 3 frames.
    let frame0 = images.get(0).unwrap().narrow(0, 0, 1).unwrap();
    let mut st = net.stream(
        CameraStream::PerIteration,
        CachePolicy::Window { recent: 2 },
    );
    let mut sizes = Vec::new();
    for f in 0..8 {
        let img = images.get(0).unwrap().narrow(0, f % s, 1).unwrap();
        net.stream_step(&img, &mut st).unwrap();
        sizes.push(st.cache_bytes());
    }
    assert!(
        sizes[2] == sizes[7] && sizes[1] < sizes[2],
        "bounded cache sizes {sizes:?}"
    );
    assert_eq!(
        st.aggregator.caches[0].entries.len(),
        3,
        "anchor + 2 recent frames"
    );
    // The anchor is frame 0: streaming it again into a fresh state gives the same keys.
    let mut fresh = net.stream(CameraStream::PerIteration, CachePolicy::Unbounded);
    net.stream_step(&frame0, &mut fresh).unwrap();
    check(
        "anchor kept",
        &st.aggregator.caches[0].entries[0].0,
        &fresh.aggregator.caches[0].entries[0].0,
        0.0,
        0.0,
    );
}
