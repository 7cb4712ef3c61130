//! Voxel fusion of per-pixel Gaussians (AnySplat `voxelizaton_with_fusion`): points are binned by
//! `round(p / voxel_size)` (an f32 true division and round-half-to-even, exactly as torch), the
//! voxels are ordered lexicographically (`torch.unique(dim=0)`), and each voxel's position and
//! raw (pre-activation) features are averaged with the softmax of the points' confidence logits,
//! `w = exp(c - max) / (sum exp(c - max) + 1e-6)` (the 1e-6 makes the weights sum to just below
//! one, as the reference).

use crate::gaussian::zeros;
use crate::{check_len, Result, SceneError};
use nemosplat_splat::ShapeError;

/// The result of [`voxelize`].
#[derive(Clone, Debug, PartialEq)]
pub struct Voxelized {
    /// `[N, 3]` integer voxel coordinates, sorted lexicographically.
    pub unique: Vec<[i32; 3]>,
    /// `[M]` voxel of each input point.
    pub inverse: Vec<u32>,
    /// `[N]` points per voxel.
    pub counts: Vec<u32>,
    /// `[N, 3]` fused positions.
    pub means: Vec<f32>,
    /// `[N, F]` fused features.
    pub feats: Vec<f32>,
    /// `[N]` log-sum-exp of each voxel's confidences: the confidence a fused point carries
    /// when it is fused again with later points (the softmax then weights it as all its points
    /// together, so fusing in several passes equals one pass, up to the 1e-6).
    pub conf_lse: Vec<f32>,
}

/// The voxel coordinates of `points: [M, 3]` (in parallel; each is one point's own rounding).
pub fn voxel_indices(points: &[f32], voxel_size: f32) -> Vec<[i32; 3]> {
    use rayon::prelude::*;
    points
        .par_chunks_exact(3)
        .with_min_len(4096)
        .map(|p| {
            let q = |x: f32| (x / voxel_size).round_ties_even() as i32;
            [q(p[0]), q(p[1]), q(p[2])]
        })
        .collect()
}

/// Checks [`voxelize`]'s inputs; returns `F`.
fn check_inputs(points: &[f32], feats: &[f32], conf: &[f32], voxel_size: f32) -> Result<usize> {
    let m = conf.len();
    check_len("points [M, 3]", points.len(), 3 * m)?;
    if m == 0 {
        return Err(SceneError::Invalid("no points to voxelize".into()));
    }
    if !feats.len().is_multiple_of(m) {
        return Err(SceneError::from(ShapeError::new(
            "feats [M, F]",
            format!("a multiple of {m}"),
            format!("{} values", feats.len()),
        )));
    }
    if !(voxel_size.is_finite() && voxel_size > 0.0) {
        return Err(SceneError::Invalid(format!(
            "voxel size {voxel_size} must be > 0"
        )));
    }
    if let Some(i) = points.iter().chain(conf).position(|v| !v.is_finite()) {
        return Err(SceneError::Invalid(format!(
            "non-finite point or confidence at value {i}"
        )));
    }
    Ok(feats.len() / m)
}

/// Fuses `points: [M, 3]` with features `feats: [M, F]` and confidence logits `conf: [M]`: the
/// bits of [`voxelize_reference`], in parallel. A voxel's points in ascending index are a run of
/// the sorted order, so every voxel's max, softmax denominator and weighted sums are taken over
/// its run in the reference's order (its point-order loops visit a voxel's points ascending),
/// one voxel a task, each output row written once.
pub fn voxelize(points: &[f32], feats: &[f32], conf: &[f32], voxel_size: f32) -> Result<Voxelized> {
    use rayon::prelude::*;
    let f = check_inputs(points, feats, conf, voxel_size)?;
    let m = conf.len();
    let idx = voxel_indices(points, voxel_size);
    let mut order: Vec<u32> = (0..m as u32).collect();
    // Keys are unique (the index breaks ties), so the unstable sort gives the stable order.
    order.par_sort_unstable_by(|&a, &b| idx[a as usize].cmp(&idx[b as usize]).then(a.cmp(&b)));
    let mut starts: Vec<usize> = Vec::new();
    for (k, &p) in order.iter().enumerate() {
        if k == 0 || idx[order[k - 1] as usize] != idx[p as usize] {
            starts.push(k);
        }
    }
    let n = starts.len();
    starts.push(m);
    let unique: Vec<[i32; 3]> = starts[..n]
        .iter()
        .map(|&k| idx[order[k] as usize])
        .collect();
    let counts: Vec<u32> = starts.windows(2).map(|r| (r[1] - r[0]) as u32).collect();
    let mut inverse = vec![0u32; m];
    for (v, r) in starts.windows(2).enumerate() {
        for &p in &order[r[0]..r[1]] {
            inverse[p as usize] = v as u32;
        }
    }
    let mut means = zeros(3 * n);
    // One row a voxel even without features (`F = 0`: a dummy row, cleared below), so that
    // the zip below does not stop at zero rows.
    let mut fused = zeros(f.max(1) * n);
    let mut conf_lse = zeros(n);
    means
        .par_chunks_mut(3)
        .zip(fused.par_chunks_mut(f.max(1)))
        .zip(conf_lse.par_iter_mut())
        .enumerate()
        .with_min_len(256)
        .for_each(|(v, ((mean, feat), lse))| {
            let run = &order[starts[v]..starts[v + 1]];
            let cmax = run
                .iter()
                .fold(f32::NEG_INFINITY, |c, &p| c.max(conf[p as usize]));
            let mut denom = 0f32;
            for &p in run {
                denom += (conf[p as usize] - cmax).exp();
            }
            for &p in run {
                let p = p as usize;
                let w = (conf[p] - cmax).exp() / (denom + 1e-6);
                for c in 0..3 {
                    mean[c] += points[3 * p + c] * w;
                }
                for c in 0..f {
                    feat[c] += feats[f * p + c] * w;
                }
            }
            *lse = cmax + denom.ln();
        });
    fused.truncate(f * n);
    Ok(Voxelized {
        unique,
        inverse,
        counts,
        means,
        feats: fused,
        conf_lse,
    })
}

