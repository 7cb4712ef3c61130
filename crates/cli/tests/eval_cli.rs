//! `nemosplat synth` + `nemosplat eval` through the binary: a ground-truth folder against itself
//! gives ATE 0 and PSNR "inf"; against a perturbed copy it gives exactly what the (fixture-tested)
//! metric functions give on the same files; bad pairings fail naming the folder; `benchmark`
//! reports the restoration bound of the true medium.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

use nemosplat_data::io::{read_rgb, write_rgb_png};
use nemosplat_data::poses::read_trajectory as read_tum;
use nemosplat_eval::ate::{ate, Alignment};
use nemosplat_eval::image::{psnr, ssim_3dgs, ssim_skimage};
use nemosplat_eval::lpips::{default_weights_dir, Lpips, LpipsNet};
use std::path::Path;
use std::process::Command;

fn nemosplat(args: &[&str]) -> std::process::Output {
    let out = Command::new(env!("CARGO_BIN_EXE_nemosplat"))
        .args(args)
        .output()
        .unwrap();
    out
}

fn ok(args: &[&str]) -> String {
    let out = nemosplat(args);
    assert!(
        out.status.success(),
        "nemosplat {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// `nemosplat eval --pred PRED --gt GT --lpips none EXTRA...`.
fn eval_cmd(pred: &Path, gt: &Path, extra: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = [
        "eval",
        "--pred",
        pred.to_str().unwrap(),
        "--gt",
        gt.to_str().unwrap(),
    ]
    .iter()
    .map(|x| x.to_string())
    .collect();
    v.extend(
        ["--lpips", "none"]
            .iter()
            .chain(extra)
            .map(|x| x.to_string()),
    );
    v
}

fn run_eval(pred: &Path, gt: &Path, extra: &[&str]) -> std::process::Output {
    let args = eval_cmd(pred, gt, extra);
    let refs: Vec<&str> = args.iter().map(|x| x.as_str()).collect();
    nemosplat(&refs)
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

fn metrics(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap()
}

#[test]
fn eval_of_ground_truth_against_itself_and_a_perturbed_copy() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let gt = t.join("gt");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    ok(&[
        "synth",
        "--preset",
        "deepsea",
        "--frames",
        "9",
        "--size",
        "96x72",
        "--seed",
        "2",
        "--out",
        &s(&gt),
    ]);
    // A rerun without --force refuses and leaves the sequence alone.
    let again = nemosplat(&[
        "synth",
        "--preset",
        "deepsea",
        "--frames",
        "3",
        "--out",
        &s(&gt),
    ]);
    assert!(!again.status.success(), "existing output refused");
    assert!(
        String::from_utf8_lossy(&again.stderr).contains("already exists"),
        "says why"
    );

    // Against itself.
    let e1 = t.join("e1");
    let md = ok(&["eval", "--pred", &s(&gt), "--gt", &s(&gt), "--out", &s(&e1)]);
    assert!(
        md.contains("| Metrics |") && md.contains("inf"),
        "table printed: {md}"
    );
    let m = metrics(&e1);
    let seq = &m["sequences"][0];
    assert!(
        seq["ate"]["rmse"].as_f64().unwrap() < 1e-9,
        "ATE 0 on itself: {}",
        seq["ate"]
    );
    assert_eq!(seq["psnr"], "inf", "PSNR reported as inf");
    assert_eq!(m["average"]["psnr"], "inf", "average PSNR inf");
    assert_eq!(seq["ssim"].as_f64().unwrap(), 1.0, "SSIM 1");
    assert_eq!(seq["lpips"].as_f64().unwrap(), 0.0, "LPIPS 0");
    assert_eq!(
        m["settings"]["split"], "heldout",
        "novel views scored by default"
    );
    let table = std::fs::read_to_string(e1.join("table.md")).unwrap();
    assert!(
        table.contains("Deepsea") && table.contains("Average"),
        "Table-1 layout"
    );
    let plot = image::open(e1.join("trajectory_gt.png")).unwrap();
    assert_eq!((plot.width(), plot.height()), (720, 600), "trajectory plot");

    // A perturbed copy: noisy held-out images, a scaled, shifted and jittered trajectory.
    let pred = t.join("pred");
    copy_dir(&gt, &pred);
    let held = pred.join("heldout/images");
    let mut k = 0u32;
    for e in std::fs::read_dir(&held).unwrap() {
        let p = e.unwrap().path();
        let mut img = read_rgb(&p).unwrap();
        for v in img.data.iter_mut() {
            k = k.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            *v = (*v + ((k >> 8) as f32 / (1u32 << 24) as f32 - 0.5) * 0.1).clamp(0.0, 1.0);
        }
        write_rgb_png(&p, &img.data, img.width, img.height).unwrap();
    }
    let tum = pred.join("poses/tum.txt");
    let text: String = std::fs::read_to_string(&tum)
        .unwrap()
        .lines()
        .enumerate()
        .map(|(i, l)| {
            if l.starts_with('#') {
                return format!("{l}\n");
            }
            let mut v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            for (c, x) in v[1..4].iter_mut().enumerate() {
                *x = 2.5 * *x + 1.0 + 0.02 * ((i * 3 + c) as f64).sin();
            }
            let s: Vec<String> = v.iter().map(|x| format!("{x:.9}")).collect();
            format!("{}\n", s.join(" "))
        })
        .collect();
    std::fs::write(&tum, text).unwrap();
    std::fs::remove_dir_all(pred.join("poses/colmap")).unwrap();
    let e2 = t.join("e2");
    ok(&[
        "eval",
        "--pred",
        &s(&pred),
        "--gt",
        &s(&gt),
        "--out",
        &s(&e2),
    ]);
    let m = metrics(&e2);
    let seq = &m["sequences"][0];
    let want = ate(
        &read_tum(&gt.join("poses/tum.txt")).unwrap(),
        &read_tum(&tum).unwrap(),
        Alignment::Sim3,
        0.01,
    )
    .unwrap();
    let got = seq["ate"]["rmse"].as_f64().unwrap();
    assert!(
        (got - want.rmse).abs() <= 1e-9 * want.rmse.max(1e-3),
        "ATE {got} vs {}",
        want.rmse
    );
    assert!(
        want.rmse > 1e-3,
        "the perturbation is visible: {}",
        want.rmse
    );
    let scale = seq["ate"]["scale"].as_f64().unwrap();
    assert!(
        (scale - want.alignment.scale).abs() < 1e-9,
        "Sim(3) scale {scale}"
    );
    let lp = Lpips::load(LpipsNet::Alex, &default_weights_dir()).unwrap();
    let images = seq["images"].as_array().unwrap();
    assert_eq!(images.len(), 2, "held-out views of 9 frames every 4");
    for im in images {
        let name = im["name"].as_str().unwrap();
        let a = read_rgb(&pred.join(format!("heldout/images/{name}.png"))).unwrap();
        let b = read_rgb(&gt.join(format!("heldout/images/{name}.png"))).unwrap();
        let (ad, bd): (Vec<f64>, Vec<f64>) = (
            a.data.iter().map(|&v| v as f64).collect(),
            b.data.iter().map(|&v| v as f64).collect(),
        );
        let (w, h) = (a.width, a.height);
        let checks = [
            ("psnr", psnr(&ad, &bd).unwrap()),
            ("ssim", ssim_3dgs(&ad, &bd, w, h).unwrap()),
            ("ssim_skimage", ssim_skimage(&ad, &bd, w, h).unwrap()),
            ("lpips", lp.distance(&a.data, &b.data, w, h).unwrap()),
        ];
        for (key, want) in checks {
            let got = im[key].as_f64().unwrap();
            assert!((got - want).abs() <= 1e-12, "{name} {key}: {got} vs {want}");
        }
        assert!(im["psnr"].as_f64().unwrap() < 40.0, "noise lowers the PSNR");
    }
}

#[test]
fn eval_refuses_bad_pairings_naming_the_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let root = t.join("gt");
    for (name, preset) in [("a", "boulder"), ("b", "coral")] {
        ok(&[
            "synth",
            "--preset",
            preset,
            "--frames",
            "3",
            "--size",
            "64x48",
            "--out",
            &s(&root.join(name)),
        ]);
    }
    let pred = t.join("pred");
    copy_dir(&root.join("a"), &pred.join("a"));
    let out = run_eval(&pred, &root, &[]);
    assert!(!out.status.success(), "a missing prediction fails");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("missing prediction") && err.contains("pred/b"),
        "{err}"
    );
    copy_dir(&root.join("b"), &pred.join("b"));
    std::fs::remove_file(pred.join("b/images/000001.png")).unwrap();
    let out = run_eval(&pred, &root, &["--split", "frames"]);
    assert!(!out.status.success(), "a missing frame fails");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("000001.png"), "{err}");
    // Both sequences scored once the prediction is complete.
    copy_dir(&root.join("b"), &pred.join("b"));
    let out = run_eval(&pred, &root, &["--split", "frames"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let md = String::from_utf8_lossy(&out.stdout);
    assert!(
        md.contains("BoulderShore (a)") && md.contains("Coral (b)"),
        "{md}"
    );
}

fn stamps(seq: &Path) -> Vec<f64> {
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(seq.join("sequence.json")).unwrap()).unwrap();
    j["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["stamp"].as_f64().unwrap())
        .collect()
}

/// A sequence's `images/` keeps the sequence's timestamps; `--fps` sets them for any folder;
/// a reconstruction with timestamps 0, 1, 2, ... is paired with the ground truth by frame name,
/// saying so, instead of failing the ATE.
#[test]
fn timestamps_of_image_folders_and_pairing_by_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let gt = t.join("gt");
    ok(&[
        "synth",
        "--preset",
        "deepsea",
        "--frames",
        "6",
        "--size",
        "64x48",
        "--seed",
        "3",
        "--out",
        &s(&gt),
    ]);
    let truth = stamps(&gt);
    let from_images = t.join("from_images");
    ok(&[
        "reconstruct",
        &s(&gt.join("images")),
        "--model",
        "tiny",
        "--out",
        &s(&from_images),
    ]);
    assert_eq!(
        stamps(&from_images),
        truth,
        "SEQ/images keeps the sequence's timestamps"
    );

    // A plain folder of the same frames: one second a frame, or i / fps.
    let plain = t.join("plain");
    copy_dir(&gt.join("images"), &plain);
    let at_fps = t.join("at_fps");
    ok(&[
        "reconstruct",
        &s(&plain),
        "--model",
        "tiny",
        "--fps",
        "4",
        "--out",
        &s(&at_fps),
    ]);
    let want: Vec<f64> = (0..truth.len()).map(|i| i as f64 / 4.0).collect();
    assert_eq!(stamps(&at_fps), want, "--fps 4");
    let bad = nemosplat(&[
        "reconstruct",
        &s(&plain),
        "--model",
        "tiny",
        "--fps",
        "0",
        "--out",
        &s(&t.join("x")),
    ]);
    assert!(!bad.status.success(), "--fps 0 refused");
    assert!(!t.join("x").exists(), "nothing written for a refused --fps");

    let one_per_frame = t.join("one_per_frame");
    ok(&[
        "reconstruct",
        &s(&plain),
        "--model",
        "tiny",
        "--out",
        &s(&one_per_frame),
    ]);
    let out = run_eval(&one_per_frame, &gt, &["--out", &s(&t.join("ev"))]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("paired by frame name"),
        "the pairing is announced: {err}"
    );
}

/// `nemosplat benchmark` on a ground-truth sequence posing as its own reconstruction, with the
/// raw frames as its `restored/`: the restoration row equals its baseline, and the bound row
/// (the truth's depth and medium restoring the recorded frames) equals the same restoration
/// computed here from the data crate's files.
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
    let g = nemosplat_data::Sequence::open(&gt).unwrap();
    let mut want = 0.0;
    for i in 0..g.len() {
        let raw = g.rgb(nemosplat_data::Layer::Images, i).unwrap().data;
        let depth = g.depth(i).unwrap().unwrap();
        let m = g.medium(i).unwrap().unwrap();
        let j =
            nemosplat_medium::restore(&raw, &depth, &m, nemosplat_medium::DEFAULT_T_MIN).unwrap();
        let j: Vec<f32> = j.iter().map(|v| v.clamp(0.0, 1.0)).collect();
        let surface: Vec<bool> = g
            .mask(nemosplat_data::MaskKind::Water, i)
            .unwrap()
            .unwrap()
            .iter()
            .map(|w| !w)
            .collect();
        let clean = g.rgb(nemosplat_data::Layer::Clean, i).unwrap().data;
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
