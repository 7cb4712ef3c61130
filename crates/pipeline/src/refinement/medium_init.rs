//! The refined medium's starting point estimated from the recorded frames and the depth the
//! scene follows (Sea-thru, Akkaynak & Treibitz, CVPR 2019, reduced to a homogeneous medium
//! with one `beta_D` and one `beta_B` per channel), instead of the network's medium maps.
//!
//! Why: the shipped network's medium does not agree with its own masks. On the demo's Coral
//! sequence its `B_inf` is (0.03, 0.25, 0.30) while the pixels it marks as open water are
//! (0.12, 0.41, 0.29) (the true veiling light), and its blue `beta_D` is 0.01 per unit (no
//! attenuation): the refinement started there paints the open water with Gaussians and restores
//! almost nothing (`docs/BENCHMARKS.md`, 2026-12-21).
//!
//! The estimate, from the fitted frames only (a held-out frame's pixels stay unused):
//! 1. `B_inf` per frame: the per-channel median of the frame's open-water pixels (the network's
//!    water mask, depth `<= 0`) where they are at least [`MIN_WATER_FRACTION`] of the frame and
//!    as uniform as open water is (mean absolute deviation from the median at most
//!    [`MAX_WATER_SPREAD`]: 0.001-0.014 on the synthetic presets' open water, 0.04-0.08 on the
//!    coral shadows the shipped network marks as water in `wat3r_reef`); the mean of those
//!    frames for the others; the network's when no frame shows open water.
//! 2. `beta_B`: the darkest pixels at each depth hold backscatter alone (`J ~ 0`), so the 1st
//!    percentile of each of [`BINS`] depth bins is fitted with `B_inf (1 - exp(-beta_B z))` by
//!    a search over `beta_B z_med` on a log grid. A channel whose best fit is the grid's top
//!    (its dark envelope at or above its `B_inf` at every depth: the data do not pin it) takes
//!    the mean of the channels that are pinned.
//! 3. `beta_D`: with the backscatter removed the mean signal of a depth bin is
//!    `mean(J) exp(-beta_D z)` when the scene's albedo does not depend on its distance, so
//!    `-beta_D` is the slope of a line through `(z, ln mean(I - B))` over the bins.
//!    Of the bin statistics tried on Coral (mean, median, 90th and 99th percentile) the mean
//!    restored best (15.7 dB against 14.0, 15.4 and 12.1).
//!
//! Both betas are clamped to `[1e-3, 10] / z_med`; with fewer than [`MIN_SAMPLES`] surface
//! pixels nothing is estimated.

/// Frames whose open water covers less than this fraction of the frame take the mean `B_inf`.
pub const MIN_WATER_FRACTION: f64 = 0.005;
/// Open water whose colours deviate more than this from their median (mean over the pixels
/// and channels) is not open water.
pub const MAX_WATER_SPREAD: f32 = 0.03;
/// Depth bins between the 2nd and 98th percentile of the surface depth.
pub const BINS: usize = 20;
/// Fewer surface samples than this and the network's medium stays.
pub const MIN_SAMPLES: usize = 2000;
/// At most this many surface samples (a fixed stride over the fitted frames' pixels).
const MAX_SAMPLES: usize = 400_000;

/// The estimated medium: `b_inf` for every frame given (`None` where it keeps the caller's),
/// `beta_d` and `beta_b` per channel, per unit of the given depth.
#[derive(Clone, Debug, PartialEq)]
pub struct MediumEstimate {
    pub b_inf: Vec<Option<[f32; 3]>>,
    pub beta_d: [f32; 3],
    pub beta_b: [f32; 3],
}

/// One frame's input: recorded colour `rgb: [H, W, 3]` in [0, 1] and `depth: [H, W]`, `<= 0` on
/// open water.
#[derive(Clone, Copy, Debug)]
pub struct FrameView<'a> {
    pub rgb: &'a [f32],
    pub depth: &'a [f32],
}

/// Per-channel median of `px` (`[N, 3]` flattened), `None` when empty.
fn median3(px: &[f32]) -> Option<[f32; 3]> {
    if px.is_empty() {
        return None;
    }
    let mut out = [0.0; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let mut v: Vec<f32> = px.iter().skip(c).step_by(3).copied().collect();
        let mid = v.len() / 2;
        v.select_nth_unstable_by(mid, f32::total_cmp);
        *o = v[mid];
    }
    Some(out)
}

