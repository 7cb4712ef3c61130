//! The feed-forward static set brought to a Gaussian budget before the refinement: the network
//! makes one Gaussian per pixel and frame, and voxel fusion at its own edge keeps most of them
//! (1.1 M for the demo's 48 frames at 224 px), far more than a CPU step can render many times.
//! The voxel edge is chosen (bisection) so that at most `budget` voxels are occupied, and each
//! voxel's Gaussians are merged by moment matching weighted by opacity: the mean, the
//! covariance (spread of the centres plus each member's own `R S^2 R^T`, eigen-decomposed back
//! into a rotation and scales), the colour (SH) and the largest opacity. Sets within the budget
//! are returned unchanged.

use nemosplat_scene::gaussian::GaussianSet;
use std::collections::HashMap;

fn key(p: &[f32], lo: [f32; 3], v: f32) -> (i32, i32, i32) {
    let k = |a: usize| ((p[a] - lo[a]) / v).floor() as i32;
    (k(0), k(1), k(2))
}

fn occupied(means: &[f32], lo: [f32; 3], v: f32) -> usize {
    let mut set = std::collections::HashSet::with_capacity(means.len() / 3);
    for p in means.chunks_exact(3) {
        set.insert(key(p, lo, v));
    }
    set.len()
}

/// `set` merged to at most `budget` Gaussians (see the module docs).
pub fn merge_to_budget(set: &GaussianSet, budget: usize) -> GaussianSet {
    let n = set.len();
    if n <= budget || budget == 0 {
        return set.clone();
    }
    let mut lo = [f32::MAX; 3];
    let mut hi = [f32::MIN; 3];
    for p in set.means.chunks_exact(3) {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let span = (0..3)
        .map(|a| hi[a] - lo[a])
        .fold(0.0f32, f32::max)
        .max(1e-6);
    // Bisection on the voxel edge (in log space) for the smallest edge within the budget.
    let (mut small, mut large) = (span * 1e-6, span);
    for _ in 0..24 {
        let mid = (small * large).sqrt();
        if occupied(&set.means, lo, mid) > budget {
            small = mid;
        } else {
            large = mid;
        }
    }
    let v = large;
    let mut index: HashMap<(i32, i32, i32), usize> = HashMap::new();
    let mut members: Vec<Vec<usize>> = Vec::new();
    for (i, p) in set.means.chunks_exact(3).enumerate() {
        let k = key(p, lo, v);
        let slot = *index.entry(k).or_insert_with(|| {
            members.push(Vec::new());
            members.len() - 1
        });
        members[slot].push(i);
    }
    let kk = (set.sh_degree + 1) * (set.sh_degree + 1);
    let cov = set.covariances();
    let mut out = GaussianSet {
        sh_degree: set.sh_degree,
        ..Default::default()
    };
    for m in &members {
        let wsum: f64 = m
            .iter()
            .map(|&i| f64::from(set.opacities[i]).max(1e-6))
            .sum();
        let w = |i: usize| f64::from(set.opacities[i]).max(1e-6) / wsum;
        let mut mean = [0f64; 3];
        for &i in m {
            for a in 0..3 {
                mean[a] += w(i) * f64::from(set.means[3 * i + a]);
            }
        }
        let mut c = nalgebra::Matrix3::<f64>::zeros();
        for &i in m {
            let d = nalgebra::Vector3::from_fn(|a, _| f64::from(set.means[3 * i + a]) - mean[a]);
            let own = nalgebra::Matrix3::from_fn(|r, s| f64::from(cov[9 * i + 3 * r + s]));
            c += w(i) * (own + d * d.transpose());
        }
        let eig = nalgebra::SymmetricEigen::new(c);
        let mut r = eig.eigenvectors;
        if r.determinant() < 0.0 {
            r.column_mut(2).neg_mut();
        }
        let rot: [[f64; 3]; 3] = std::array::from_fn(|a| std::array::from_fn(|b| r[(a, b)]));
        let q =
            nemosplat_splat::quat::xyzw_from_wxyz(nemosplat_splat::quat::wxyz_from_rotmat(&rot));
        out.means.extend(mean.map(|x| x as f32));
        out.opacities
            .push(m.iter().map(|&i| set.opacities[i]).fold(0.0, f32::max));
        for a in 0..3 {
            out.scales.push(eig.eigenvalues[a].max(1e-12).sqrt() as f32);
        }
        out.rotations_xyzw.extend(q.map(|v| v as f32));
        for j in 0..3 * kk {
            let s: f64 = m
                .iter()
                .map(|&i| w(i) * f64::from(set.harmonics[3 * kk * i + j]))
                .sum();
            out.harmonics.push(s as f32);
        }
    }
    out
}
