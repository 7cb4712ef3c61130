//! Parity with the StreamVGGT reference on every case of `$NEMOSPLAT_FIXTURES/streamvggt/`:
//! each stage from the stored input of that stage (so errors do not compound), with the
//! README's float32 tolerances, then end to end with 3x those.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

mod common;

use candle_core::{DType, Tensor};
use common::{cases, check, config, tensors};
use nemosplat_model::nn::block::Rope;
use nemosplat_model::streamvggt::aggregator::positions;
use nemosplat_model::streamvggt::pose::decode;
use nemosplat_model::streamvggt::tokenizer::Tokenizer;
use nemosplat_model::{CachePolicy, CameraStream, Checkpoint, GeometryNet};

const TOK: f64 = 1e-5;

fn net(t: &std::collections::HashMap<String, Tensor>, j: &serde_json::Value) -> GeometryNet {
    let ck = Checkpoint::from_tensors("fixture", t.clone(), DType::F32).strip_prefix("weights");
    GeometryNet::from_checkpoint(&ck, &config(j)).unwrap()
}

#[test]
fn batch_cases_match_stage_by_stage_and_end_to_end() {
    for (name, j) in cases("batch") {
        eprintln!("== {name}");
        let t = tensors(&name);
        let net = net(&t, &j);
        let st = Stored { name: &name, t: &t };
        let images = st.need("input.images");
        tokenizer_stages(&net, &st, &images);
        let stored = aggregator_stages(&net, &st, &images);
        if let Some(stored) = &stored {
            camera_stages(&net, &st, stored);
            depth_stages(&net, &st, stored, &images);
        }
        pose_decoding(&st, &images);
        end_to_end(&net, &st, &images, stored.as_deref());
        let _ = (CachePolicy::Unbounded, CameraStream::Upstream);
    }
}

/// A case's stored tensors: the intermediates (`inter.*`) are optional (the README allows a
/// fixture set without them): a stage whose inputs are not all stored is skipped, saying so;
/// inputs and end-to-end outputs are required.
struct Stored<'a> {
    name: &'a str,
    t: &'a std::collections::HashMap<String, Tensor>,
}

/// `check` for a match arm (its worst error is not needed there).
fn ok(what: &str, a: &Tensor, b: &Tensor, atol: f64, rtol: f64) {
    check(what, a, b, atol, rtol);
}

impl Stored<'_> {
    fn get(&self, k: &str) -> Option<Tensor> {
        self.t.get(k).cloned()
    }
    fn need(&self, k: &str) -> Tensor {
        self.get(k)
            .unwrap_or_else(|| panic!("{}: no tensor {k}", self.name))
    }
    fn all(&self, keys: &[String]) -> Option<Vec<Tensor>> {
        keys.iter().map(|k| self.get(k)).collect()
    }
    fn skip(&self, stage: &str) {
        eprintln!("{}: {stage} skipped (its inputs are not stored)", self.name);
    }
}