/// `B_inf` of each frame from its open water (step 1 above); `None` for frames without.
fn veiling_light(frames: &[FrameView<'_>]) -> Vec<Option<[f32; 3]>> {
    frames
        .iter()
        .map(|f| {
            let n = f.depth.len();
            let water: Vec<f32> = f
                .depth
                .iter()
                .enumerate()
                .filter(|(_, &d)| d <= 0.0)
                .flat_map(|(p, _)| f.rgb[3 * p..3 * p + 3].iter().copied())
                .collect();
            if ((water.len() / 3) as f64) < MIN_WATER_FRACTION * n as f64 {
                return None;
            }
            let m = median3(&water)?;
            let spread = water
                .chunks_exact(3)
                .map(|px| (0..3).map(|c| (px[c] - m[c]).abs()).sum::<f32>() / 3.0)
                .sum::<f32>()
                / (water.len() / 3) as f32;
            (spread <= MAX_WATER_SPREAD).then_some(m)
        })
        .collect()
}

/// One depth bin's statistics: mean depth, per-channel 1st percentile and mean colour.
struct Bin {
    z: f64,
    dark: [f64; 3],
    mean: [f64; 3],
}

/// Surface samples `(z, rgb)` of every frame, a fixed stride apart, finite and in range.
fn surface_samples(frames: &[FrameView<'_>]) -> Vec<(f32, [f32; 3])> {
    let total: usize = frames
        .iter()
        .map(|f| f.depth.iter().filter(|&&d| d > 0.0).count())
        .sum();
    let stride = total.div_ceil(MAX_SAMPLES).max(1);
    let mut out = Vec::with_capacity(total / stride + 1);
    let mut k = 0usize;
    for f in frames {
        for (p, &d) in f.depth.iter().enumerate() {
            if !(d > 0.0 && d.is_finite()) {
                continue;
            }
            if k.is_multiple_of(stride) {
                let c = &f.rgb[3 * p..3 * p + 3];
                if c.iter().all(|v| v.is_finite()) {
                    out.push((d, [c[0], c[1], c[2]]));
                }
            }
            k += 1;
        }
    }
    out
}

/// [`BINS`] equal-count bins between the 2nd and 98th percentile of depth.
fn depth_bins(mut s: Vec<(f32, [f32; 3])>) -> Vec<Bin> {
    s.sort_by(|a, b| a.0.total_cmp(&b.0));
    let lo = s.len() * 2 / 100;
    let hi = s.len() * 98 / 100;
    let inner = &s[lo..hi];
    let per = inner.len() / BINS;
    (0..BINS)
        .filter_map(|b| {
            let part = &inner[b * per..(b + 1) * per];
            if part.is_empty() {
                return None;
            }
            let z = part.iter().map(|p| f64::from(p.0)).sum::<f64>() / part.len() as f64;
            let mut dark = [0.0; 3];
            let mut mean = [0.0; 3];
            for c in 0..3 {
                let mut v: Vec<f32> = part.iter().map(|p| p.1[c]).collect();
                mean[c] = v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len() as f64;
                let q = v.len() / 100;
                v.select_nth_unstable_by(q, f32::total_cmp);
                dark[c] = f64::from(v[q]);
            }
            Some(Bin { z, dark, mean })
        })
        .collect()
}

/// Grid points of [`fit_backscatter`]'s search over `beta_B z_med` in `[e^-5, e^4]`.
const GRID: usize = 400;

/// `beta_B` of channel `c` (step 2): the grid value of `beta_B z_med` in `[e^-5, e^4]` whose
/// curve `b_inf (1 - exp(-beta_B z))` lies closest to the bins' dark envelope; `None` when the
/// best is the grid's top, i.e. the envelope is at or above `b_inf` at every depth (a channel
/// whose veiling light is darker than its darkest surfaces, red in most water: boulder_201's
/// red `B_inf` is 0.06), where the data do not pin `beta_B`.
fn fit_backscatter(bins: &[Bin], b_inf: f64, c: usize, z_med: f64) -> Option<f64> {
    let cost = |k: f64| -> f64 {
        bins.iter()
            .map(|b| (b_inf * (1.0 - (-k * b.z).exp()) - b.dark[c]).powi(2))
            .sum()
    };
    let (_, j, k) = (0..GRID)
        .map(|j| {
            let k = (-5.0 + 9.0 * j as f64 / (GRID - 1) as f64).exp() / z_med;
            (cost(k), j, k)
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))?;
    (j + 1 < GRID).then_some(k)
}

/// `beta_D` of channel `c` (step 3): minus the least-squares slope of `ln mean(I - B(z))`
/// against the bins' depth.
fn fit_attenuation(bins: &[Bin], b_inf: f64, beta_b: f64, c: usize) -> f64 {
    let pts: Vec<(f64, f64)> = bins
        .iter()
        .map(|b| {
            let back = b_inf * (1.0 - (-beta_b * b.z).exp());
            (b.z, (b.mean[c] - back).max(1e-4).ln())
        })
        .collect();
    let n = pts.len() as f64;
    let (mx, my) = (
        pts.iter().map(|p| p.0).sum::<f64>() / n,
        pts.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    if sxx <= 0.0 {
        return 0.0;
    }
    -sxy / sxx
}

/// Step 1's result: every frame's `B_inf` (`None` where the caller keeps its own: no frame
/// shows open water) and the mean over the frames that show it (the network's mean when none
/// does).
#[derive(Clone, Debug, PartialEq)]
pub struct VeilingLights {
    pub per_frame: Vec<Option<[f32; 3]>>,
    pub mean: [f64; 3],
}

/// Step 1 alone; `None` without frames.
pub fn veiling_lights(
    frames: &[FrameView<'_>],
    network_b_inf: &[[f32; 3]],
) -> Option<VeilingLights> {
    let mut b_inf = veiling_light(frames);
    let seen: Vec<[f32; 3]> = b_inf.iter().flatten().copied().collect();
    let pool = if seen.is_empty() {
        network_b_inf
    } else {
        &seen[..]
    };
    if pool.is_empty() {
        return None;
    }
    let mean_b: [f64; 3] = std::array::from_fn(|c| {
        pool.iter().map(|b| f64::from(b[c])).sum::<f64>() / pool.len() as f64
    });
    if seen.is_empty() {
        b_inf.iter_mut().for_each(|b| *b = None);
    } else {
        let m = mean_b.map(|v| v as f32);
        b_inf.iter_mut().for_each(|b| *b = Some(b.unwrap_or(m)));
    }
    Some(VeilingLights {
        per_frame: b_inf,
        mean: mean_b,
    })
}

/// The estimate of the module's doc from `frames` (the fitted ones); `network_b_inf`: the
/// network's `B_inf` of the same frames, used when none shows open water. `None` when the
/// frames hold fewer than [`MIN_SAMPLES`] surface pixels.
pub fn estimate(frames: &[FrameView<'_>], network_b_inf: &[[f32; 3]]) -> Option<MediumEstimate> {
    let VeilingLights {
        per_frame: b_inf,
        mean: mean_b,
    } = veiling_lights(frames, network_b_inf)?;
    let samples = surface_samples(frames);
    if samples.len() < MIN_SAMPLES {
        return None;
    }
    let bins = depth_bins(samples);
    if bins.len() < 3 {
        return None;
    }
    let mut zs: Vec<f64> = bins.iter().map(|b| b.z).collect();
    zs.sort_by(f64::total_cmp);
    let z_med = zs[zs.len() / 2].max(1e-6);
    let clamp = |k: f64| (k.clamp(1e-3 / z_med, 10.0 / z_med)) as f32;
    let fitted: [Option<f64>; 3] =
        std::array::from_fn(|c| fit_backscatter(&bins, mean_b[c], c, z_med));
    // A channel the data do not pin takes the mean of those they do (backscatter varies far
    // less across channels than attenuation: 0.20 / 0.16 / 0.14 per m on boulder_201); the
    // grid's top is no estimate (boulder_201's red came out 9.3 per unit against a true ~1).
    let pinned: Vec<f64> = fitted.iter().flatten().copied().collect();
    let fallback = if pinned.is_empty() {
        1.0 / z_med
    } else {
        pinned.iter().sum::<f64>() / pinned.len() as f64
    };
    let mut beta_d = [0.0; 3];
    let mut beta_b = [0.0; 3];
    for c in 0..3 {
        beta_b[c] = clamp(fitted[c].unwrap_or(fallback));
        beta_d[c] = clamp(fit_attenuation(&bins, mean_b[c], f64::from(beta_b[c]), c));
    }
    Some(MediumEstimate {
        b_inf,
        beta_d,
        beta_b,
    })
}
