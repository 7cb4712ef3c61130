//! Voxel fusion of per-pixel Gaussians (AnySplat `voxelizaton_with_fusion`): points are binned by
//! `round(p / voxel_size)` (an f32 true division and round-half-to-even, exactly as torch), the
//! voxels are ordered lexicographically (`torch.unique(dim=0)`), and each voxel's position and
//! raw (pre-activation) features are averaged with the softmax of the points' confidence logits,
//! `w = exp(c - max) / (sum exp(c - max) + 1e-6)` (the 1e-6 makes the weights sum to just below
//! one, as the reference).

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

/// The voxel coordinates of `points: [M, 3]`.
pub fn voxel_indices(points: &[f32], voxel_size: f32) -> Vec<[i32; 3]> {
    points
        .chunks_exact(3)
        .map(|p| {
            let q = |x: f32| (x / voxel_size).round_ties_even() as i32;
            [q(p[0]), q(p[1]), q(p[2])]
        })
        .collect()
}

/// Fuses `points: [M, 3]` with features `feats: [M, F]` and confidence logits `conf: [M]`.
pub fn voxelize(points: &[f32], feats: &[f32], conf: &[f32], voxel_size: f32) -> Result<Voxelized> {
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
    let f = feats.len() / m;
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
