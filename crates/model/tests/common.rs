//! Shared helpers of the StreamVGGT parity tests: fixture discovery, the configuration of a case
//! from its json, tensor comparison.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use candle_core::{DType, Device, Tensor};
use nemosplat_model::streamvggt::config::{
    CameraHeadConfig, DptConfig, GeometryConfig, TokenizerConfig,
};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// `$NEMOSPLAT_FIXTURES/streamvggt` (default `../shared/fixtures`).
pub fn fixture_dir() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let base: PathBuf = match std::env::var_os("NEMOSPLAT_FIXTURES") {
        Some(p) if Path::new(&p).is_absolute() => p.into(),
        Some(p) => root.join(p),
        None => root.join("../shared/fixtures"),
    };
    base.join("streamvggt")
}

/// Every case json of the folder whose `mode` starts with `mode` (`batch` or `stream`).
pub fn cases(mode: &str) -> Vec<(String, serde_json::Value)> {
    let dir = fixture_dir();
    let mut out = Vec::new();
    for e in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "json") {
            let j: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            if j["mode"].as_str().is_some_and(|m| m.starts_with(mode)) && j.get("config").is_some()
            {
                out.push((j["name"].as_str().unwrap().to_string(), j));
            }
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    assert!(!out.is_empty(), "no {mode} case in {}", dir.display());
    out
}

/// All tensors of `NAME.safetensors`.
pub fn tensors(name: &str) -> HashMap<String, Tensor> {
    let p = fixture_dir().join(format!("{name}.safetensors"));
    candle_core::safetensors::load(&p, &Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn us(v: &serde_json::Value) -> usize {
    v.as_u64().unwrap() as usize
}

/// The configuration the case was made with.
pub fn config(j: &serde_json::Value) -> GeometryConfig {
    let c = &j["config"];
    let (a, d, cam, dpt) = (
        &c["aggregator"],
        &c["dino"],
        &c["camera_head"],
        &c["depth_head"],
    );
    let arr4 = |v: &serde_json::Value| -> [usize; 4] {
        let v: Vec<usize> = v.as_array().unwrap().iter().map(us).collect();
        [v[0], v[1], v[2], v[3]]
    };
    GeometryConfig {
        name: j["name"].as_str().unwrap().into(),
        img_size: us(&a["img_size"]),
        patch_size: us(&a["patch_size"]),
        input_width: us(&j["W"]),
        tokenizer: TokenizerConfig {
            embed_dim: us(&d["embed_dim"]),
            depth: us(&d["depth"]),
            num_heads: us(&d["num_heads"]),
            mlp_ratio: d["mlp_ratio"].as_f64().unwrap(),
            num_register_tokens: us(&d["num_register_tokens"]),
        },
        embed_dim: us(&a["embed_dim"]),
        depth: us(&a["depth"]),
        num_heads: us(&a["num_heads"]),
        mlp_ratio: a["mlp_ratio"].as_f64().unwrap(),
        num_register_tokens: us(&a["num_register_tokens"]),
        rope_freq: a["rope_freq"].as_f64().unwrap(),
        camera: CameraHeadConfig {
            trunk_depth: us(&cam["trunk_depth"]),
            num_heads: us(&cam["num_heads"]),
            mlp_ratio: cam["mlp_ratio"].as_f64().unwrap(),
            iterations: us(&cam["num_iterations"]),
        },
        dpt: DptConfig {
            features: us(&dpt["features"]),
            out_channels: arr4(&dpt["out_channels"]),
            layer_idx: arr4(&dpt["intermediate_layer_idx"]),
            head_features_2: us(&dpt["head_features_2"]),
        },
    }
}

/// `max |a - b|` and whether `|a - b| <= atol + rtol |b|` everywhere.
pub fn check(what: &str, a: &Tensor, b: &Tensor, atol: f64, rtol: f64) -> f64 {
    assert_eq!(a.dims(), b.dims(), "{what}: shape");
    let a: Vec<f64> = a
        .to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let b: Vec<f64> = b
        .to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let mut worst = 0.0f64;
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        let d = (x - y).abs();
        worst = worst.max(d);
        assert!(
            d <= atol + rtol * y.abs(),
            "{what}[{i}]: {x} vs {y} (|diff| {d:.3e} > atol {atol:.0e} + rtol {rtol:.0e})"
        );
    }
    eprintln!("{what}: max |diff| {worst:.3e}");
    worst
}

/// A `keys_full.txt` manifest: `(key, shape, status)` per line (`key<TAB>(d, ...)<TAB>numel<TAB>status`).
pub fn read_manifest(path: &Path) -> Vec<(String, Vec<usize>, String)> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|line| {
            let f: Vec<&str> = line.split('\t').collect();
            assert_eq!(f.len(), 4, "manifest line {line:?}");
            let shape = f[1]
                .trim_matches(|c| c == '(' || c == ')')
                .split(',')
                .filter(|s| !s.trim().is_empty())
                .map(|s| s.trim().parse().unwrap())
                .collect();
            (f[0].to_string(), shape, f[3].to_string())
        })
        .collect()
}
