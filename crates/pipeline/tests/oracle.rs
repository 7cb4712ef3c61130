//! Oracle mode end to end on small synthetic sequences: every output of the dataset layout is
//! written (all-or-nothing), it reads back as a sequence, and a single frame re-rendered from
//! its own Gaussians reproduces the recording (the per-pixel path is exact up to the
//! rasterizer's blur); the multi-frame scores are reported in the closing note.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken inputs

use nemosplat_data::{synthesise, Layer, Overwrite, Preset, Sequence, SynthConfig};
use nemosplat_pipeline::oracle::{reconstruct, score, OracleConfig};
use nemosplat_pipeline::outputs::write;
use nemosplat_scene::fit::{FitConfig, FitOrder};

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
    let fit = OracleConfig::default().colour_fit.unwrap();
    // Measured: joint 48.3 dB (32.1 dB with own-pixel colours; a broken unprojection or
    // partition gives ~20). Combined (the default) 35.8 dB: with a single view the static set
    // cannot both stand alone at the silhouettes and leave them to the frame's own Gaussians.
    for (order, min_j) in [(FitOrder::Joint, 42.0), (FitOrder::Combined, 35.0)] {
        let rec = reconstruct(
            &gt,
            &OracleConfig {
                voxel_size: 0.002,
                colour_fit: Some(FitConfig { order, ..fit }),
                ..OracleConfig::default()
            },
        )
        .unwrap();
        let out = tmp.path().join(format!("{order:?}"));
        write(&rec, &out, Overwrite::Refuse, |_, _| {}).unwrap();
        let s = score(&Sequence::open(&out).unwrap(), &gt).unwrap();
        eprintln!("{order:?}: {s:?}");
        assert!(
            s.observed_psnr >= 35.0,
            "{order:?}: I_obs {:.2} dB",
            s.observed_psnr
        );
        assert!(s.clean_psnr >= min_j, "{order:?}: J {:.2} dB", s.clean_psnr);
    }
}

#[test]
fn colour_fit_sharpens_a_multi_frame_scene() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = synth(&tmp.path().join("gt"), 6);
    let mut scores = Vec::new();
    let joint = OracleConfig::default().colour_fit.map(|f| FitConfig {
        order: FitOrder::Joint,
        ..f
    });
    for (name, fit) in [
        ("own-pixel", None),
        ("fitted", OracleConfig::default().colour_fit),
        ("joint", joint),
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
    // The static-only term (the default, combined) against the frames alone (joint): the
    // static set must stand on its own in novel views, at some cost to the frames (measured:
    // novel 21.96 vs 21.23 dB, J 43.44 vs 46.04 dB on these 6 frames).
    let c = &scores[2];
    let nc = c.static_novel_psnr.unwrap();
    assert!(
        nb >= nc,
        "static novel views {nb:.2} dB combined vs {nc:.2} dB joint"
    );
    assert!(
        b.clean_psnr >= c.clean_psnr - 3.5,
        "J {:.2} dB combined vs {:.2} dB joint",
        b.clean_psnr,
        c.clean_psnr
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

#[test]
fn silhouette_pixels_are_told_apart_by_side() {
    use nemosplat_pipeline::oracle::{depth_edges, pure_edges, EdgeSide};
    // Columns 0-2 at 1 m, 3-5 at 2 m, one column between at 1.5 m (a blend of the two).
    let (w, h) = (7, 3);
    let row = [1.0f32, 1.0, 1.0, 1.5, 2.0, 2.0, 2.0];
    let depth: Vec<f32> = (0..h).flat_map(|_| row).collect();
    let water = vec![false; w * h];
    let edges = depth_edges(&depth, w, h, 0.03);
    let sides = pure_edges(&depth, &water, &edges, w, h, 0.03);
    let got: Vec<Option<EdgeSide>> = sides[w..2 * w].to_vec();
    assert_eq!(
        got,
        vec![
            None,
            None,
            Some(EdgeSide::Near),
            None,
            Some(EdgeSide::Far),
            None,
            None
        ],
        "edges {:?}",
        &edges[w..2 * w]
    );
}
