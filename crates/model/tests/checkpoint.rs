//! Checkpoints: the `full` configuration asks for exactly the `needed` keys and shapes of the
//! public StreamVGGT checkpoint (`keys_full.txt`); a renamed, reshaped or unexpected tensor is
//! refused naming it; f16 and bf16 checkpoints load; the antialiased bicubic position-embedding
//! resize matches the reference on every target grid.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

mod common;

use candle_core::{DType, Device, Tensor};
use common::{cases, check, config, fixture_dir, tensors};
use nemosplat_model::streamvggt::tokenizer::Tokenizer;
use nemosplat_model::{Checkpoint, GeometryConfig, GeometryNet, ShapeRecorder};
use std::collections::{BTreeMap, HashMap};

#[test]
fn full_config_parameters_equal_the_checkpoint_manifest() {
    let path = fixture_dir().join("keys_full.txt");
    let mut needed = BTreeMap::new();
    let mut skipped = 0;
    for (key, shape, status) in common::read_manifest(&path) {
        if status == "needed" {
            needed.insert(key, shape);
        } else {
            assert!(
                key.starts_with("point_head.") || key.starts_with("track_head."),
                "{key} {status}"
            );
            skipped += 1;
        }
    }
    assert_eq!(needed.len(), 1341, "needed keys in the manifest");
    let rec = ShapeRecorder::default();
    GeometryNet::from_source(&rec, &GeometryConfig::full()).unwrap();
    let got = rec.keys.into_inner();
    let missing: Vec<&String> = needed.keys().filter(|k| !got.contains_key(*k)).collect();
    let extra: Vec<&String> = got.keys().filter(|k| !needed.contains_key(*k)).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "missing {missing:?}, extra {extra:?}"
    );
    for (k, s) in &needed {
        assert_eq!(&got[k], s, "shape of {k}");
    }
    let params: usize = got.values().map(|s| s.iter().product::<usize>()).sum();
    eprintln!(
        "full: {} tensors, {params} parameters; {skipped} point/track-head keys skipped",
        got.len()
    );
}

fn fixture_weights() -> (HashMap<String, Tensor>, GeometryConfig) {
    let (name, j) = cases("batch").into_iter().next().unwrap();
    let t = tensors(&name);
    let w: HashMap<String, Tensor> = t
        .into_iter()
        .filter_map(|(k, v)| k.strip_prefix("weights.").map(|s| (s.to_string(), v)))
        .collect();
    (w, config(&j))
}

fn load_err(w: HashMap<String, Tensor>, cfg: &GeometryConfig) -> String {
    let ck = Checkpoint::from_tensors("ckpt.safetensors", w, DType::F32);
    GeometryNet::from_checkpoint(&ck, cfg)
        .unwrap_err()
        .to_string()
}

