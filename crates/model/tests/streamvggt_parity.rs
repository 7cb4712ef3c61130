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
        let g = |k: &str| {
            t.get(k)
                .unwrap_or_else(|| panic!("{name}: no tensor {k}"))
                .clone()
        };
        let net = net(&t, &j);
        let cfg = &net.config;
        let images = g("input.images");
        let (b, s, _, hh, ww) = images.dims5().unwrap();
        let (h, w) = (hh / cfg.patch_size, ww / cfg.patch_size);
        let flat = images.reshape((b * s, 3, hh, ww)).unwrap();
        let tk = &net.aggregator.tokenizer;

        // Tokenizer.
        check(
            "pos_embed_interp",
            &tk.pos_embed_for(h, w).unwrap(),
            &g("inter.dino.pos_embed_interp"),
            TOK,
            0.0,
        );
        let bi = tk
            .block_input(&Tokenizer::normalise(&flat).unwrap())
            .unwrap();
        check(
            "dino.block_input",
            &bi,
            &g("inter.dino.block_input"),
            TOK,
            0.0,
        );
        let mut prev = g("inter.dino.block_input");
        for (i, blk) in tk.blocks.iter().enumerate() {
            let want = g(&format!("inter.dino.blocks.{i}.output"));
            check(
                &format!("dino.blocks.{i}"),
                &blk.forward(&prev, None, None).unwrap(),
                &want,
                TOK,
                0.0,
            );
            prev = want;
        }
        let regs = 1 + cfg.tokenizer.num_register_tokens;
        let normed = tk.norm.forward(&prev).unwrap();
        let np = normed.dim(1).unwrap() - regs;
        check(
            "dino.x_norm_patchtokens",
            &normed.narrow(1, regs, np).unwrap(),
            &g("inter.dino.x_norm_patchtokens"),
            TOK,
            0.0,
        );
        check(
            "aggregator.tokens_input",
            &net.aggregator.input_tokens(&flat, 0).unwrap(),
            &g("inter.aggregator.tokens_input"),
            3.0 * TOK,
            0.0,
        );

        // Aggregator layers, each from the stored output of the previous one.
        let c = cfg.embed_dim;
        let n = cfg.patch_start() + h * w;
        let rope = Rope::new(
            &positions(cfg.patch_start(), h, w),
            c / cfg.num_heads,
            cfg.rope_freq,
            &prev,
        )
        .unwrap();
        let rope_g = rope.repeat(s).unwrap();
        let mask = nemosplat_model::nn::ops::block_causal_mask(
            s,
            n,
            DType::F32,
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let mut x_in = g("inter.aggregator.tokens_input");
        for i in 0..cfg.depth {
            let want = g(&format!("inter.aggregated_tokens.{i}"));
            let want_frame = want.narrow(3, 0, c).unwrap();
            let want_global = want.narrow(3, c, c).unwrap();
            let f = net.aggregator.frame_blocks[i]
                .forward(&x_in, Some(&rope), None)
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
            x_in = want_global.reshape((b * s, n, c)).unwrap();
        }
        let stored: Vec<Tensor> = (0..cfg.depth)
            .map(|i| g(&format!("inter.aggregated_tokens.{i}")))
            .collect();

        // Camera head from the stored last layer.
        let pt = net.camera_head.pose_tokens(stored.last().unwrap()).unwrap();
        check(
            "camera_head.pose_tokens_normed",
            &pt,
            &g("inter.camera_head.pose_tokens_normed"),
            TOK,
            0.0,
        );
        let iters = net
            .camera_head
            .forward_batch(&g("inter.camera_head.pose_tokens_normed"))
            .unwrap();
        for (k, it) in iters.iter().enumerate() {
            check(
                &format!("pose_enc_iter.{k}"),
                it,
                &g(&format!("output.pose_enc_iter.{k}")),
                5e-6,
                0.0,
            );
        }

        // Pose decoding from the stored encoding.
        let enc: Vec<Vec<Vec<f32>>> = g("output.pose_enc").to_vec3().unwrap();
        let (mut ext, mut intr) = (Vec::new(), Vec::new());
        for e in &enc[0] {
            let d = decode(&e[..9].try_into().unwrap(), hh, ww);
            ext.extend(d.cam_from_world_3x4().iter().flatten().map(|&v| v as f32));
            let k = d.k();
            intr.extend([k[0], 0.0, k[2], 0.0, k[1], k[3], 0.0, 0.0, 1.0].map(|v| v as f32));
        }
        let dev = candle_core::Device::Cpu;
        check(
            "extrinsics",
            &Tensor::from_vec(ext, (b, s, 3, 4), &dev).unwrap(),
            &g("output.extrinsics"),
            1e-6,
            1e-6,
        );
        check(
            "intrinsics",
            &Tensor::from_vec(intr, (b, s, 3, 3), &dev).unwrap(),
            &g("output.intrinsics"),
            1e-6,
            1e-6,
        );

        // Depth head from the stored tokens, stage by stage.
        let dh = &net.depth_head;
        let feats = dh.features(&stored, cfg.patch_start(), hh, ww).unwrap();
        for (i, f) in feats.iter().enumerate() {
            check(
                &format!("depth_head.resize_layers.{i}"),
                f,
                &g(&format!("inter.depth_head.resize_layers.{i}.output")),
                TOK,
                1e-5,
            );
        }
        let stored_feats: Vec<Tensor> = (0..4)
            .map(|i| g(&format!("inter.depth_head.resize_layers.{i}.output")))
            .collect();
        let raw = dh.fuse(&stored_feats, hh, ww, None).unwrap();
        check(
            "depth_head.output_conv2",
            &raw,
            &g("inter.depth_head.scratch.output_conv2.output"),
            3.0 * TOK,
            1e-5,
        );
        let (depth, conf) = dh.forward(&stored, cfg.patch_start(), hh, ww).unwrap();
        check("depth", &depth, &g("output.depth"), 0.0, 1e-5);
        check("depth_conf", &conf, &g("output.depth_conf"), 0.0, 1e-5);

        // End to end from the images, 3x the tolerances.
        let out = net.forward_batch(&images).unwrap();
        for (i, tk) in out.tokens.iter().enumerate() {
            check(
                &format!("e2e aggregated_tokens.{i}"),
                tk,
                &stored[i],
                3.0 * TOK,
                0.0,
            );
        }
        check(
            "e2e pose_enc",
            out.pose_enc().unwrap(),
            &g("output.pose_enc"),
            1.5e-5,
            0.0,
        );
        check("e2e depth", &out.depth, &g("output.depth"), 0.0, 3e-5);
        check(
            "e2e depth_conf",
            &out.depth_conf,
            &g("output.depth_conf"),
            0.0,
            3e-5,
        );
        let _ = (CachePolicy::Unbounded, CameraStream::Upstream);
    }
}
