//! Gaussian primitives as 3DGS stores them: raw (pre-activation) parameters in structure-of-arrays
//! form, the way they are trained and saved (INRIA `GaussianModel`, gsplat).

use crate::error::{Result, SplatError};
use crate::scalar::Real;

/// Highest SH degree supported (gsplat supports 0 to 4).
pub const MAX_SH_DEGREE: usize = 4;

/// Number of SH coefficients per channel for a degree: `(degree + 1)^2`.
pub fn num_sh_coeffs(degree: usize) -> usize {
    (degree + 1) * (degree + 1)
}

/// A set of N Gaussians with raw parameters.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Gaussians<T: Real> {
    /// World-space centres, `[N, 3]`.
    pub means: Vec<T>,
    /// Rotation quaternions (w, x, y, z), not necessarily unit length, `[N, 4]`.
    pub quats_wxyz: Vec<T>,
    /// Log standard deviations per axis, `[N, 3]`.
    pub log_scales: Vec<T>,
    /// Opacity logits (opacity = sigmoid), `[N]`.
    pub opacity_logits: Vec<T>,
    /// SH coefficients, basis-major with RGB innermost, `[N, K, 3]`, K = (degree+1)^2.
    pub sh: Vec<T>,
    /// SH degree, 0 to 4.
    pub sh_degree: usize,
}

impl<T: Real> Gaussians<T> {
    /// An empty set of the given SH degree.
    pub fn empty(sh_degree: usize) -> Self {
        Gaussians {
            sh_degree,
            ..Default::default()
        }
    }

    /// Number of Gaussians.
    pub fn len(&self) -> usize {
        self.opacity_logits.len()
    }

    /// Whether there are no Gaussians.
    pub fn is_empty(&self) -> bool {
        self.opacity_logits.is_empty()
    }

    /// SH coefficients per channel, K.
    pub fn num_coeffs(&self) -> usize {
        num_sh_coeffs(self.sh_degree)
    }

    /// Checks every array length against N and the SH degree, and that all values are finite.
    pub fn validate(&self) -> Result<()> {
        if self.sh_degree > MAX_SH_DEGREE {
            return Err(SplatError::ShDegree(self.sh_degree));
        }
        let n = self.len();
        let k = self.num_coeffs();
        let checks: [(&str, &Vec<T>, usize, &str); 4] = [
            ("means", &self.means, 3, "[N, 3]"),
            ("quats_wxyz", &self.quats_wxyz, 4, "[N, 4]"),
            ("log_scales", &self.log_scales, 3, "[N, 3]"),
            ("sh", &self.sh, 3 * k, "[N, K, 3]"),
        ];
        for (name, v, per, shape) in checks {
            if v.len() != n * per {
                return Err(SplatError::shape(
                    name,
                    format!("{shape} with N={n}, K={k}: {} values", n * per),
                    format!("{} values", v.len()),
                ));
            }
        }
        for (name, v) in [
            ("means", &self.means),
            ("quats_wxyz", &self.quats_wxyz),
            ("log_scales", &self.log_scales),
            ("opacity_logits", &self.opacity_logits),
            ("sh", &self.sh),
        ] {
            // Branch-free scan (vectorises), on every core (a render validates its Gaussians,
            // 236 MB for 1M at degree 3); locate the offender only when there is one.
            use rayon::prelude::*;
            let all_finite = v
                .par_chunks(1 << 16)
                .all(|c| c.iter().fold(true, |ok, x| ok & x.is_finite()));
            if all_finite {
                continue;
            }
            if let Some(index) = v.iter().position(|x| !x.is_finite()) {
                return Err(SplatError::NonFinite {
                    what: name.to_string(),
                    index,
                });
            }
        }
        Ok(())
    }

    /// The same Gaussians in another scalar type.
    pub fn cast<U: Real>(&self) -> Gaussians<U> {
        let c = |v: &Vec<T>| v.iter().map(|x| U::c(x.f64())).collect::<Vec<U>>();
        Gaussians {
            means: c(&self.means),
            quats_wxyz: c(&self.quats_wxyz),
            log_scales: c(&self.log_scales),
            opacity_logits: c(&self.opacity_logits),
            sh: c(&self.sh),
            sh_degree: self.sh_degree,
        }
    }

    /// The Gaussians at `idx`, in that order (each index below [`Self::len`]).
    pub fn select(&self, idx: impl IntoIterator<Item = usize>) -> Gaussians<T> {
        let k3 = 3 * self.num_coeffs();
        let mut o = Gaussians::empty(self.sh_degree);
        for a in idx {
            o.means.extend_from_slice(&self.means[3 * a..3 * a + 3]);
            o.quats_wxyz
                .extend_from_slice(&self.quats_wxyz[4 * a..4 * a + 4]);
            o.log_scales
                .extend_from_slice(&self.log_scales[3 * a..3 * a + 3]);
            o.opacity_logits.push(self.opacity_logits[a]);
            o.sh.extend_from_slice(&self.sh[k3 * a..k3 * a + k3]);
        }
        o
    }

    /// The same Gaussians with SH of degree `degree`: higher coefficients dropped, missing ones
    /// zero.
    pub fn with_sh_degree(&self, degree: usize) -> Gaussians<T> {
        let (k0, k1) = (self.num_coeffs(), num_sh_coeffs(degree));
        let mut out = self.clone();
        out.sh_degree = degree;
        out.sh = Vec::with_capacity(3 * k1 * self.len());
        for h in self.sh.chunks_exact(3 * k0) {
            for j in 0..k1 {
                for c in 0..3 {
                    out.sh.push(if j < k0 { h[3 * j + c] } else { T::c(0.0) });
                }
            }
        }
        out
    }

    /// Appends the Gaussians of `other` (same SH degree required).
    pub fn extend(&mut self, other: &Gaussians<T>) -> Result<()> {
        if other.sh_degree != self.sh_degree {
            return Err(SplatError::shape(
                "sh_degree",
                self.sh_degree,
                other.sh_degree,
            ));
        }
        self.means.extend_from_slice(&other.means);
        self.quats_wxyz.extend_from_slice(&other.quats_wxyz);
        self.log_scales.extend_from_slice(&other.log_scales);
        self.opacity_logits.extend_from_slice(&other.opacity_logits);
        self.sh.extend_from_slice(&other.sh);
        Ok(())
    }
}

/// Logistic sigmoid.
#[inline(always)]
pub fn sigmoid<T: Real>(x: T) -> T {
    T::one() / (T::one() + (-x).exp())
}
