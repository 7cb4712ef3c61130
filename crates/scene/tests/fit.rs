//! The colour fit (`nemosplat_scene::fit`): on a scene whose recorded frames were rendered from
//! known colours, it recovers frames that match (the problem is consistent, so the optimum has
//! zero residual), keeps the true colours when started there, and rejects bad input.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use nemosplat_medium::{form, Medium};
use nemosplat_scene::fit::{fit_colours, FitConfig, FitOrder, FitSpace, FitTarget};
use nemosplat_scene::gaussian::GaussianSet;
use nemosplat_scene::scene4d::{Content, Scene4D, SceneFrame, Water};
use nemosplat_splat::sh::SH_C0;
use nemosplat_splat::Camera;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const W: usize = 40;
const H: usize = 30;
const DEPTH: f32 = 2.0;

/// A fronto-parallel wall of overlapping Gaussians at depth 2 with random colours, one
/// dynamic Gaussian in frame 1, and two cameras a few centimetres apart.
fn scene(seed: u64) -> Scene4D {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut set = GaussianSet::default();
    let focal = 40.0f32;
    // A grid finer than the pixels (1.5 Gaussians per pixel), each about a pixel wide: every
    // pixel blends several of them, so the own-pixel colour is not the answer.
    let step = DEPTH / focal / 1.5;
    let (nx, ny) = (70, 54);
    for j in 0..ny {
        for i in 0..nx {
            let x = (i as f32 - nx as f32 / 2.0) * step;
            let y = (j as f32 - ny as f32 / 2.0) * step;
            set.means.extend_from_slice(&[x, y, DEPTH]);
            set.opacities.push(0.9);
            set.scales.extend_from_slice(&[step, step, step * 0.1]);
            set.rotations_xyzw.extend_from_slice(&[0.0, 0.0, 0.0, 1.0]);
            for _ in 0..3 {
                let c: f64 = rng.gen_range(0.1..0.9);
                set.harmonics.push(((c - 0.5) / SH_C0) as f32);
            }
        }
    }
    let fish = GaussianSet {
        means: vec![0.05, 0.0, 1.5],
        opacities: vec![0.95],
        scales: vec![0.04, 0.03, 0.03],
        rotations_xyzw: vec![0.0, 0.0, 0.0, 1.0],
        harmonics: vec![0.8, -0.5, 0.2],
        sh_degree: 0,
    };
    let medium = Medium::uniform(W, H, [0.4, 0.2, 0.1], [0.3, 0.3, 0.2], [0.1, 0.3, 0.4]);
    let frames = (0..2)
        .map(|i| {
            let mut camera = Camera::<f32>::looking_forward(W, H, focal);
            camera.cam_from_world[0][3] = -0.03 * i as f32;
            SceneFrame {
                camera,
                stamp: i as f64 * 0.1,
                medium: Some(medium.clone()),
            }
        })
        .collect();
    Scene4D::new(
        set,
        vec![GaussianSet::default(), fish],
        frames,
        100.0,
        Default::default(),
    )
}

/// The frames the true scene records (formation at the constant depth the fit is given).
fn recorded(s: &Scene4D) -> Vec<Vec<f32>> {
    let depth = vec![DEPTH; W * H];
    (0..2)
        .map(|i| {
            let r = s.render_frame(i, Water::Without).unwrap();
            form(&r.clean, &depth, s.frames[i].medium.as_ref().unwrap()).unwrap()
        })
        .collect()
}

fn max_err(s: &Scene4D, obs: &[Vec<f32>]) -> f32 {
    recorded(s)
        .iter()
        .flatten()
        .zip(obs.iter().flatten())
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()))
}

/// Per frame, the pixels no dynamic Gaussian reaches (alpha of the frame's dynamic set alone).
fn static_pixels(s: &Scene4D) -> Vec<Vec<bool>> {
    (0..s.frames.len())
        .map(|i| {
            let mut only = s.clone();
            only.set_static(GaussianSet::default());
            let r = only.render_frame(i, Water::Without).unwrap();
            r.alpha.iter().map(|&a| a < 1e-3).collect()
        })
        .collect()
}

fn targets<'a>(
    s: &'a Scene4D,
    obs: &'a [Vec<f32>],
    depth: &'a [f32],
    stat: &'a [Vec<bool>],
) -> Vec<FitTarget<'a>> {
    obs.iter()
        .zip(&s.frames)
        .zip(stat)
        .map(|((o, f), m)| FitTarget {
            observed: o,
            depth,
            medium: f.medium.as_ref().unwrap(),
            static_pixels: Some(m),
        })
        .collect()
}