fn tokenizer_stages(net: &GeometryNet, st: &Stored, images: &Tensor) {
    let cfg = &net.config;
    let (b, s, _, hh, ww) = images.dims5().unwrap();
    let (h, w) = (hh / cfg.patch_size, ww / cfg.patch_size);
    let flat = images.reshape((b * s, 3, hh, ww)).unwrap();
    let tk = &net.aggregator.tokenizer;
    match st.get("inter.dino.pos_embed_interp") {
        Some(want) => ok(
            "pos_embed_interp",
            &tk.pos_embed_for(h, w).unwrap(),
            &want,
            TOK,
            0.0,
        ),
        None => st.skip("pos_embed_interp"),
    }
    match st.get("inter.dino.block_input") {
        Some(want) => {
            let bi = tk
                .block_input(&Tokenizer::normalise(&flat).unwrap())
                .unwrap();
            check("dino.block_input", &bi, &want, TOK, 0.0);
        }
        None => st.skip("dino.block_input"),
    }
    // Each block from the stored output of the one before.
    let mut prev = st.get("inter.dino.block_input");
    for (i, blk) in tk.blocks.iter().enumerate() {
        let want = st.get(&format!("inter.dino.blocks.{i}.output"));
        match (&prev, &want) {
            (Some(p), Some(wt)) => ok(
                &format!("dino.blocks.{i}"),
                &blk.forward(p, None, None).unwrap(),
                wt,
                TOK,
                0.0,
            ),
            _ => st.skip(&format!("dino.blocks.{i}")),
        }
        prev = want;
    }
    match (&prev, st.get("inter.dino.x_norm_patchtokens")) {
        (Some(p), Some(want)) => {
            let regs = 1 + cfg.tokenizer.num_register_tokens;
            let normed = tk.norm.forward(p).unwrap();
            let np = normed.dim(1).unwrap() - regs;
            check(
                "dino.x_norm_patchtokens",
                &normed.narrow(1, regs, np).unwrap(),
                &want,
                TOK,
                0.0,
            );
        }
        _ => st.skip("dino.x_norm_patchtokens"),
    }
    match st.get("inter.aggregator.tokens_input") {
        Some(want) => ok(
            "aggregator.tokens_input",
            &net.aggregator.input_tokens(&flat, 0).unwrap(),
            &want,
            3.0 * TOK,
            0.0,
        ),
        None => st.skip("aggregator.tokens_input"),
    }
}

/// Aggregator layers, each from the stored output of the previous one; returns the stored
/// layer outputs when all are there.
fn aggregator_stages(net: &GeometryNet, st: &Stored, images: &Tensor) -> Option<Vec<Tensor>> {
    let cfg = &net.config;
    let (b, s, _, hh, ww) = images.dims5().unwrap();
    let (h, w) = (hh / cfg.patch_size, ww / cfg.patch_size);
    let c = cfg.embed_dim;
    let n = cfg.patch_start() + h * w;
    let like = images.flatten_all().unwrap();
    let rope = Rope::new(
        &positions(cfg.patch_start(), h, w),
        c / cfg.num_heads,
        cfg.rope_freq,
        &like,
    )
    .unwrap();
    let rope_g = rope.repeat(s).unwrap();
    let mask =
        nemosplat_model::nn::ops::block_causal_mask(s, n, DType::F32, &candle_core::Device::Cpu)
            .unwrap();
    let mut x_in = st.get("inter.aggregator.tokens_input");
    for i in 0..cfg.depth {
        let want = st.get(&format!("inter.aggregated_tokens.{i}"));
        let (Some(xi), Some(wt)) = (&x_in, &want) else {
            st.skip(&format!("aggregator layer {i}"));
            x_in = want.map(|wt| wt.narrow(3, c, c).unwrap().reshape((b * s, n, c)).unwrap());
            continue;
        };
        let want_frame = wt.narrow(3, 0, c).unwrap();
        let want_global = wt.narrow(3, c, c).unwrap();
        let f = net.aggregator.frame_blocks[i]
            .forward(xi, Some(&rope), None)
            .unwrap();
        check(
            &format!("frame_blocks.{i}"),
            &f.reshape((b, s, n, c)).unwrap(),
            &want_frame,
            TOK,
            0.0,
        );
        let gin = want_frame.reshape((b, s * n, c)).unwrap();
        let go = net.aggregator.global_blocks[i]
            .forward(&gin, Some(&rope_g), Some(&mask))
            .unwrap();
        check(
            &format!("global_blocks.{i}"),
            &go.reshape((b, s, n, c)).unwrap(),
            &want_global,
            TOK,
            0.0,
        );
        x_in = Some(want_global.reshape((b * s, n, c)).unwrap());
    }
    let keys: Vec<String> = (0..cfg.depth)
        .map(|i| format!("inter.aggregated_tokens.{i}"))
        .collect();
    st.all(&keys)
}

/// Camera head from the stored last layer.
fn camera_stages(net: &GeometryNet, st: &Stored, stored: &[Tensor]) {
    let pt = net.camera_head.pose_tokens(stored.last().unwrap()).unwrap();
    let Some(normed) = st.get("inter.camera_head.pose_tokens_normed") else {
        st.skip("camera head");
        return;
    };
    check("camera_head.pose_tokens_normed", &pt, &normed, TOK, 0.0);
    let iters = net.camera_head.forward_batch(&normed).unwrap();
    for (k, it) in iters.iter().enumerate() {
        match st.get(&format!("output.pose_enc_iter.{k}")) {
            Some(want) => ok(&format!("pose_enc_iter.{k}"), it, &want, 5e-6, 0.0),
            None => st.skip(&format!("pose_enc_iter.{k}")),
        }
    }
}

