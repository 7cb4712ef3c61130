//! Activated Gaussians from the head's raw channels (AnySplat `UnifiedGaussianAdapter` and
//! `map_pdf_to_opacity`, `shared/fixtures/anysplat/README.md`), and their conversion to the
//! rasterizer's raw parameters.
//!
//! Raw layout per Gaussian (83 channels for SH degree 4, the confidence channel removed):
//! `[opacity logit, 3 scale, 4 rotation xyzw, 3 * (d+1)^2 SH channel-major]`.
//! - opacity: `sigmoid`, then `0.5 (1 - (1 - p)^e + p^(1/e))` with `e = 2^exponent`
//!   (AnySplat anneals the exponent; 0 at inference gives `p`);
//! - scale: `min(0.001 softplus(x), 0.3)`;
//! - rotation: `q / (|q| + 1e-8)`, xyzw;
//! - SH: `(3, K)` channel-major times `1` for degree 0 and `0.1 * 0.25^l` for degree `l >= 1`.

use crate::{check_len, Result, SceneError};
use nemosplat_splat::{quat, Gaussians};
use rayon::prelude::*;

/// Activated Gaussians, AnySplat layout.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GaussianSet {
    /// `[N, 3]`.
    pub means: Vec<f32>,
    /// `[N]` in (0, 1).
    pub opacities: Vec<f32>,
    /// `[N, 3]` standard deviations.
    pub scales: Vec<f32>,
    /// `[N, 4]` unit quaternions, xyzw.
    pub rotations_xyzw: Vec<f32>,
    /// `[N, 3, K]` SH, channel-major.
    pub harmonics: Vec<f32>,
    pub sh_degree: usize,
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// torch's softplus (beta 1, threshold 20).
fn softplus(x: f32) -> f32 {
    if x > 20.0 {
        x
    } else {
        x.exp().ln_1p()
    }
}

/// The SH mask of coefficient `k`.
fn sh_mask(k: usize) -> f32 {
    let l = (k as f64).sqrt().floor() as i32;
    if l == 0 {
        1.0
    } else {
        0.1 * 0.25f32.powi(l)
    }
}

/// `len` zeros, written in parallel: a large buffer's fresh pages are faulted in (and zeroed by
/// the kernel) on every core instead of one.
pub fn zeros(len: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(len);
    v.par_extend(rayon::iter::repeat_n(0f32, len));
    v
}

/// Number of raw channels per Gaussian (without the confidence) for an SH degree.
pub fn raw_channels(sh_degree: usize) -> usize {
    1 + 7 + 3 * (sh_degree + 1) * (sh_degree + 1)
}