fn mean_err(s: &Scene4D, obs: &[Vec<f32>]) -> f32 {
    let r = recorded(s);
    let n: usize = r.iter().map(Vec::len).sum();
    r.iter()
        .flatten()
        .zip(obs.iter().flatten())
        .map(|(a, b)| (a - b).abs())
        .sum::<f32>()
        / n as f32
}

#[test]
fn fit_recovers_frames_rendered_from_known_colours() {
    let orders = [FitOrder::Joint, FitOrder::StaticFirst, FitOrder::Combined];
    for (space, order) in [FitSpace::Observed, FitSpace::Restored]
        .into_iter()
        .flat_map(|s| orders.map(|o| (s, o)))
    {
        let truth = scene(3);
        let obs = recorded(&truth);
        let depth = vec![DEPTH; W * H];
        let stat = static_pixels(&truth);
        // Start from every Gaussian grey.
        let mut s = truth.clone();
        s.update_static(|set| set.harmonics.fill(0.0));
        for h in s.dynamic[1].harmonics.iter_mut() {
            *h = 0.0;
        }
        let before = max_err(&s, &obs);
        let report = fit_colours(
            &mut s,
            &targets(&truth, &obs, &depth, &stat),
            &FitConfig {
                iterations: 300,
                space,
                order,
                ..FitConfig::default()
            },
        )
        .unwrap();
        let after = max_err(&s, &obs);
        // Static-first: from the grey start of its static stage to the end of its second.
        let first = report.static_rms.first().copied().unwrap_or(report.rms[0]);
        let last = *report.rms.last().unwrap();
        assert!(
            before > 0.05,
            "{space:?} {order:?}: the grey start is far off ({before})"
        );
        assert!(
            last < first * 0.02,
            "{space:?} {order:?}: residual {first} -> {last}: the fit did not converge"
        );
        // Through the real rasterizer and formation model (not the fit's sparse maps).
        // Static-first cannot correct its frozen static colours for what the moving object's
        // fit needs at its border.
        let tol = if order == FitOrder::StaticFirst {
            1e-2
        } else {
            5e-3
        };
        assert!(
            after < tol,
            "{space:?} {order:?}: re-rendered frames off by {after} after the fit"
        );
        // The moving object's colour, seen in frame 1 only, is fitted too.
        assert!(
            (s.dynamic[1].harmonics[0] - truth.dynamic[1].harmonics[0]).abs() < 0.05,
            "{space:?} {order:?}: dynamic colour {} vs {}",
            s.dynamic[1].harmonics[0],
            truth.dynamic[1].harmonics[0]
        );
    }
}

#[test]
fn fit_started_at_the_truth_stays_there() {
    let truth = scene(4);
    let obs = recorded(&truth);
    let depth = vec![DEPTH; W * H];
    let stat = static_pixels(&truth);
    let mut s = truth.clone();
    let report = fit_colours(
        &mut s,
        &targets(&truth, &obs, &depth, &stat),
        &FitConfig::default(),
    )
    .unwrap();
    assert!(
        report.rms[0] < 1e-6,
        "zero residual at the truth ({})",
        report.rms[0]
    );
    assert!(
        max_err(&s, &obs) < 1e-4,
        "colours moved away from the truth"
    );
}

#[test]
fn bad_input_is_an_error() {
    let truth = scene(5);
    let obs = recorded(&truth);
    let depth = vec![DEPTH; W * H];
    let stat = static_pixels(&truth);
    let mut s = truth.clone();
    let t = targets(&truth, &obs, &depth, &stat);
    let e = fit_colours(&mut s, &t[..1], &FitConfig::default()).unwrap_err();
    assert!(e.to_string().contains("1 targets"), "{e}");
    let bad_configs = [
        (
            FitConfig {
                relaxation: 2.5,
                ..FitConfig::default()
            },
            "relaxation",
        ),
        (
            FitConfig {
                static_weight: 0.0,
                ..FitConfig::default()
            },
            "static weight",
        ),
    ];
    for (cfg, what) in bad_configs {
        let e = fit_colours(&mut s, &t, &cfg).unwrap_err();
        assert!(e.to_string().contains(what), "{e}");
    }
    let short = vec![0.5f32; 10];
    let mut bad = t.clone();
    bad[0].observed = &short;
    let e = fit_colours(&mut s, &bad, &FitConfig::default()).unwrap_err();
    assert!(e.to_string().contains("observed"), "{e}");
    let mut nan = obs[0].clone();
    nan[7] = f32::NAN;
    let mut bad = t.clone();
    bad[0].observed = &nan;
    let e = fit_colours(&mut s, &bad, &FitConfig::default()).unwrap_err();
    assert!(e.to_string().contains("NaN"), "{e}");
    let mut s3 = truth.clone();
    s3.update_static(|set| set.sh_degree = 1);
    let e = fit_colours(&mut s3, &t, &FitConfig::default()).unwrap_err();
    assert!(e.to_string().contains("degree"), "{e}");
}

