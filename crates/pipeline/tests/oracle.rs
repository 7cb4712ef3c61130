//! Oracle mode end to end on small synthetic sequences: every output of the dataset layout is
//! written (all-or-nothing), it reads back as a sequence, and a single frame re-rendered from
//! its own Gaussians reproduces the recording (the per-pixel path is exact up to the
//! rasterizer's blur); the multi-frame scores are reported in the closing note.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken inputs

use nemosplat_data::{synthesise, Layer, Overwrite, Preset, Sequence, SynthConfig};
use nemosplat_pipeline::oracle::{reconstruct, score, OracleConfig};
use nemosplat_pipeline::outputs::write;

fn synth(dir: &std::path::Path, frames: usize) -> Sequence {
    let cfg = SynthConfig {
        frames,
        width: 160,
        height: 120,
        seed: 3,
        heldout_every: 2,
        ..SynthConfig::new(Preset::Boulder)
    };
    synthesise(&cfg, dir, Overwrite::Refuse, |_, _| {}).unwrap();
    Sequence::open(dir).unwrap()
}

#[test]
fn single_frame_reproduces_the_recording() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = synth(&tmp.path().join("gt"), 1);
    let rec = reconstruct(
        &gt,
        &OracleConfig {
            voxel_size: 0.002,
            ..OracleConfig::default()
        },
    )
    .unwrap();
    let out = tmp.path().join("out");
    write(&rec, &out, Overwrite::Refuse, |_, _| {}).unwrap();
    let s = score(&Sequence::open(&out).unwrap(), &gt).unwrap();
    eprintln!("{s:?}");
    assert!(s.observed_psnr >= 35.0, "I_obs {:.2} dB", s.observed_psnr);
    // Measured 48.3 dB here with the colour fit (32.1 dB with own-pixel colours); a broken
    // unprojection or partition gives ~20.
    assert!(s.clean_psnr >= 42.0, "J {:.2} dB", s.clean_psnr);
}

#[test]
fn colour_fit_sharpens_a_multi_frame_scene() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = synth(&tmp.path().join("gt"), 6);
    let mut scores = Vec::new();
    for (name, fit) in [
        ("own-pixel", None),
        ("fitted", OracleConfig::default().colour_fit),
    ] {
        let rec = reconstruct(
            &gt,
            &OracleConfig {
                colour_fit: fit,
                ..OracleConfig::default()
            },
        )
        .unwrap();
        let out = tmp.path().join(name);
        write(&rec, &out, Overwrite::Refuse, |_, _| {}).unwrap();
        let s = score(&Sequence::open(&out).unwrap(), &gt).unwrap();
        eprintln!("{name}: {s:?}");
        scores.push(s);
    }
    let (a, b) = (&scores[0], &scores[1]);
    assert!(
        b.clean_psnr >= a.clean_psnr + 6.0,
        "J {:.2} dB fitted vs {:.2} dB own-pixel",
        b.clean_psnr,
        a.clean_psnr
    );
    assert!(
        b.observed_psnr >= a.observed_psnr,
        "I_obs {:.2} dB fitted vs {:.2} dB own-pixel",
        b.observed_psnr,
        a.observed_psnr
    );
    let (na, nb) = (a.static_novel_psnr.unwrap(), b.static_novel_psnr.unwrap());
    assert!(
        nb >= na - 0.5,
        "static novel views {nb:.2} dB fitted vs {na:.2} dB own-pixel"
    );
}

#[test]
fn every_output_is_written_and_reads_back() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = synth(&tmp.path().join("gt"), 5);
    let rec = reconstruct(&gt, &OracleConfig::default()).unwrap();
    let out = tmp.path().join("out");
    let summary = write(&rec, &out, Overwrite::Refuse, |_, _| {}).unwrap();
    for o in &summary.outputs {
        assert!(out.join(o).exists(), "{o} written");
    }
    for f in [
        "scene/dynamic/000004.ply",
        "report/contact.png",
        "medium/000000.safetensors",
        "heldout/static/000001.png",
    ] {
        assert!(out.join(f).exists(), "{f} written");
    }
    let pred = Sequence::open(&out).unwrap();
    assert_eq!(pred.len(), 5, "frames");
    assert_eq!(pred.heldout().unwrap().unwrap().len(), 2, "novel views");
    pred.rgb(Layer::Static, 4).unwrap();
    let g = nemosplat_splat::ply::read_ply(&out.join("scene/static.ply")).unwrap();
    assert_eq!(g.len(), summary.static_gaussians, "static PLY");
    // A second run refuses to overwrite, and a failed write leaves the first intact.
    assert!(
        write(&rec, &out, Overwrite::Refuse, |_, _| {}).is_err(),
        "existing output refused"
    );
    assert!(Sequence::open(&out).is_ok(), "first output intact");
}
