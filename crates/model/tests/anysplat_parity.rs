//! Parity of the Gaussian head with AnySplat on every case of `$NEMOSPLAT_FIXTURES/anysplat/`
//! (inputs from the StreamVGGT fixture, as the case json says), and the key manifest of the
//! full-size head.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

mod common;

use candle_core::{DType, Tensor};
use common::check;
use nemosplat_model::heads::gaussian_head::{GaussianHead, GaussianHeadConfig};
use nemosplat_model::{Checkpoint, ShapeRecorder, Vb};
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

pub fn anysplat_dir() -> PathBuf {
    common::fixture_dir().join("../anysplat")
}

fn load(p: &std::path::Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(p, &candle_core::Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Cases: every json with a `gaussian_param_head` config.
fn gs_cases() -> Vec<serde_json::Value> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(anysplat_dir()).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "json") {
            let j: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            if j["config"].get("gaussian_param_head").is_some() {
                out.push(j);
            }
        }
    }
    assert!(
        !out.is_empty(),
        "no Gaussian-head case in {}",
        anysplat_dir().display()
    );
    out
}

pub fn head_config(j: &serde_json::Value) -> GaussianHeadConfig {
    let c = &j["config"]["gaussian_param_head"];
    let a4 = |v: &serde_json::Value| -> [usize; 4] {
        let v: Vec<usize> = v
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as usize)
            .collect();
        [v[0], v[1], v[2], v[3]]
    };
    let out = c["output_dim"].as_u64().unwrap() as usize;
    let sh = (((out - 9) / 3) as f64).sqrt() as usize - 1;
    GaussianHeadConfig {
        features: c["features"].as_u64().unwrap() as usize,
        out_channels: a4(&c["out_channels"]),
        layer_idx: a4(&c["intermediate_layer_idx"]),
        head_features_1: c["head_features_1"].as_u64().unwrap() as usize,
        head_features_2: c["head_features_2"].as_u64().unwrap() as usize,
        sh_degree: sh,
    }
}

#[test]
fn gaussian_head_matches_every_case() {
    for j in gs_cases() {
        let name = j["name"].as_str().unwrap();
        eprintln!("== {name}");
        let t = load(&anysplat_dir().join(format!("{name}.safetensors")));
        let from = j["inputs_from"]["file"]
            .as_str()
            .unwrap()
            .split_whitespace()
            .next()
            .unwrap();
        let inp = load(&anysplat_dir().join(from));
        let map = &j["inputs_from"]["mapping"];
        let src = |k: &str| inp[map[k].as_str().unwrap()].clone();
        let cfg = head_config(&j);
        let ck = Checkpoint::from_tensors("fixture", t.clone(), DType::F32).strip_prefix("weights");
        let vb = Vb::new(&ck).pp("encoder").pp("gaussian_param_head");
        let dim_in = j["config"]["gaussian_param_head"]["dim_in"]
            .as_u64()
            .unwrap() as usize;
        let head = GaussianHead::load(&vb, dim_in, &cfg, 14).unwrap();
        ck.finish(&[]).unwrap();
        // `input.aggregated_tokens.i` maps to a pattern with `i` for the layer index.
        let pattern = map["input.aggregated_tokens.i"].as_str().unwrap();
        let stem = pattern.trim_end_matches('i');
        let depth = inp.keys().filter(|k| k.starts_with(stem)).count();
        assert!(depth > 0, "no token layers {pattern}");
        let tokens: Vec<Tensor> = (0..depth)
            .map(|i| inp[&format!("{stem}{i}")].clone())
            .collect();
        let images = src("input.images");
        let (_, _, _, hh, ww) = images.dims5().unwrap();
        let feats = head.dpt.features(&tokens, 5, hh, ww).unwrap();
        for (i, f) in feats.iter().enumerate() {
            check(
                &format!("resize_layers.{i}"),
                f,
                &t[&format!("inter.gs_head.resize_layers.{i}.output")],
                1e-5,
                1e-5,
            );
        }
        let raw = head.forward(&tokens, &images, 5).unwrap();
        for f in j["raw_gs_frames_stored"].as_array().unwrap() {
            let f = f.as_u64().unwrap() as usize;
            let got = raw.narrow(1, f, 1).unwrap().squeeze(1).unwrap();
            check(
                &format!("raw_gs.frame{f}"),
                &got,
                &t[&format!("output.raw_gs.frame{f}")],
                5e-5,
                0.0,
            );
        }
    }
}

#[test]
fn anysplat_head_parameters_equal_the_checkpoint_manifest() {
    let needed: BTreeMap<String, Vec<usize>> =
        common::read_manifest(&anysplat_dir().join("keys_full.txt"))
            .into_iter()
            .filter(|(_, _, status)| status == "needed(gs_head)")
            .map(|(k, s, _)| (k, s))
            .collect();
    assert_eq!(needed.len(), 64, "64 head keys");
    let rec = ShapeRecorder::default();
    GaussianHead::load(
        &Vb::new(&rec).pp("encoder").pp("gaussian_param_head"),
        2048,
        &GaussianHeadConfig::anysplat(),
        14,
    )
    .unwrap();
    assert_eq!(
        rec.keys.into_inner(),
        needed,
        "AnySplat head keys and shapes"
    );
}

#[test]
fn streamvggt_and_anysplat_checkpoints_load_into_the_whole_network() {
    use nemosplat_model::net::{NemoSplatConfig, NemoSplatNet};
    use nemosplat_model::{Composite, RandomInit};
    let j = gs_cases().into_iter().next().unwrap();
    let name = j["name"].as_str().unwrap();
    let gs = Checkpoint::from_tensors(
        "anysplat",
        load(&anysplat_dir().join(format!("{name}.safetensors"))),
        DType::F32,
    )
    .strip_prefix("weights");
    let inp_map = load(&anysplat_dir().join("../streamvggt/tiny_batch.safetensors"));
    let geo =
        Checkpoint::from_tensors("streamvggt", inp_map.clone(), DType::F32).strip_prefix("weights");
    let rest = RandomInit {
        seed: 1,
        dtype: DType::F32,
        device: candle_core::Device::Cpu,
    };
    let src = Composite {
        rules: vec![
            (
                "gaussian_param_head.".into(),
                "encoder.gaussian_param_head.".into(),
                &gs,
            ),
            ("aggregator.".into(), "aggregator.".into(), &geo),
            ("camera_head.".into(), "camera_head.".into(), &geo),
            ("depth_head.".into(), "depth_head.".into(), &geo),
            ("".into(), "".into(), &rest),
        ],
    };
    let net = NemoSplatNet::from_source(&src, &NemoSplatConfig::preset("tiny").unwrap()).unwrap();
    gs.finish(&[]).unwrap();
    geo.finish(&["point_head.", "track_head."]).unwrap();
    // End to end from the images through our aggregator and the loaded head.
    let images = inp_map["input.images"].clone();
    let out = net.geometry.forward_batch(&images).unwrap();
    let raw = net.gaussian_head.forward(&out.tokens, &images, 5).unwrap();
    let t = load(&anysplat_dir().join(format!("{name}.safetensors")));
    for f in 0..images.dim(1).unwrap() {
        let got = raw.narrow(1, f, 1).unwrap().squeeze(1).unwrap();
        check(
            &format!("e2e raw_gs.frame{f}"),
            &got,
            &t[&format!("output.raw_gs.frame{f}")],
            1.5e-4,
            0.0,
        );
    }
}
