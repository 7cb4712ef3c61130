//! Absolute trajectory error exactly as evo 1.38.1 `evo_ape` (translation part) computes it:
//! trajectories of TUM files (read by `nemosplat_data::poses`), nearest-timestamp association, Umeyama alignment (none, SE(3), Sim(3)) and error
//! statistics (`shared/fixtures/metrics/ate/README.md`, "Exact definitions").

use crate::{EvalError, Result};
use nalgebra::{Matrix3, Vector3};

/// The trajectory type, read from TUM files by `nemosplat_data::poses::read_trajectory`.
pub use nemosplat_data::poses::Trajectory;

/// evo's `sync.associate_trajectories(ref, est, max_diff, offset_2 = 0)`: iterate over the
/// trajectory with fewer poses (est when equal), match each stamp to the nearest stamp of the
/// other (a tie goes to the earlier one), keep matches within `max_diff`. Returns index pairs
/// `(i_ref, i_est)` in iteration order. Stamps must be sorted.
pub fn associate(
    reference: &Trajectory,
    estimate: &Trajectory,
    max_diff: f64,
) -> Vec<(usize, usize)> {
    let iterate_ref = reference.len() < estimate.len();
    let (it, other) = if iterate_ref {
        (&reference.stamps, &estimate.stamps)
    } else {
        (&estimate.stamps, &reference.stamps)
    };
    let mut pairs = Vec::new();
    if other.is_empty() {
        return pairs;
    }
    for (i, &s) in it.iter().enumerate() {
        let k = other.partition_point(|&o| o < s);
        let best = if k == 0 {
            0
        } else if k == other.len() {
            other.len() - 1
        } else if (other[k] - s).abs() < (s - other[k - 1]).abs() {
            k
        } else {
            k - 1
        };
        if (other[best] - s).abs() <= max_diff {
            pairs.push(if iterate_ref { (i, best) } else { (best, i) });
        }
    }
    pairs
}

/// How the estimate is aligned onto the reference before the error is taken.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Alignment {
    /// No alignment (`evo_ape` without flags).
    None,
    /// Rotation and translation (`-a`).
    Se3,
    /// Rotation, translation and scale (`-as`).
    Sim3,
}

/// A similarity `y = scale * R x + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
    pub scale: f64,
}

impl Similarity {
    /// `scale * R p + t`.
    pub fn apply(&self, p: &[f64; 3]) -> [f64; 3] {
        let mut q = [0.0; 3];
        for i in 0..3 {
            q[i] = self.scale * (0..3).map(|j| self.rotation[i][j] * p[j]).sum::<f64>()
                + self.translation[i];
        }
        q
    }
}

/// Umeyama's least-squares similarity mapping `x` onto `y` (evo `geometry.umeyama_alignment`).
pub fn umeyama(x: &[[f64; 3]], y: &[[f64; 3]], with_scale: bool) -> Result<Similarity> {
    if x.len() != y.len() || x.len() < 3 {
        return Err(EvalError::Invalid(format!(
            "Umeyama needs >= 3 point pairs, got {} and {}",
            x.len(),
            y.len()
        )));
    }
    let n = x.len() as f64;
    let v = |p: &[f64; 3]| Vector3::new(p[0], p[1], p[2]);
    let mx = x.iter().map(v).sum::<Vector3<f64>>() / n;
    let my = y.iter().map(v).sum::<Vector3<f64>>() / n;
    let sigma_x = x.iter().map(|p| (v(p) - mx).norm_squared()).sum::<f64>() / n;
    let mut cov = Matrix3::zeros();
    for (px, py) in x.iter().zip(y) {
        cov += (v(py) - my) * (v(px) - mx).transpose();
    }
    cov /= n;
    let svd = cov.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err(EvalError::Invalid("SVD did not converge".into()));
    };
    // Order singular values descending (as numpy does) so the sign fix hits the smallest.
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| svd.singular_values[b].total_cmp(&svd.singular_values[a]));
    let u: Matrix3<f64> = Matrix3::from_fn(|r, c| u[(r, idx[c])]);
    let vt: Matrix3<f64> = Matrix3::from_fn(|r, c| vt[(idx[r], c)]);
    let d = Vector3::new(
        svd.singular_values[idx[0]],
        svd.singular_values[idx[1]],
        svd.singular_values[idx[2]],
    );
    let mut s = Vector3::new(1.0, 1.0, 1.0);
    if u.determinant() * vt.determinant() < 0.0 {
        s[2] = -1.0;
    }
    let r: Matrix3<f64> = u * Matrix3::from_diagonal(&s) * vt;
    let c = if with_scale {
        if sigma_x <= 0.0 {
            return Err(EvalError::Invalid(
                "estimate positions are all identical: no scale".into(),
            ));
        }
        d.dot(&s) / sigma_x
    } else {
        1.0
    };
    let t = my - c * r * mx;
    let mut rotation = [[0f64; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            rotation[i][j] = r[(i, j)];
        }
    }
    Ok(Similarity {
        rotation,
        translation: [t[0], t[1], t[2]],
        scale: c,
    })
}

/// ATE statistics of the translation errors (evo's `rmse`, `mean`, `median`, `std`, `min`,
/// `max`, `sse`), with the alignment used.
#[derive(Clone, Debug, PartialEq)]
pub struct AteResult {
    pub n_pairs: usize,
    pub rmse: f64,
    pub mean: f64,
    pub median: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
    pub sse: f64,
    pub alignment: Similarity,
}

/// ATE of `estimate` against `reference` with evo's association (`max_diff` seconds, evo's default
/// 0.01) and the given alignment.
pub fn ate(
    reference: &Trajectory,
    estimate: &Trajectory,
    alignment: Alignment,
    max_diff: f64,
) -> Result<AteResult> {
    let pairs = associate(reference, estimate, max_diff);
    if pairs.is_empty() {
        return Err(EvalError::Invalid(
            "no pose pairs within the timestamp tolerance".into(),
        ));
    }
    let r: Vec<[f64; 3]> = pairs.iter().map(|&(i, _)| reference.positions[i]).collect();
    let e: Vec<[f64; 3]> = pairs.iter().map(|&(_, j)| estimate.positions[j]).collect();
    let sim = match alignment {
        Alignment::None => Similarity {
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0; 3],
            scale: 1.0,
        },
        Alignment::Se3 => umeyama(&e, &r, false)?,
        Alignment::Sim3 => umeyama(&e, &r, true)?,
    };
    let mut errs: Vec<f64> = r
        .iter()
        .zip(&e)
        .map(|(pr, pe)| {
            let q = sim.apply(pe);
            (0..3)
                .map(|i| (pr[i] - q[i]) * (pr[i] - q[i]))
                .sum::<f64>()
                .sqrt()
        })
        .collect();
    let n = errs.len() as f64;
    let sse: f64 = errs.iter().map(|x| x * x).sum();
    let mean = errs.iter().sum::<f64>() / n;
    let std = (errs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n).sqrt();
    errs.sort_by(|a, b| a.total_cmp(b));
    let k = errs.len();
    let median = if k % 2 == 1 {
        errs[k / 2]
    } else {
        0.5 * (errs[k / 2 - 1] + errs[k / 2])
    };
    Ok(AteResult {
        n_pairs: k,
        rmse: (sse / n).sqrt(),
        mean,
        median,
        std,
        min: errs[0],
        max: errs[k - 1],
        sse,
        alignment: sim,
    })
}
