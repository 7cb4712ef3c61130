//! Formation `I = J e^{-beta_D D} + B_inf (1 - e^{-beta_B D})` and restoration (its inverse with
//! the transmission clamped at `t_min`), on candle tensors and on plain slices.

use crate::{MediumError, Result};
use candle_core::{DType, Tensor};
use nemosplat_splat::ShapeError;

/// Default lower clamp of the direct transmission `exp(-beta_D D)` in restoration. Below it the
/// direct signal is under 5 % of the scene radiance and dividing by it amplifies sensor noise and
/// backscatter errors by more than 20x; such pixels are reported by [`transmission_ok`] and
/// should not be trusted (nor scored) as restored colour.
pub const DEFAULT_T_MIN: f32 = 0.05;

/// The water of one frame: per-pixel, per-channel coefficients and the veiling light.
#[derive(Clone, Debug, PartialEq)]
pub struct Medium {
    pub width: usize,
    pub height: usize,
    /// Attenuation of the direct signal, `[H, W, 3]`, per depth unit.
    pub beta_d: Vec<f32>,
    /// Backscatter coefficient, `[H, W, 3]`, per depth unit.
    pub beta_b: Vec<f32>,
    /// Veiling light (water colour at infinite distance), RGB in [0, 1].
    pub b_inf: [f32; 3],
}

impl Medium {
    /// A medium with the same coefficients at every pixel.
    pub fn uniform(
        width: usize,
        height: usize,
        beta_d: [f32; 3],
        beta_b: [f32; 3],
        b_inf: [f32; 3],
    ) -> Self {
        let n = width * height;
        Medium {
            width,
            height,
            beta_d: beta_d.iter().copied().cycle().take(3 * n).collect(),
            beta_b: beta_b.iter().copied().cycle().take(3 * n).collect(),
            b_inf,
        }
    }

    /// Checks sizes and that every coefficient is finite and non-negative.
    pub fn validate(&self) -> Result<()> {
        let n3 = 3 * self.width * self.height;
        for (what, v) in [("beta_d", &self.beta_d), ("beta_b", &self.beta_b)] {
            if v.len() != n3 {
                return Err(MediumError::from(ShapeError::new(
                    what,
                    format!("[{}, {}, 3] = {n3} values", self.height, self.width),
                    format!("{} values", v.len()),
                )));
            }
            if let Some(i) = v.iter().position(|x| !(x.is_finite() && *x >= 0.0)) {
                return Err(MediumError::Invalid(format!(
                    "{what}[{i}] = {} (must be finite and >= 0)",
                    v[i]
                )));
            }
        }
        if self.b_inf.iter().any(|x| !x.is_finite()) {
            return Err(MediumError::Invalid("b_inf is not finite".into()));
        }
        Ok(())
    }
}

fn check_len(what: &'static str, v: &[f32], n: usize) -> Result<()> {
    Ok(ShapeError::check_len(what, v.len(), n)?)
}

/// Plain-Rust formation: degrades the clean image `j` (`[H, W, 3]`) seen at `depth` (`[H, W]`).
pub fn form(j: &[f32], depth: &[f32], m: &Medium) -> Result<Vec<f32>> {
    m.validate()?;
    let n = m.width * m.height;
    check_len("j [H,W,3]", j, 3 * n)?;
    check_len("depth [H,W]", depth, n)?;
    let mut out = vec![0f32; 3 * n];
    for p in 0..n {
        let d = depth[p];
        for c in 0..3 {
            let i = 3 * p + c;
            let t = (-m.beta_d[i] * d).exp();
            let back = 1.0 - (-m.beta_b[i] * d).exp();
            out[i] = j[i] * t + m.b_inf[c] * back;
        }
    }
    Ok(out)
}

/// Plain-Rust restoration: recovers J from the observed image `i` (`[H, W, 3]`), dividing by the
/// direct transmission clamped below at `t_min`.
pub fn restore(i: &[f32], depth: &[f32], m: &Medium, t_min: f32) -> Result<Vec<f32>> {
    m.validate()?;
    if !(t_min > 0.0 && t_min <= 1.0) {
        return Err(MediumError::Invalid(format!(
            "t_min = {t_min} must be in (0, 1]"
        )));
    }
    let n = m.width * m.height;
    check_len("i [H,W,3]", i, 3 * n)?;
    check_len("depth [H,W]", depth, n)?;
    let mut out = vec![0f32; 3 * n];
    for p in 0..n {
        let d = depth[p];
        for c in 0..3 {
            let k = 3 * p + c;
            let t = (-m.beta_d[k] * d).exp().max(t_min);
            let back = 1.0 - (-m.beta_b[k] * d).exp();
            out[k] = (i[k] - m.b_inf[c] * back) / t;
        }
    }
    Ok(out)
}

