//! The refinement's medium estimate (`refinement::medium_init`) on frames made with the
//! formation model from a known homogeneous medium: albedo independent of depth, depths spread
//! over a range, open water at the top of some frames.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken inputs

use nemosplat_pipeline::refinement::medium_init::{estimate, FrameView, MIN_SAMPLES};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

// Two all-water frames of 64x48 hold more pixels than MIN_SAMPLES: the test below is refused
// for having no surface, not for being small.
const _: () = assert!(
    2 * 64 * 48 >= MIN_SAMPLES,
    "the all-water case is too small"
);

const BETA_D: [f32; 3] = [0.55, 0.30, 0.26];
const BETA_B: [f32; 3] = [0.30, 0.34, 0.28];

/// `frames` frames of `w x h`: the top `water_rows` rows open water (depth 0, colour `B_inf`
/// of the frame), below them surfaces at depths 1-9 with uniform albedo, quantised to 8 bits
/// as a recording is. Returns `(rgb, depth, b_inf)` per frame.
fn frames(seed: u64, frames: usize, water_rows: usize) -> Vec<(Vec<f32>, Vec<f32>, [f32; 3])> {
    frames_with(seed, frames, water_rows, [0.12, 0.42, 0.30], [0.0; 3])
}

/// [`frames`] with frame 0's veiling light `b_inf0` (red grows by 0.002 a frame) and the albedo
/// of channel `c` uniform in `[j_lo[c], 1)`.
fn frames_with(
    seed: u64,
    frames: usize,
    water_rows: usize,
    b_inf0: [f32; 3],
    j_lo: [f32; 3],
) -> Vec<(Vec<f32>, Vec<f32>, [f32; 3])> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (w, h) = (64, 48);
    (0..frames)
        .map(|f| {
            let b_inf = [b_inf0[0] + 0.002 * f as f32, b_inf0[1], b_inf0[2]];
            let mut rgb = vec![0.0; 3 * w * h];
            let mut depth = vec![0.0; w * h];
            for p in 0..w * h {
                let water = p / w < water_rows;
                let z: f32 = if water { 0.0 } else { rng.gen_range(1.0..9.0) };
                depth[p] = z;
                for c in 0..3 {
                    let v = if water {
                        b_inf[c]
                    } else {
                        let j: f32 = rng.gen_range(j_lo[c]..1.0);
                        j * (-BETA_D[c] * z).exp() + b_inf[c] * (1.0 - (-BETA_B[c] * z).exp())
                    };
                    rgb[3 * p + c] = (v * 255.0).round() / 255.0;
                }
            }
            (rgb, depth, b_inf)
        })
        .collect()
}

fn views(f: &[(Vec<f32>, Vec<f32>, [f32; 3])]) -> Vec<FrameView<'_>> {
    f.iter()
        .map(|(rgb, depth, _)| FrameView { rgb, depth })
        .collect()
}

#[test]
fn the_estimate_recovers_a_known_medium() {
    // Open water in frames 0-3 only (8 rows of 48); frames 4-5 show none; frame 5's "water"
    // (its top 8 rows, depth 0) is textured, as a network's false open water over coral is.
    let mut f = frames(7, 4, 8);
    f.extend(frames(8, 2, 0));
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for p in 0..64 * 8 {
        f[5].1[p] = 0.0;
        for c in 0..3 {
            f[5].0[3 * p + c] = rng.gen_range(0.0..0.3);
        }
    }
    let network = vec![[0.03, 0.25, 0.30]; f.len()];
    let est = estimate(&views(&f), &network).expect("an estimate");
    eprintln!("{est:?}");
    for (i, b) in est.b_inf.iter().enumerate() {
        let b = b.expect("every frame gets a veiling light");
        let want = if i < 4 {
            f[i].2
        } else {
            // Frames without open water take the mean of those with.
            let m = |c: usize| (0..4).map(|k| f[k].2[c]).sum::<f32>() / 4.0;
            [m(0), m(1), m(2)]
        };
        for c in 0..3 {
            assert!(
                (b[c] - want[c]).abs() < 2.0 / 255.0,
                "frame {i} channel {c}: B_inf {} against {}",
                b[c],
                want[c]
            );
        }
    }
    // Tolerances: the dark envelope is the 1st percentile of a uniform albedo (J ~ 0.01, not
    // 0), the fit a grid search; 15 % on both betas.
    for c in 0..3 {
        let rel = |a: f32, b: f32| (a - b).abs() / b;
        assert!(
            rel(est.beta_b[c], BETA_B[c]) < 0.15,
            "beta_B[{c}] {} against {}",
            est.beta_b[c],
            BETA_B[c]
        );
        assert!(
            rel(est.beta_d[c], BETA_D[c]) < 0.15,
            "beta_D[{c}] {} against {}",
            est.beta_d[c],
            BETA_D[c]
        );
    }
}

#[test]
fn without_open_water_the_veiling_light_stays_and_without_surface_nothing_is_estimated() {
    let f = frames(9, 3, 0);
    let network = vec![[0.1, 0.4, 0.3]; 3];
    let est = estimate(&views(&f), &network).expect("an estimate");
    assert!(
        est.b_inf.iter().all(Option::is_none),
        "no open water: the caller's B_inf stays, got {:?}",
        est.b_inf
    );
    // All open water: no surface pixel, no estimate.
    let all_water = frames(10, 2, 48);
    assert!(
        estimate(&views(&all_water), &network[..2]).is_none(),
        "an estimate from no surface pixel"
    );
    // Empty input.
    assert!(estimate(&[], &[]).is_none(), "an estimate from no frame");
}

#[test]
fn a_channel_the_dark_pixels_do_not_pin_takes_the_others_backscatter() {
    // Red veiling light 0.02 under surfaces whose red albedo is at least 0.4: even the darkest
    // red pixel at 9 m (0.4 e^-4.95 ~ 0.003 plus backscatter) is brighter than what the
    // backscatter curve can reach at its top, so red's fit saturates.
    let f = frames_with(11, 4, 8, [0.02, 0.42, 0.30], [0.4, 0.0, 0.0]);
    let network = vec![[0.02, 0.42, 0.30]; f.len()];
    let est = estimate(&views(&f), &network).expect("an estimate");
    eprintln!("{est:?}");
    let mean_gb = 0.5 * (est.beta_b[1] + est.beta_b[2]);
    assert!(
        (est.beta_b[0] - mean_gb).abs() < 1e-6,
        "red beta_B {} is not the mean of green and blue ({mean_gb})",
        est.beta_b[0]
    );
    for c in 1..3 {
        let rel = (est.beta_b[c] - BETA_B[c]).abs() / BETA_B[c];
        assert!(
            rel < 0.15,
            "beta_B[{c}] {} against {}",
            est.beta_b[c],
            BETA_B[c]
        );
    }
}
