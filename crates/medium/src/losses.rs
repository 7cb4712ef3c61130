//! The water losses of the Media-Aware Gaussian Predictor (paper, Sec. Media-Aware Gaussian
//! Predictor, after SeaSplat and WaterSplatting), on candle tensors so they train.
//!
//! Normalisation (the paper writes norms without saying): every loss is a mean, so its weight does
//! not depend on the image size. `L_Binf` is the L1 distance over the 3 channels (a sum), the
//! others average over pixels and channels.

use crate::formation::restore_tensor;
use crate::{MediumError, Result};
use candle_core::{DType, Tensor, D};
use nemosplat_splat::ShapeError;

/// Default weights of the water terms (`lambda_water * (lambda_Binf L_Binf + lambda_J L_J +
/// lambda_Jerlov L_Jerlov + lambda_TV L_TV)`); the paper gives none, these balance the terms at
/// the magnitudes they take on our synthetic data and live in the training config.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MediumLossWeights {
    pub water: f64,
    pub b_inf: f64,
    pub j: f64,
    pub jerlov: f64,
    pub tv: f64,
}

impl Default for MediumLossWeights {
    fn default() -> Self {
        MediumLossWeights {
            water: 1.0,
            b_inf: 1.0,
            j: 0.1,
            jerlov: 1.0,
            tv: 0.01,
        }
    }
}

/// Far open-water pixels Omega_far: water-mask pixels (mask >= 0.5) whose depth is at or beyond the
/// `quantile` of the water pixels' depths (0.5 keeps the farther half; with no depth, all water
/// pixels). `water`: `[H, W]`; returns `[H, W]` of 0/1.
pub fn far_water_mask(water: &[f32], depth: Option<&[f32]>, quantile: f32) -> Result<Vec<f32>> {
    if let Some(d) = depth {
        if d.len() != water.len() {
            return Err(MediumError::from(ShapeError::new(
                "depth",
                format!("{} values", water.len()),
                format!("{} values", d.len()),
            )));
        }
    }
    let is_water: Vec<bool> = water.iter().map(|&w| w >= 0.5).collect();
    let Some(depth) = depth else {
        return Ok(is_water.iter().map(|&w| w as u8 as f32).collect());
    };
    let mut ds: Vec<f32> = depth
        .iter()
        .zip(&is_water)
        .filter(|(_, &w)| w)
        .map(|(&d, _)| d)
        .collect();
    if ds.is_empty() {
        return Ok(vec![0.0; water.len()]);
    }
    ds.sort_by(|a, b| a.total_cmp(b));
    let q = quantile.clamp(0.0, 1.0);
    let thr = ds[((ds.len() - 1) as f32 * q).round() as usize];
    Ok(depth
        .iter()
        .zip(&is_water)
        .map(|(&d, &w)| (w && d >= thr) as u8 as f32)
        .collect())
}

/// `L_Binf = || B_inf - mean_{u in Omega_far} I_raw(u) ||_1`. `b_inf`: `[3]`; `i_raw`: `[H, W, 3]`;
/// `far`: `[H, W]` 0/1 weights. Zero when Omega_far is empty (nothing to anchor the veiling light).
pub fn l_binf(b_inf: &Tensor, i_raw: &Tensor, far: &Tensor) -> Result<Tensor> {
    let w = far.unsqueeze(D::Minus1)?.to_dtype(i_raw.dtype())?;
    let count = w.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
    if count <= 0.0 {
        return Ok(b_inf.sum_all()?.zeros_like()?);
    }
    let mean = (i_raw.broadcast_mul(&w)?.sum((0, 1))? / count)?;
    Ok(b_inf.sub(&mean)?.abs()?.sum_all()?)
}

/// `L_J = mean | restore(I_raw; beta, B_inf, D) - J_GS |`, the restoration of the raw frame with the
/// predicted water against the rendered clean radiance (transmission clamped at `t_min`, as in
/// [`restore_tensor`]).
pub fn l_j(
    i_raw: &Tensor,
    j_gs: &Tensor,
    depth: &Tensor,
    beta_d: &Tensor,
    beta_b: &Tensor,
    b_inf: &Tensor,
    t_min: f64,
) -> Result<Tensor> {
    let j = restore_tensor(i_raw, depth, beta_d, beta_b, b_inf, t_min)?;
    Ok(j.sub(j_gs)?.abs()?.mean_all()?)
}

/// Jerlov ordering of attenuation (red faster than green faster than blue):
/// `mean( max(0, beta_G - beta_R) + max(0, beta_B - beta_G) )` over pixels. `beta_d`: `[.., 3]`.
pub fn l_jerlov(beta_d: &Tensor) -> Result<Tensor> {
    let r = beta_d.narrow(D::Minus1, 0, 1)?;
    let g = beta_d.narrow(D::Minus1, 1, 1)?;
    let b = beta_d.narrow(D::Minus1, 2, 1)?;
    let pen = (g.sub(&r)?.relu()? + b.sub(&g)?.relu()?)?;
    Ok(pen.mean_all()?)
}

/// Total variation `mean |d/dx beta| + mean |d/dy beta|` of a coefficient map `[.., H, W, C]`.
pub fn l_tv(beta: &Tensor) -> Result<Tensor> {
    let r = beta.rank();
    if r < 3 {
        return Err(MediumError::from(ShapeError::new(
            "beta",
            "[.., H, W, C]",
            format!("{:?}", beta.dims()),
        )));
    }
    let (h, w) = (beta.dim(r - 3)?, beta.dim(r - 2)?);
    let mut total = beta.sum_all()?.zeros_like()?;
    if w > 1 {
        let dx = beta
            .narrow(r - 2, 1, w - 1)?
            .sub(&beta.narrow(r - 2, 0, w - 1)?)?;
        total = (total + dx.abs()?.mean_all()?)?;
    }
    if h > 1 {
        let dy = beta
            .narrow(r - 3, 1, h - 1)?
            .sub(&beta.narrow(r - 3, 0, h - 1)?)?;
        total = (total + dy.abs()?.mean_all()?)?;
    }
    Ok(total)
}