/// The oracle's situation: in every frame, the frame's own copies of some static Gaussians
/// (a little nearer, nearly opaque) cover them, so the recorded frames say nothing of those
/// static colours. The joint fit leaves them where they started (grey); the static-only term
/// recovers them, and the frames are still reproduced.
#[test]
fn static_only_term_fits_static_colours_that_frame_gaussians_hide() {
    let mut truth = scene(6);
    truth.dynamic = vec![GaussianSet::default(), GaussianSet::default()];
    let obs = recorded(&truth);
    let depth = vec![DEPTH; W * H];
    let s0 = &truth.static_set();
    let mut cover = GaussianSet::default();
    for g in 0..s0.len() {
        let m = &s0.means[3 * g..3 * g + 3];
        if m[0].abs() < 0.3 && m[1].abs() < 0.2 {
            cover.means.extend(m.iter().map(|v| v * 0.98));
            cover.opacities.push(0.995);
            cover.scales.extend_from_slice(&s0.scales[3 * g..3 * g + 3]);
            cover
                .rotations_xyzw
                .extend_from_slice(&[0.0, 0.0, 0.0, 1.0]);
            cover.harmonics.extend_from_slice(&[0.0; 3]);
        }
    }
    assert!(
        cover.len() > 100,
        "the cover holds {} Gaussians",
        cover.len()
    );
    let mut start = truth.clone();
    start.update_static(|set| set.harmonics.fill(0.0));
    start.dynamic = vec![cover.clone(), cover];
    // No moving object: every pixel shows the static scene.
    let every = vec![vec![true; W * H]; 2];
    let t = targets(&truth, &obs, &depth, &every);
    // Mean error of the static set alone, seen from frame 0, against the truth.
    let static_err = |s: &Scene4D| {
        let view = |s: &Scene4D| {
            s.render(
                &s.frames[0].camera,
                Content::StaticOnly,
                Water::Without,
                None,
            )
            .unwrap()
            .clean
        };
        let (a, b) = (view(s), view(&truth));
        a.iter().zip(&b).map(|(a, b)| (a - b).abs()).sum::<f32>() / a.len() as f32
    };
    let grey = static_err(&start);
    let mut errs = Vec::new();
    for order in [FitOrder::Joint, FitOrder::StaticFirst, FitOrder::Combined] {
        let mut s = start.clone();
        let cfg = FitConfig {
            iterations: 300,
            order,
            ..FitConfig::default()
        };
        let report = fit_colours(&mut s, &t, &cfg).unwrap();
        assert_eq!(
            report.static_rms.is_empty(),
            order != FitOrder::StaticFirst,
            "{order:?}: static-stage residuals"
        );
        errs.push((mean_err(&s, &obs), static_err(&s)));
    }
    let [(j_frames, j_alone), (sf_frames, sf_alone), (c_frames, c_alone)] = errs[..] else {
        unreachable!()
    };
    // The cover (opacity 0.995, 2 % nearer) cannot copy the 0.9-opacity wall exactly, so no
    // order reproduces the frames exactly; the static-only term must cost them little.
    assert!(
        j_frames < 0.01,
        "joint: frames off by {j_frames} on average"
    );
    for (name, f) in [("static-first", sf_frames), ("combined", c_frames)] {
        assert!(
            f < j_frames + 0.005,
            "{name}: frames off by {f} on average (joint {j_frames})"
        );
    }
    assert!(
        j_alone > 0.1 * grey,
        "joint: the hidden static colours should stay near grey (static view off by {j_alone}, \
         {grey} at the start)"
    );
    for (name, a) in [("static-first", sf_alone), ("combined", c_alone)] {
        assert!(
            a < 0.1 * j_alone,
            "{name}: the static set alone is off by {a} (joint {j_alone})"
        );
    }
}