#[test]
fn bad_checkpoints_are_refused_naming_the_key() {
    let (w, cfg) = fixture_weights();
    let key = "aggregator.global_blocks.1.attn.k_norm.weight";
    // Renamed.
    let mut r = w.clone();
    let t = r.remove(key).unwrap();
    r.insert("aggregator.global_blocks.1.attn.k_nrom.weight".into(), t);
    let e = load_err(r, &cfg);
    assert!(
        e.contains("ckpt.safetensors") && e.contains(&format!("missing key `{key}`")),
        "{e}"
    );
    // Reshaped.
    let mut r = w.clone();
    r.insert(
        key.into(),
        Tensor::zeros(17, DType::F32, &Device::Cpu).unwrap(),
    );
    let e = load_err(r, &cfg);
    assert!(
        e.contains(key) && e.contains("[17]") && e.contains("[16]"),
        "{e}"
    );
    // Unexpected (point and track heads are allowed).
    let mut r = w.clone();
    r.insert(
        "aggregator.extra_token".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    r.insert(
        "point_head.norm.weight".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    let e = load_err(r, &cfg);
    assert!(
        e.contains("1 unexpected key") && e.contains("aggregator.extra_token"),
        "{e}"
    );
    // A file that is not safetensors.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("broken.safetensors");
    std::fs::write(&p, b"not a checkpoint").unwrap();
    let e = GeometryNet::load(&p, &cfg, DType::F32, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("broken.safetensors"), "{e}");
}

#[test]
fn half_precision_checkpoints_load() {
    let (w, cfg) = fixture_weights();
    let dir = tempfile::tempdir().unwrap();
    let images = tensors("tiny_batch")["input.images"].clone();
    let reference = {
        let ck = Checkpoint::from_tensors("f32", w.clone(), DType::F32);
        GeometryNet::from_checkpoint(&ck, &cfg)
            .unwrap()
            .forward_batch(&images)
            .unwrap()
    };
    for dt in [DType::F16, DType::BF16] {
        let half: HashMap<String, Tensor> = w
            .iter()
            .map(|(k, v)| (k.clone(), v.to_dtype(dt).unwrap()))
            .collect();
        let p = dir.path().join(format!("{dt:?}.safetensors"));
        candle_core::safetensors::save(&half, &p).unwrap();
        let net = GeometryNet::load(&p, &cfg, DType::F32, &Device::Cpu).unwrap();
        let out = net.forward_batch(&images).unwrap();
        // Rounding the weights to 8 (bf16) or 11 (f16) bits moves the outputs a little, not much.
        let tol = if dt == DType::F16 { 0.05 } else { 0.5 };
        let d = check(
            &format!("{dt:?} depth"),
            &out.depth,
            &reference.depth,
            tol,
            0.1,
        );
        assert!(d > 0.0, "{dt:?} weights were really rounded");
    }
}

#[test]
fn gzipped_checkpoints_load_the_same_tensors() {
    use std::io::Write;
    let (w, _) = fixture_weights();
    let dir = tempfile::tempdir().unwrap();
    let plain = dir.path().join("model.safetensors");
    candle_core::safetensors::save(&w, &plain).unwrap();
    let gz = dir.path().join("model.safetensors.gz");
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    enc.write_all(&std::fs::read(&plain).unwrap()).unwrap();
    std::fs::write(&gz, enc.finish().unwrap()).unwrap();
    let a = Checkpoint::from_safetensors(&plain, DType::F32, &Device::Cpu).unwrap();
    let b = Checkpoint::from_safetensors(&gz, DType::F32, &Device::Cpu).unwrap();
    assert!(!w.is_empty(), "the fixture has weights");
    for (k, t) in &w {
        use nemosplat_model::Source;
        let (x, y) = (a.get(k, t.dims()).unwrap(), b.get(k, t.dims()).unwrap());
        let d = (x - y)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap();
        assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0, "{k}: values");
    }
    // Every key of the gzipped file was read: nothing extra, nothing missing.
    b.finish(&[]).unwrap();
    // The configuration beside either file is model.json.
    for p in [&plain, &gz] {
        assert_eq!(
            Checkpoint::config_beside(p),
            dir.path().join("model.json"),
            "{}",
            p.display()
        );
    }
    // A truncated or non-gzip file is refused naming it.
    let bad = dir.path().join("broken.safetensors.gz");
    std::fs::write(&bad, b"not gzip at all").unwrap();
    let e = Checkpoint::from_safetensors(&bad, DType::F32, &Device::Cpu).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("broken.safetensors.gz") && msg.contains("gzip"),
        "{msg}"
    );
    // A gzip bomb (256 MiB of zeros in ~250 KiB) is refused once it passes the bound, before
    // it is all in memory.
    let bomb = dir.path().join("bomb.safetensors.gz");
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    let zeros = vec![0u8; 1 << 20];
    for _ in 0..256 {
        enc.write_all(&zeros).unwrap();
    }
    std::fs::write(&bomb, enc.finish().unwrap()).unwrap();
    let msg = Checkpoint::from_safetensors(&bomb, DType::F32, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("bomb.safetensors.gz") && msg.contains("times its"),
        "{msg}"
    );
}