/// Pose decoding from the stored encoding.
fn pose_decoding(st: &Stored, images: &Tensor) {
    let (b, s, _, hh, ww) = images.dims5().unwrap();
    let enc: Vec<Vec<Vec<f32>>> = st.need("output.pose_enc").to_vec3().unwrap();
    let (mut ext, mut intr) = (Vec::new(), Vec::new());
    for e in &enc[0] {
        let d = decode(&e[..9].try_into().unwrap(), hh, ww);
        ext.extend(d.cam_from_world_3x4().iter().flatten().map(|&v| v as f32));
        let k = d.k();
        intr.extend([k[0], 0.0, k[2], 0.0, k[1], k[3], 0.0, 0.0, 1.0].map(|v| v as f32));
    }
    let dev = candle_core::Device::Cpu;
    for (what, got, dims) in [
        ("extrinsics", ext, (b, s, 3, 4)),
        ("intrinsics", intr, (b, s, 3, 3)),
    ] {
        match st.get(&format!("output.{what}")) {
            Some(want) => ok(
                what,
                &Tensor::from_vec(got, dims, &dev).unwrap(),
                &want,
                1e-6,
                1e-6,
            ),
            None => st.skip(what),
        }
    }
}

/// Depth head from the stored tokens, stage by stage.
fn depth_stages(net: &GeometryNet, st: &Stored, stored: &[Tensor], images: &Tensor) {
    let cfg = &net.config;
    let (_, _, _, hh, ww) = images.dims5().unwrap();
    let dh = &net.depth_head;
    let feats = dh.features(stored, cfg.patch_start(), hh, ww).unwrap();
    let keys: Vec<String> = (0..feats.len())
        .map(|i| format!("inter.depth_head.resize_layers.{i}.output"))
        .collect();
    for (i, f) in feats.iter().enumerate() {
        match st.get(&keys[i]) {
            Some(want) => ok(
                &format!("depth_head.resize_layers.{i}"),
                f,
                &want,
                TOK,
                1e-5,
            ),
            None => st.skip(&format!("depth_head.resize_layers.{i}")),
        }
    }
    match (
        st.all(&keys),
        st.get("inter.depth_head.scratch.output_conv2.output"),
    ) {
        (Some(stored_feats), Some(want)) => {
            let raw = dh.fuse(&stored_feats, hh, ww, None).unwrap();
            check("depth_head.output_conv2", &raw, &want, 3.0 * TOK, 1e-5);
        }
        _ => st.skip("depth_head.output_conv2"),
    }
    let (depth, conf) = dh.forward(stored, cfg.patch_start(), hh, ww).unwrap();
    check("depth", &depth, &st.need("output.depth"), 0.0, 1e-5);
    check(
        "depth_conf",
        &conf,
        &st.need("output.depth_conf"),
        0.0,
        1e-5,
    );
}

/// End to end from the images, 3x the tolerances.
fn end_to_end(net: &GeometryNet, st: &Stored, images: &Tensor, stored: Option<&[Tensor]>) {
    let out = net.forward_batch(images).unwrap();
    if let Some(stored) = stored {
        for (i, tk) in out.tokens.iter().enumerate() {
            check(
                &format!("e2e aggregated_tokens.{i}"),
                tk,
                &stored[i],
                3.0 * TOK,
                0.0,
            );
        }
    }
    check(
        "e2e pose_enc",
        out.pose_enc().unwrap(),
        &st.need("output.pose_enc"),
        1.5e-5,
        0.0,
    );
    check("e2e depth", &out.depth, &st.need("output.depth"), 0.0, 3e-5);
    check(
        "e2e depth_conf",
        &out.depth_conf,
        &st.need("output.depth_conf"),
        0.0,
        3e-5,
    );
}
