//! The colour fit (`nemosplat_scene::fit`): on a scene whose recorded frames were rendered from
//! known colours, it recovers frames that match (the problem is consistent, so the optimum has
//! zero residual), keeps the true colours when started there, and rejects bad input.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use nemosplat_medium::{form, Medium};
use nemosplat_scene::fit::{fit_colours, FitConfig, FitSpace, FitTarget};
use nemosplat_scene::gaussian::GaussianSet;
use nemosplat_scene::scene4d::{Scene4D, SceneFrame, Water};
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
    Scene4D {
        static_set: set,
        dynamic: vec![GaussianSet::default(), fish],
        frames,
        water_depth: 100.0,
    }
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

fn targets<'a>(s: &'a Scene4D, obs: &'a [Vec<f32>], depth: &'a [f32]) -> Vec<FitTarget<'a>> {
    obs.iter()
        .zip(&s.frames)
        .map(|(o, f)| FitTarget {
            observed: o,
            depth,
            medium: f.medium.as_ref().unwrap(),
        })
        .collect()
}

#[test]
fn fit_recovers_frames_rendered_from_known_colours() {
    for space in [FitSpace::Observed, FitSpace::Restored] {
        let truth = scene(3);
        let obs = recorded(&truth);
        let depth = vec![DEPTH; W * H];
        // Start from every Gaussian grey.
        let mut s = truth.clone();
        for h in s.static_set.harmonics.iter_mut() {
            *h = 0.0;
        }
        for h in s.dynamic[1].harmonics.iter_mut() {
            *h = 0.0;
        }
        let before = max_err(&s, &obs);
        let report = fit_colours(
            &mut s,
            &targets(&truth, &obs, &depth),
            &FitConfig {
                iterations: 300,
                space,
                ..FitConfig::default()
            },
        )
        .unwrap();
        let after = max_err(&s, &obs);
        let (first, last) = (report.rms[0], *report.rms.last().unwrap());
        assert!(
            before > 0.05,
            "{space:?}: the grey start is far off ({before})"
        );
        assert!(
            last < first * 0.02,
            "{space:?}: residual {first} -> {last}: the fit did not converge"
        );
        // Through the real rasterizer and formation model (not the fit's sparse maps).
        assert!(
            after < 5e-3,
            "{space:?}: re-rendered frames off by {after} after the fit"
        );
        // The moving object's colour, seen in frame 1 only, is fitted too.
        assert!(
            (s.dynamic[1].harmonics[0] - truth.dynamic[1].harmonics[0]).abs() < 0.05,
            "{space:?}: dynamic colour {} vs {}",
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
    let mut s = truth.clone();
    let report = fit_colours(
        &mut s,
        &targets(&truth, &obs, &depth),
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
    let mut s = truth.clone();
    let t = targets(&truth, &obs, &depth);
    let e = fit_colours(&mut s, &t[..1], &FitConfig::default()).unwrap_err();
    assert!(e.to_string().contains("1 targets"), "{e}");
    let e = fit_colours(
        &mut s,
        &t,
        &FitConfig {
            relaxation: 2.5,
            ..FitConfig::default()
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("relaxation"), "{e}");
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
    s3.static_set.sh_degree = 1;
    let e = fit_colours(&mut s3, &t, &FitConfig::default()).unwrap_err();
    assert!(e.to_string().contains("degree"), "{e}");
}
