//! `nemosplat benchmark` through the binary on a ground-truth sequence posing as its own
//! reconstruction, with the raw frames as its `restored/`: the restoration row then equals its
//! baseline, and the bound row (the truth's depth and medium restoring the recorded frames)
//! equals the same restoration computed here from the data crate's files.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

use nemosplat_data::{Layer, MaskKind, Sequence};
use std::path::Path;
use std::process::Command;

fn ok(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_nemosplat"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "nemosplat {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let q = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &q);
        } else {
            std::fs::copy(&p, &q).unwrap();
        }
    }
}

#[test]
fn the_benchmark_reports_the_restoration_bound_of_the_true_medium() {
    let tmp = tempfile::tempdir().unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let gt = tmp.path().join("gt");
    ok(&[
        "synth",
        "--preset",
        "coral",
        "--frames",
        "4",
        "--size",
        "64x48",
        "--heldout-every",
        "2",
        "--out",
        &s(&gt),
    ]);
    let pred = tmp.path().join("pred");
    copy_dir(&gt, &pred);
    copy_dir(&gt.join("images"), &pred.join("restored"));
    let out = tmp.path().join("bm");
    ok(&[
        "benchmark",
        "--pred",
        &s(&pred),
        "--gt",
        &s(&gt),
        "--out",
        &s(&out),
    ]);
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("benchmark.json")).unwrap())
            .unwrap();
    let row = &rows[0];
    let r = &row["restored_psnr"];
    assert_eq!(
        r["model"], r["baseline"],
        "raw frames as restored/ score as the raw input"
    );
    // The bound, computed here: the truth restores its own frames, scored on its surface.
    let g = Sequence::open(&gt).unwrap();
    let mut want = 0.0;
    for i in 0..g.len() {
        let raw = g.rgb(Layer::Images, i).unwrap().data;
        let depth = g.depth(i).unwrap().unwrap();
        let m = g.medium(i).unwrap().unwrap();
        let j =
            nemosplat_medium::restore(&raw, &depth, &m, nemosplat_medium::DEFAULT_T_MIN).unwrap();
        let j: Vec<f32> = j.iter().map(|v| v.clamp(0.0, 1.0)).collect();
        let surface: Vec<bool> = g
            .mask(MaskKind::Water, i)
            .unwrap()
            .unwrap()
            .iter()
            .map(|w| !w)
            .collect();
        let clean = g.rgb(Layer::Clean, i).unwrap().data;
        want += nemosplat_eval::image::masked_psnr(&j, &clean, Some(&surface));
    }
    want /= g.len() as f64;
    let got = row["restored_bound_psnr"].as_f64().expect("a bound");
    assert!(
        (got - want).abs() < 1e-9,
        "bound {got} against {want} computed from the files"
    );
    let raw = r["baseline"].as_f64().unwrap();
    assert!(
        got > raw + 3.0,
        "the true medium restores ({got:.2} dB) well above the raw frames ({raw:.2} dB)"
    );
    let md = std::fs::read_to_string(out.join("benchmark.md")).unwrap();
    assert!(
        md.contains("restored J with the true depth and medium")
            && md.contains(&format!("{got:.3}")),
        "{md}"
    );
}