/// [`voxelize`] as AnySplat writes it: serial, every sum in point order (torch's
/// `index_add_`). The reference the parallel one is tested against.
pub fn voxelize_reference(
    points: &[f32],
    feats: &[f32],
    conf: &[f32],
    voxel_size: f32,
) -> Result<Voxelized> {
    let f = check_inputs(points, feats, conf, voxel_size)?;
    let m = conf.len();
    let idx = voxel_indices(points, voxel_size);
    let mut order: Vec<u32> = (0..m as u32).collect();
    order.sort_by(|&a, &b| idx[a as usize].cmp(&idx[b as usize]).then(a.cmp(&b)));
    let mut unique: Vec<[i32; 3]> = Vec::new();
    let mut inverse = vec![0u32; m];
    let mut counts: Vec<u32> = Vec::new();
    for &p in &order {
        let key = idx[p as usize];
        if unique.last() != Some(&key) {
            unique.push(key);
            counts.push(0);
        }
        let v = unique.len() - 1;
        inverse[p as usize] = v as u32;
        counts[v] += 1;
    }
    let n = unique.len();
    let mut cmax = vec![f32::NEG_INFINITY; n];
    for p in 0..m {
        let v = inverse[p] as usize;
        cmax[v] = cmax[v].max(conf[p]);
    }
    let e: Vec<f32> = (0..m)
        .map(|p| (conf[p] - cmax[inverse[p] as usize]).exp())
        .collect();
    let mut denom = vec![0f32; n];
    for p in 0..m {
        denom[inverse[p] as usize] += e[p];
    }
    let mut means = vec![0f32; 3 * n];
    let mut fused = vec![0f32; f * n];
    // Accumulated in point order, as torch's index_add_.
    for p in 0..m {
        let v = inverse[p] as usize;
        let w = e[p] / (denom[v] + 1e-6);
        for c in 0..3 {
            means[3 * v + c] += points[3 * p + c] * w;
        }
        for c in 0..f {
            fused[f * v + c] += feats[f * p + c] * w;
        }
    }
    let conf_lse = cmax.iter().zip(&denom).map(|(m, d)| m + d.ln()).collect();
    Ok(Voxelized {
        unique,
        inverse,
        counts,
        means,
        feats: fused,
        conf_lse,
    })
}

#[cfg(test)]
#[allow(clippy::expect_used)] // tests may panic
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Points on a coarse lattice with jitter (many per voxel, some voxels of one point), with
    /// confidences spread over a wide range so the softmax weights are far from uniform.
    fn cloud(m: usize, f: usize, seed: u64) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let pts = (0..3 * m)
            .map(|_| rng.gen_range(-2.0f32..2.0))
            .collect::<Vec<_>>();
        let feats = (0..f * m).map(|_| rng.gen_range(-3.0f32..3.0)).collect();
        let conf = (0..m).map(|_| rng.gen_range(-8.0f32..8.0)).collect();
        (pts, feats, conf)
    }

    #[test]
    fn parallel_voxelize_gives_the_bits_of_the_reference() {
        for (m, f, voxel, seed) in [
            (1, 4, 0.5, 1),
            (5000, 7, 0.3, 2),
            (20000, 83, 0.1, 3),
            (3000, 0, 1.0, 4),
        ] {
            let (p, ft, c) = cloud(m, f, seed);
            let fast = voxelize(&p, &ft, &c, voxel).expect("voxelize");
            let slow = voxelize_reference(&p, &ft, &c, voxel).expect("reference");
            assert!(
                fast.unique.len() < m || m == 1,
                "the case must fuse points (m {m}, voxels {})",
                fast.unique.len()
            );
            assert_eq!(fast.unique, slow.unique, "voxels, m {m}");
            assert_eq!(fast.inverse, slow.inverse, "inverse, m {m}");
            assert_eq!(fast.counts, slow.counts, "counts, m {m}");
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&fast.means), bits(&slow.means), "means, m {m}");
            assert_eq!(bits(&fast.feats), bits(&slow.feats), "feats, m {m}");
            assert_eq!(bits(&fast.conf_lse), bits(&slow.conf_lse), "lse, m {m}");
        }
    }

    #[test]
    fn both_refuse_bad_input() {
        let (p, ft, mut c) = cloud(10, 2, 5);
        c[3] = f32::NAN;
        for r in [
            voxelize(&p, &ft, &c, 0.5),
            voxelize_reference(&p, &ft, &c, 0.5),
            voxelize(&p, &ft, &c[..9], 0.5),
            voxelize(&[], &[], &[], 0.5),
            voxelize(&p[..30], &ft, &[0.0; 10], 0.0),
        ] {
            assert!(r.is_err(), "bad input must be refused");
        }
    }
}
