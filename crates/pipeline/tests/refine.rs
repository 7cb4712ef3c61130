//! The guided filter (`nemosplat_pipeline::refine`): the integral-image version against the
//! direct window sums, its defining properties (a constant guide gives the box mean; an input
//! that is a linear function of the guide passes through; edges of the guide are followed),
//! and bad input.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use nemosplat_pipeline::refine::{guided_filter, guided_filter_reference};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random(w: usize, h: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let guide = (0..w * h * 3).map(|_| rng.gen::<f32>()).collect();
    let p = (0..w * h).map(|_| rng.gen::<f32>()).collect();
    (guide, p)
}

#[test]
fn fast_filter_equals_the_direct_window_sums() {
    // Odd sizes, radii below and beyond the image, several ridges.
    for (w, h, r, eps, seed) in [
        (13, 9, 1, 1e-3, 1),
        (17, 11, 3, 1e-5, 2),
        (8, 20, 5, 1e-2, 3),
        (6, 5, 9, 1e-4, 4),
    ] {
        let (guide, p) = random(w, h, seed);
        let fast = guided_filter(&guide, &p, w, h, r, eps).unwrap();
        let slow = guided_filter_reference(&guide, &p, w, h, r, eps).unwrap();
        let worst = fast
            .iter()
            .zip(&slow)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "{w}x{h} r {r} eps {eps}: off by {worst}");
    }
}

#[test]
fn constant_guide_gives_the_box_mean_of_the_input() {
    // With no colour variation a = 0 and b is the window mean; q is the mean of those means.
    let (w, h, r) = (7, 5, 1);
    let guide = vec![0.4f32; w * h * 3];
    let p: Vec<f32> = (0..w * h).map(|i| (i % 5) as f32 / 4.0).collect();
    let q = guided_filter(&guide, &p, w, h, r, 1e-3).unwrap();
    let mean = |x: usize, y: usize, v: &dyn Fn(usize, usize) -> f32| {
        let (mut s, mut n) = (0.0f32, 0.0f32);
        for yy in y.saturating_sub(r)..=(y + r).min(h - 1) {
            for xx in x.saturating_sub(r)..=(x + r).min(w - 1) {
                s += v(xx, yy);
                n += 1.0;
            }
        }
        s / n
    };
    for y in 0..h {
        for x in 0..w {
            let want = mean(x, y, &|xx, yy| mean(xx, yy, &|a, b| p[b * w + a]));
            let got = q[y * w + x];
            assert!(
                (got - want).abs() < 1e-5,
                "({x}, {y}): {got} against {want}"
            );
        }
    }
}

#[test]
fn input_linear_in_the_guide_passes_through() {
    // p = 0.2 + 0.5 R - 0.3 G + 0.4 B exactly: every window's regression recovers it, so the
    // output is p up to the ridge's shrinkage.
    let (w, h) = (16, 12);
    let (guide, _) = random(w, h, 9);
    let p: Vec<f32> = (0..w * h)
        .map(|q| 0.2 + 0.5 * guide[3 * q] - 0.3 * guide[3 * q + 1] + 0.4 * guide[3 * q + 2])
        .collect();
    assert!(p.iter().all(|v| (0.0..=1.0).contains(v)), "p in range");
    let q = guided_filter(&guide, &p, w, h, 3, 1e-7).unwrap();
    let worst = q
        .iter()
        .zip(&p)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-3, "off by {worst}");
}

#[test]
fn a_blurred_mask_snaps_to_the_guide_edge() {
    // A red disc on a blue background and a probability that is the disc blurred over ~6 px:
    // after filtering the mask at 0.5 is the disc, where the blurred one at 0.5 is not.
    let (w, h) = (48, 40);
    let (cx, cy, rad) = (20.0f32, 18.0f32, 9.0f32);
    let inside = |x: usize, y: usize| {
        let (dx, dy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
        (dx * dx + dy * dy).sqrt() < rad
    };
    let mut guide = vec![0.0f32; w * h * 3];
    let mut truth = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let q = y * w + x;
            truth[q] = inside(x, y);
            let c = if truth[q] {
                [0.9, 0.2, 0.1]
            } else {
                [0.1, 0.3, 0.8]
            };
            guide[3 * q..3 * q + 3].copy_from_slice(&c);
        }
    }
    // Soft probability with its centre 3 px off the disc's: a coarse network output.
    let p: Vec<f32> = (0..w * h)
        .map(|q| {
            let (x, y) = ((q % w) as f32 + 0.5, (q / w) as f32 + 0.5);
            let d = ((x - cx - 3.0).powi(2) + (y - cy).powi(2)).sqrt();
            0.9 / (1.0 + ((d - rad) / 2.0).exp())
        })
        .collect();
    let iou = |m: &[f32]| {
        let (mut i, mut u) = (0, 0);
        for (v, t) in m.iter().zip(&truth) {
            let b = *v >= 0.5;
            i += usize::from(b && *t);
            u += usize::from(b || *t);
        }
        i as f32 / u as f32
    };
    let q = guided_filter(&guide, &p, w, h, 8, 1e-5).unwrap();
    let (before, after) = (iou(&p), iou(&q));
    assert!(after > 0.95, "refined IoU {after} (before {before})");
    assert!(
        before < 0.8,
        "the test's input is off the edge: IoU {before}"
    );
}

#[test]
fn bad_input_is_an_error_naming_the_problem() {
    let (guide, p) = random(4, 3, 5);
    let e = guided_filter(&guide[..30], &p, 4, 3, 1, 1e-3).unwrap_err();
    assert!(e.to_string().contains("[H, W, 3]"), "{e}");
    let e = guided_filter(&guide, &p, 4, 3, 1, 0.0).unwrap_err();
    assert!(e.to_string().contains("eps"), "{e}");
    let e = guided_filter(&[], &[], 0, 0, 1, 1e-3).unwrap_err();
    assert!(e.to_string().contains("empty"), "{e}");
    let e = guided_filter_reference(&guide, &p[..5], 4, 3, 1, 1e-3).unwrap_err();
    assert!(e.to_string().contains("input 5"), "{e}");
}