impl GaussianSet {
    /// Number of Gaussians.
    pub fn len(&self) -> usize {
        self.opacities.len()
    }
    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.opacities.is_empty()
    }

    /// Activates `raw: [N, raw_channels(d)]` at `means: [N, 3]` (opacity exponent `exponent`,
    /// 0 at inference).
    pub fn activate(means: &[f32], raw: &[f32], sh_degree: usize, exponent: f32) -> Result<Self> {
        let c = raw_channels(sh_degree);
        let n = means.len() / 3;
        check_len("means [N, 3]", means.len(), 3 * n)?;
        check_len("raw [N, C]", raw.len(), c * n)?;
        let k = (sh_degree + 1) * (sh_degree + 1);
        let e = 2f32.powf(exponent);
        let mut s = GaussianSet {
            means: means.to_vec(),
            opacities: zeros(n),
            scales: zeros(3 * n),
            rotations_xyzw: zeros(4 * n),
            harmonics: zeros(3 * k * n),
            sh_degree,
        };
        // One Gaussian a row, in parallel (a fused static set is ~1 M rows).
        raw.par_chunks_exact(c.max(1))
            .zip(s.opacities.par_iter_mut())
            .zip(s.scales.par_chunks_exact_mut(3))
            .zip(s.rotations_xyzw.par_chunks_exact_mut(4))
            .zip(s.harmonics.par_chunks_exact_mut(3 * k))
            .with_min_len(1024)
            .for_each(|((((g, o), sc), rot), h)| {
                let p = sigmoid(g[0]);
                *o = 0.5 * (1.0 - (1.0 - p).powf(e) + p.powf(1.0 / e));
                for i in 0..3 {
                    sc[i] = (0.001 * softplus(g[1 + i])).min(0.3);
                }
                let q = &g[4..8];
                let nq = (q.iter().map(|v| v * v).sum::<f32>()).sqrt() + 1e-8;
                for (r, v) in rot.iter_mut().zip(q) {
                    *r = v / nq;
                }
                for ch in 0..3 {
                    for j in 0..k {
                        h[ch * k + j] = g[8 + ch * k + j] * sh_mask(j);
                    }
                }
            });
        Ok(s)
    }

    /// Covariances `[N, 3, 3] = R S S^T R^T` (R from xyzw with `2 / (|q|^2 + 1e-8)`).
    pub fn covariances(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(9 * self.len());
        for (q, s) in self
            .rotations_xyzw
            .chunks_exact(4)
            .zip(self.scales.chunks_exact(3))
        {
            let [i, j, k, r] = [q[0], q[1], q[2], q[3]];
            // AnySplat's guard: 2 / (|q|^2 + 1e-8).
            let two_s = 2.0 / (i * i + j * j + k * k + r * r + 1e-8);
            let m = quat::rotmat_from_xyzw_with_s([i, j, k, r], two_s);
            for a in 0..3 {
                for b in 0..3 {
                    out.push((0..3).map(|c| m[a][c] * s[c] * s[c] * m[b][c]).sum());
                }
            }
        }
        out
    }

    /// Appends another set of the same SH degree.
    pub fn extend(&mut self, o: &GaussianSet) -> Result<()> {
        if o.is_empty() {
            return Ok(());
        }
        if self.is_empty() {
            self.sh_degree = o.sh_degree;
        } else if o.sh_degree != self.sh_degree {
            return Err(SceneError::Invalid(format!(
                "SH degree {} and {} cannot be merged",
                self.sh_degree, o.sh_degree
            )));
        }
        self.means.extend_from_slice(&o.means);
        self.opacities.extend_from_slice(&o.opacities);
        self.scales.extend_from_slice(&o.scales);
        self.rotations_xyzw.extend_from_slice(&o.rotations_xyzw);
        self.harmonics.extend_from_slice(&o.harmonics);
        Ok(())
    }

    /// The Gaussians with indices `keep`.
    pub fn select(&self, keep: &[usize]) -> GaussianSet {
        let k = (self.sh_degree + 1) * (self.sh_degree + 1);
        let mut s = GaussianSet {
            sh_degree: self.sh_degree,
            ..Default::default()
        };
        for &i in keep {
            s.means.extend_from_slice(&self.means[3 * i..3 * i + 3]);
            s.opacities.push(self.opacities[i]);
            s.scales.extend_from_slice(&self.scales[3 * i..3 * i + 3]);
            s.rotations_xyzw
                .extend_from_slice(&self.rotations_xyzw[4 * i..4 * i + 4]);
            s.harmonics
                .extend_from_slice(&self.harmonics[3 * k * i..3 * k * (i + 1)]);
        }
        s
    }

    /// The inverse of [`Self::to_splat`]: activated values of the rasterizer's raw parameters
    /// (quaternions normalised, xyzw; SH channel-major).
    pub fn from_splat(g: &Gaussians<f32>) -> GaussianSet {
        let k = g.num_coeffs();
        let mut s = GaussianSet {
            means: g.means.clone(),
            sh_degree: g.sh_degree,
            ..Default::default()
        };
        s.opacities = g.opacity_logits.iter().map(|&x| sigmoid(x)).collect();
        s.scales = g.log_scales.iter().map(|&x| x.exp()).collect();
        for q in g.quats_wxyz.chunks_exact(4) {
            let n = (q.iter().map(|v| v * v).sum::<f32>()).sqrt().max(1e-12);
            let q = [q[0] / n, q[1] / n, q[2] / n, q[3] / n];
            s.rotations_xyzw.extend(quat::xyzw_from_wxyz(q));
        }
        s.harmonics = Vec::with_capacity(3 * k * g.len());
        for h in g.sh.chunks_exact(3 * k) {
            for c in 0..3 {
                for j in 0..k {
                    s.harmonics.push(h[3 * j + c]);
                }
            }
        }
        s
    }

    /// The rasterizer's raw parameters: quaternion wxyz, log scales, opacity logits, SH
    /// `[N, K, 3]` basis-major (opacities are clamped to `[1e-6, 1 - 1e-6]` so logits are
    /// finite).
    pub fn to_splat(&self) -> Gaussians<f32> {
        let k = (self.sh_degree + 1) * (self.sh_degree + 1);
        let n = self.len();
        let mut g = Gaussians::empty(self.sh_degree);
        g.means = self.means.clone();
        g.quats_wxyz = zeros(4 * n);
        g.quats_wxyz
            .par_chunks_exact_mut(4)
            .zip(self.rotations_xyzw.par_chunks_exact(4))
            .with_min_len(4096)
            .for_each(|(out, q)| {
                out.copy_from_slice(&quat::wxyz_from_xyzw([q[0], q[1], q[2], q[3]]))
            });
        g.log_scales = self.scales.par_iter().map(|s| s.max(1e-12).ln()).collect();
        g.opacity_logits = self
            .opacities
            .par_iter()
            .map(|&o| {
                let o = o.clamp(1e-6, 1.0 - 1e-6);
                (o / (1.0 - o)).ln()
            })
            .collect();
        // Channel-major `[3, K]` rows to the rasterizer's coefficient-major `[K, 3]`.
        g.sh = zeros(3 * k * n);
        g.sh.par_chunks_exact_mut(3 * k)
            .zip(self.harmonics.par_chunks_exact(3 * k))
            .with_min_len(1024)
            .for_each(|(out, h)| {
                for j in 0..k {
                    for c in 0..3 {
                        out[3 * j + c] = h[c * k + j];
                    }
                }
            });
        g
    }
}
