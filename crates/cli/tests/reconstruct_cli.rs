//! `nemosplat reconstruct` through the binary: the network path (seeded random `tiny` weights)
//! and the oracle path run end to end on a short synthetic sequence, write every listed output,
//! and `nemosplat eval` scores the result against the ground truth; a bad input fails before
//! anything is written.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::Command;

fn run(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_nemosplat"))
        .args(args)
        .output()
        .unwrap()
}

fn ok(args: &[&str]) -> String {
    let o = run(args);
    assert!(
        o.status.success(),
        "nemosplat {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// `restored/` is the recorded frame through the inverse formation model with the written
/// depth and medium (to the 8-bit step), black on predicted open water.
fn restored_inverts_the_formation_model(pred: &Path, gt: &Path) {
    use nemosplat_data::{Layer, MaskKind, Sequence};
    let (p, g) = (Sequence::open(pred).unwrap(), Sequence::open(gt).unwrap());
    for i in [0, p.len() - 1] {
        let input = g.rgb(Layer::Images, i).unwrap().data;
        let depth = p.depth(i).unwrap().unwrap();
        let medium = p.medium(i).unwrap().unwrap();
        let water = p.mask(MaskKind::Water, i).unwrap().unwrap();
        let want = nemosplat_medium::restore(&input, &depth, &medium, 0.05).unwrap();
        let got = p.rgb(Layer::Restored, i).unwrap().data;
        let mut worst = 0.0f32;
        for (px, &wt) in water.iter().enumerate() {
            for c in 0..3 {
                let w = if wt {
                    0.0
                } else {
                    want[3 * px + c].clamp(0.0, 1.0)
                };
                worst = worst.max((got[3 * px + c] - w).abs());
            }
        }
        assert!(
            worst <= 0.5 / 255.0 + 1e-4,
            "frame {i}: restored off by {worst}"
        );
    }
}

#[test]
fn network_and_oracle_reconstructions_run_end_to_end() {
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
        "112x84",
        "--out",
        &s(&gt),
    ]);
    let net = tmp.path().join("net");
    let msg = ok(&["reconstruct", &s(&gt), "--model", "tiny", "--out", &s(&net)]);
    assert!(
        msg.contains("s/frame") && msg.contains("peak heap"),
        "{msg}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(net.join("summary.json")).unwrap()).unwrap();
    for o in summary["summary"]["outputs"].as_array().unwrap() {
        assert!(net.join(o.as_str().unwrap()).exists(), "{o} written");
    }
    assert_eq!(summary["provenance"]["mode"], "network", "provenance");
    restored_inverts_the_formation_model(&net, &gt);
    // The re-rendered frames, and the restored ones against the clean truth.
    for layer in ["images", "restored"] {
        let md = ok(&[
            "eval",
            "--pred",
            &s(&net),
            "--gt",
            &s(&gt),
            "--lpips",
            "none",
            "--split",
            "frames",
            "--layer",
            layer,
            "--out",
            &s(&tmp.path().join(format!("e_{layer}"))),
        ]);
        assert!(
            md.contains("| Metrics |") && md.contains("PSNR"),
            "eval reads the reconstruction's {layer}/: {md}"
        );
    }

    let prompted = tmp.path().join("prompted");
    let msg = ok(&[
        "reconstruct",
        &s(&gt),
        "--model",
        "tiny",
        "--prompt",
        "fish",
        "--mask-refine",
        "off",
        "--out",
        &s(&prompted),
    ]);
    assert!(msg.contains("s/frame"), "{msg}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(prompted.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(
        summary["provenance"]["prompt_text"], "fish",
        "prompt recorded"
    );
    let outputs: Vec<&str> = summary["summary"]["outputs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| o.as_str().unwrap())
        .collect();
    for o in ["masks/dynamic_base_prob/", "masks/semantic_prob/"] {
        assert!(outputs.contains(&o), "{o} listed with a prompt");
        assert!(prompted.join(o).join("000003.png").exists(), "{o} written");
    }
    assert!(
        !net.join("masks/semantic_prob").exists(),
        "no semantic map without a prompt"
    );
    // Unrefined, the written probability is the paper's fusion of the two written inputs (to
    // the 8-bit steps; away from 0 and 1, where the log-odds amplify them).
    let seq = nemosplat_data::Sequence::open(&prompted).unwrap();
    let fusion = nemosplat_model::heads::disentangler::FusionConfig::default();
    let (base, sem) = seq.prompt_maps(0).unwrap().unwrap();
    let want = nemosplat_model::heads::disentangler::fuse_logits(&base, Some(&sem), &fusion);
    let got = seq.dynamic_prob(0).unwrap().unwrap();
    let (mut worst, mut n) = (0.0f32, 0);
    for ((g, w), b) in got.iter().zip(&want).zip(&base) {
        if (0.05..=0.95).contains(b) {
            worst = worst.max((g - w).abs());
            n += 1;
        }
    }
    assert!(
        n > 0 && worst <= 3.0 / 255.0,
        "fusion off by {worst} on {n} pixels"
    );

    let orc = tmp.path().join("oracle");
    let msg = ok(&[
        "reconstruct",
        &s(&gt),
        "--oracle",
        &s(&gt),
        "--out",
        &s(&orc),
    ]);
    assert!(msg.contains("oracle: re-rendered I_obs"), "{msg}");
    assert!(
        orc.join("heldout/static/000000.png").exists(),
        "novel views"
    );

    // Bad input: nothing is written.
    let bad = tmp.path().join("bad");
    let o = run(&[
        "reconstruct",
        "/no/such/video.mp4",
        "--model",
        "tiny",
        "--out",
        &s(&bad),
    ]);
    assert!(!o.status.success(), "missing input fails");
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("/no/such/video.mp4"),
        "names the input"
    );
    assert!(!bad.exists(), "no output for a bad input");
    // Without --model the shipped model is used; when it is missing, the error names it and
    // the alternatives, and nothing is written.
    let o = Command::new(env!("CARGO_BIN_EXE_nemosplat"))
        .args(["reconstruct", &s(&gt), "--out", &s(&bad)])
        .env("NEMOSPLAT_MODEL", "/no/such/model.safetensors")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("/no/such/model.safetensors")
            && err.contains("--model"),
        "a missing shipped model is named: {err}"
    );
    assert!(!bad.exists(), "no output without a model");
    // A threshold outside (0, 1] is refused before anything is written.
    let o = run(&[
        "reconstruct",
        &s(&gt),
        "--model",
        "tiny",
        "--tau",
        "1.5",
        "--out",
        &s(&bad),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("--tau") && err.contains("1.5"),
        "a bad --tau is named: {err}"
    );
    assert!(!bad.exists(), "no output for a bad threshold");
    for (flag, v) in [("--mask-refine-radius", "0"), ("--mask-refine-eps", "0")] {
        let o = run(&[
            "reconstruct",
            &s(&gt),
            "--model",
            "tiny",
            flag,
            v,
            "--out",
            &s(&bad),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains(flag),
            "a bad {flag} is named: {err}"
        );
        assert!(!bad.exists(), "no output for a bad {flag}");
    }
}

#[test]
fn refine_and_holdout_options_are_checked_before_any_output() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let s = |p: &Path| p.display().to_string();
    // A folder that is not a reconstruction.
    let not_rec = tmp.path().join("frames");
    std::fs::create_dir_all(&not_rec).unwrap();
    let o = run(&["refine", &s(&not_rec), "--out", &s(&out)]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "refine on a plain folder must fail");
    assert!(err.contains("not a reconstruction"), "{err}");
    assert!(!out.exists(), "nothing may be written");
    // Bad refinement options, refused before the network runs.
    for bad in [
        vec!["--refine-steps", "0"],
        vec!["--refine-time=-3"],
        vec!["--holdout-every", "1"],
    ] {
        let mut args = vec![
            "refine",
            not_rec.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend(bad.iter().copied());
        let o = run(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{bad:?} must be refused");
        let flag = bad[0].split('=').next().unwrap_or(bad[0]);
        assert!(err.contains(flag), "{bad:?}: {err}");
        assert!(!out.exists(), "{bad:?}: nothing may be written");
    }
}