/// `[H, W]` flags: 1 where every channel's direct transmission is at least `t_min`, i.e. where
/// restoration is an exact inverse of formation.
pub fn transmission_ok(depth: &[f32], m: &Medium, t_min: f32) -> Result<Vec<bool>> {
    m.validate()?;
    let n = m.width * m.height;
    check_len("depth [H,W]", depth, n)?;
    Ok((0..n)
        .map(|p| (0..3).all(|c| (-m.beta_d[3 * p + c] * depth[p]).exp() >= t_min))
        .collect())
}

/// Depth `[.., H, W]` as `[.., H, W, 1]` for broadcasting against `[.., H, W, 3]`.
fn depth3(depth: &Tensor, like: &Tensor) -> Result<Tensor> {
    let d = if depth.rank() + 1 == like.rank() {
        depth.unsqueeze(depth.rank())?
    } else {
        depth.clone()
    };
    let want: Vec<usize> = like.dims()[..like.rank() - 1].to_vec();
    if d.dims()[..d.rank() - 1] != want[..] || d.dims()[d.rank() - 1] != 1 {
        return Err(MediumError::from(ShapeError::new(
            "depth",
            format!("{want:?} (or with a trailing 1)"),
            format!("{:?}", depth.dims()),
        )));
    }
    Ok(d)
}

fn check_same(what: &'static str, t: &Tensor, like: &Tensor) -> Result<()> {
    if t.dims() != like.dims() {
        return Err(MediumError::from(ShapeError::new(
            what,
            format!("{:?}", like.dims()),
            format!("{:?}", t.dims()),
        )));
    }
    Ok(())
}

/// `b_inf` `[3]` or `[.., 3]` broadcast to `[.., 1, 1, 3]` against an image `[.., H, W, 3]`.
fn b_inf_b(b_inf: &Tensor, like: &Tensor) -> Result<Tensor> {
    let r = like.rank();
    let b = match b_inf.rank() {
        1 => b_inf.clone(),
        k if k + 2 == r => b_inf.unsqueeze(k - 1)?.unsqueeze(k - 1)?,
        _ => {
            return Err(MediumError::from(ShapeError::new(
                "b_inf",
                "[3] or [B, 3]",
                format!("{:?}", b_inf.dims()),
            )))
        }
    };
    Ok(b)
}

/// Differentiable formation. `j`, `beta_d`, `beta_b`: `[.., H, W, 3]`; `depth`: `[.., H, W]`;
/// `b_inf`: `[3]` or `[B, 3]`.
pub fn form_tensor(
    j: &Tensor,
    depth: &Tensor,
    beta_d: &Tensor,
    beta_b: &Tensor,
    b_inf: &Tensor,
) -> Result<Tensor> {
    check_same("beta_d", beta_d, j)?;
    check_same("beta_b", beta_b, j)?;
    let d = depth3(depth, j)?;
    let t = beta_d.broadcast_mul(&d)?.neg()?.exp()?;
    let back = (1.0 - beta_b.broadcast_mul(&d)?.neg()?.exp()?)?;
    Ok((j.mul(&t)? + back.broadcast_mul(&b_inf_b(b_inf, j)?)?)?)
}

/// Differentiable restoration with the transmission clamped at `t_min`. Shapes as [`form_tensor`],
/// with the observed image `i` in place of `j`.
pub fn restore_tensor(
    i: &Tensor,
    depth: &Tensor,
    beta_d: &Tensor,
    beta_b: &Tensor,
    b_inf: &Tensor,
    t_min: f64,
) -> Result<Tensor> {
    check_same("beta_d", beta_d, i)?;
    check_same("beta_b", beta_b, i)?;
    if !(t_min > 0.0 && t_min <= 1.0) {
        return Err(MediumError::Invalid(format!(
            "t_min = {t_min} must be in (0, 1]"
        )));
    }
    let d = depth3(depth, i)?;
    let t = beta_d.broadcast_mul(&d)?.neg()?.exp()?.maximum(t_min)?;
    let back = (1.0 - beta_b.broadcast_mul(&d)?.neg()?.exp()?)?;
    Ok(i.sub(&back.broadcast_mul(&b_inf_b(b_inf, i)?)?)?.div(&t)?)
}

/// Converts a tensor to `f32` values (test and interop helper).
pub fn to_f32_vec(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?)
}