#[test]
fn pos_embed_resize_matches_every_target_grid() {
    let j: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture_dir().join("pos_embed_resize.json")).unwrap(),
    )
    .unwrap();
    let t = tensors("pos_embed_resize");
    let input = t["input.pos_embed"].clone();
    let c = input.dim(2).unwrap();
    let g = j["source_grid"][0].as_u64().unwrap() as usize;
    let dev = Device::Cpu;
    let z = |shape: &[usize]| Tensor::zeros(shape, DType::F32, &dev).unwrap();
    let tk = Tokenizer {
        patch_weight: z(&[c, 3, 14, 14]),
        patch_bias: z(&[c]),
        cls_token: z(&[1, 1, c]),
        pos_embed: input.clone(),
        register_tokens: z(&[1, 4, c]),
        mask_token: z(&[1, c]),
        blocks: vec![],
        norm: nemosplat_model::nn::ops::LayerNorm {
            weight: None,
            bias: None,
            eps: 1e-6,
        },
        patch: 14,
        grid: g,
    };
    let targets = j["targets"].as_object().unwrap();
    assert!(!targets.is_empty(), "no target grid in the fixture");
    let max = input
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64;
    for name in targets.keys() {
        let (h, w) = name.split_once('x').unwrap();
        let (h, w): (usize, usize) = (h.parse().unwrap(), w.parse().unwrap());
        let got = tk.pos_embed_for(h, w).unwrap();
        check(
            &format!("pos_embed {name}"),
            &got,
            &t[&format!("output.pos_embed_{name}")],
            2e-5 * max,
            0.0,
        );
    }
}

#[test]
fn preprocessing_sizes_resampling_and_intrinsics_mapping() {
    use nemosplat_model::streamvggt::preprocess::{input_size, preprocess};
    // StreamVGGT's rounding: 640x480 -> 518x392; 1920x1080 -> 518x294; portrait is cropped.
    assert_eq!(input_size(480, 640, 518, 14), (392, 392, 0), "4:3");
    assert_eq!(input_size(1080, 1920, 518, 14), (294, 294, 0), "16:9");
    assert_eq!(
        input_size(1920, 1080, 518, 14),
        (924, 518, 203),
        "portrait cropped"
    );
    // round half to even: 28 * 518/ (14 * 2 * 518 / 14 / 28.5) ... a height giving exactly x.5
    let (w, h) = (518usize, 273usize); // 273 / 14 = 19.5 -> 20 (even) -> 280
    assert_eq!(input_size(h, w, 518, 14).0, 280, "half to even");
    let (w, h) = (518usize, 259usize); // 18.5 -> 18
    assert_eq!(input_size(h, w, 518, 14).0, 252, "half to even (down)");
    // A constant image stays constant; a horizontal ramp stays monotone.
    let (hh, ww) = (48usize, 64usize);
    let flat = vec![0.25f32; 3 * hh * ww];
    let ramp: Vec<f32> = (0..hh * ww * 3)
        .map(|i| ((i / 3) % ww) as f32 / ww as f32)
        .collect();
    let (x, info) = preprocess(&[&flat, &ramp], hh, ww, 98, 14, &Device::Cpu).unwrap();
    assert_eq!(x.dims(), [2, 3, 70, 98], "resized to the model width");
    let c: Vec<f32> = x.get(0).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert!(
        c.iter().all(|v| (v - 0.25).abs() < 1e-6),
        "constant preserved"
    );
    let row: Vec<f32> = x
        .get(1)
        .unwrap()
        .get(0)
        .unwrap()
        .get(35)
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!(row.windows(2).all(|w| w[1] >= w[0] - 1e-6), "ramp monotone");
    // Intrinsics of the model input map back to the original pixels.
    let k_orig = [50.0, 50.0, 32.0, 24.0];
    let k_in = [
        k_orig[0] * info.scale.0,
        k_orig[1] * info.scale.1,
        k_orig[2] * info.scale.0,
        k_orig[3] * info.scale.1,
    ];
    let back = info.intrinsics_in_original(k_in);
    for (a, b) in back.iter().zip(&k_orig) {
        assert!((a - b).abs() < 1e-9, "intrinsics round trip {back:?}");
    }
    let bad = preprocess(&[&flat, &flat[..10]], hh, ww, 98, 14, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(bad.contains("frame 1"), "{bad}");
}
