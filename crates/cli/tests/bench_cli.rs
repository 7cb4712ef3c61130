//! `nemosplat bench model --export`: what the PyTorch twin (`scripts/bench_pytorch/`) reads. The
//! exported weights, loaded back by key into the geometry estimator, reproduce the exported
//! batch and streaming outputs bit for bit from the exported frames, and the JSON names the
//! machine.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

use candle_core::{DType, Device, Tensor};
use nemosplat_model::{CachePolicy, CameraStream, Checkpoint, GeometryConfig, GeometryNet};
use std::collections::HashMap;
use std::process::Command;

fn same(a: &Tensor, b: &Tensor, what: &str) {
    assert_eq!(a.dims(), b.dims(), "{what}: shape");
    let (a, b) = (
        a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
    );
    assert!(a == b, "{what}: values differ");
}

#[test]
fn the_export_reloads_into_the_same_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_nemosplat"))
        .args([
            "bench",
            "model",
            "--configs",
            "tiny",
            "--batch-frames",
            "2",
            "--batch-runs",
            "2",
            "--steps",
            "2",
            "--max-stream-s",
            "0",
            "--json",
            "--export",
        ])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "bench model: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(
        doc["machine"].as_str().unwrap().starts_with("machine: "),
        "the JSON names the machine: {doc}"
    );
    assert_eq!(
        doc["rows"][0]["config"], "tiny",
        "one row per configuration"
    );
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("tiny.json")).unwrap()).unwrap();
    assert_eq!(meta["steps"], 2, "settings recorded for the twin");
    let cfg: GeometryConfig = serde_json::from_value(meta["config"].clone()).unwrap();
    assert_eq!(cfg, GeometryConfig::tiny(), "the configuration round-trips");

    let all =
        candle_core::safetensors::load(dir.path().join("tiny.safetensors"), &Device::Cpu).unwrap();
    let is_data = |k: &str| {
        ["input.", "batch.", "stream."]
            .iter()
            .any(|p| k.starts_with(p))
    };
    let weights: HashMap<String, Tensor> = all
        .iter()
        .filter(|(k, _)| !is_data(k))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let ck = Checkpoint::from_tensors("export", weights, DType::F32);
    // Every exported weight is used, none is missing.
    let net = GeometryNet::from_checkpoint(&ck, &cfg).unwrap();
    let images = &all["input.images"];
    let b = net.forward_batch(images).unwrap();
    same(b.pose_enc().unwrap(), &all["batch.pose_enc"], "batch pose");
    same(&b.depth, &all["batch.depth"], "batch depth");
    same(&b.depth_conf, &all["batch.depth_conf"], "batch confidence");
    let mut st = net.stream(CameraStream::PerIteration, CachePolicy::Unbounded);
    for i in 0..3 {
        let img = images.get(0).unwrap().narrow(0, i % 2, 1).unwrap();
        let o = net.stream_step(&img, &mut st).unwrap();
        same(
            o.pose_enc().unwrap(),
            &all[&format!("stream.{i}.pose_enc")],
            "stream pose",
        );
        same(&o.depth, &all[&format!("stream.{i}.depth")], "stream depth");
    }
}
