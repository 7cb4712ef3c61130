//! The training objectives of NemoSplat (paper, Sec. Geometry Estimator, Promptable Dynamic
//! Disentangler, Media-Aware Gaussian Predictor), on candle tensors.
//!
//! Normalisation, which the paper leaves open: every term is a mean over the elements it names
//! (pixels, channels, frames), so a weight means the same at every image size and clip length;
//! the paper's `sum_i` over frames in `L_phys-render` becomes a mean over frames for the same
//! reason. The water terms (`L_Binf`, `L_J`, `L_Jerlov`, `L_TV`) live in `nemosplat-medium` and
//! are re-exported here.
//!
//! Every function checks ranks and sizes at entry and is built from ops whose backward candle
//! implements (abs, minimum, log, exp, sqr, mul, sum, index_select), so gradients reach every
//! input that has one.

use crate::{Result, TrainError};
use candle_core::{DType, Tensor, D};
use nemosplat_medium::losses::MediumLossWeights;
pub use nemosplat_medium::losses::{far_water_mask, l_binf, l_j, l_jerlov, l_tv};
use nemosplat_splat::ShapeError;
use serde::{Deserialize, Serialize};

/// Probabilities are clamped to `[EPS_PROB, 1 - EPS_PROB]` inside the BCE (log 0 would be -inf).
pub const EPS_PROB: f64 = 1e-6;
/// Additive smoothing of the Dice ratio (the usual "soft Dice" +1, which also makes an empty
/// prediction of an empty target a perfect score).
pub const DICE_SMOOTH: f64 = 1.0;

/// Every loss weight of the paper's objectives (`L_geo`, the mask losses, `L_render`), in the
/// training config. The paper gives no values (they are in its supplementary material); these
/// defaults balance the terms at the magnitudes they take on our synthetic data at the start of
/// training: pose and depth Huber terms are O(0.1), BCE + Dice O(1), the photometric L2 O(0.01).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LossWeights {
    /// `lambda_pt`: Huber on the 9-number pose encoding against the teacher.
    pub pt: f64,
    /// `lambda_dt`: confidence-weighted Huber on depth against the teacher.
    pub dt: f64,
    /// `lambda_ssi`: scale-shift-invariant log-depth against the pseudo-label.
    pub ssi: f64,
    /// Huber transition point (residuals beyond it count linearly), in the target's units.
    pub huber_delta: f64,
    /// Weight of `L_dyn` (BCE + 0.5 Dice of the dynamic mask).
    pub dyn_mask: f64,
    /// Upper bound of the class-balancing weight of the dynamic pixels in `L_dyn`'s BCE: each
    /// positive pixel weighs `min(n_neg / n_pos, dyn_pos_weight_max)` (and the BCE is normalised
    /// by the sum of weights). `1` is the paper's plain BCE. Animals cover 2-6 % of the pixels of
    /// our sequences; without balancing the head settles on "nothing moves" (IoU 0).
    pub dyn_pos_weight_max: f64,
    /// Weight of `L_wat` (boundary-weighted BCE + 0.5 Dice of the water mask).
    pub wat_mask: f64,
    /// Weight of `L_sem` (1 - cosine to the class text embedding).
    pub sem: f64,
    /// `lambda_phys`: `L_phys-render`.
    pub phys: f64,
    /// `lambda_lpips` inside `L_phys-render`.
    pub lpips: f64,
    /// `lambda_dc`: rendered Gaussian depth against the DPT depth.
    pub dc: f64,
    /// `lambda_water`, `lambda_Binf`, `lambda_J`, `lambda_Jerlov`, `lambda_TV`.
    pub water: f64,
    pub b_inf: f64,
    pub j: f64,
    pub jerlov: f64,
    pub tv: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        let m = MediumLossWeights::default();
        LossWeights {
            pt: 1.0,
            dt: 1.0,
            ssi: 0.5,
            huber_delta: 1.0,
            dyn_mask: 1.0,
            dyn_pos_weight_max: 1.0,
            wat_mask: 1.0,
            sem: 0.5,
            phys: 1.0,
            lpips: 0.1,
            dc: 0.1,
            water: m.water,
            b_inf: m.b_inf,
            j: m.j,
            jerlov: m.jerlov,
            tv: m.tv,
        }
    }
}

fn same_dims(what: &'static str, a: &Tensor, b: &Tensor) -> Result<()> {
    if a.dims() != b.dims() {
        return Err(TrainError::from(ShapeError::new(
            what,
            format!("{:?} (the prediction's shape)", a.dims()),
            format!("{:?}", b.dims()),
        )));
    }
    Ok(())
}

fn last_dim(what: &'static str, t: &Tensor, n: usize) -> Result<()> {
    if t.rank() == 0 || t.dims()[t.rank() - 1] != n {
        return Err(TrainError::from(ShapeError::new(
            what,
            format!("[.., {n}]"),
            format!("{:?}", t.dims()),
        )));
    }
    Ok(())
}

/// Mean of `x` over the elements where `mask` is 1 (`mask` broadcast to `x`); 0 when the mask
/// is empty (no element to learn from, no gradient).
fn masked_mean(x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    match mask {
        None => Ok(x.mean_all()?),
        Some(m) => {
            let m = m.to_dtype(x.dtype())?.broadcast_as(x.shape())?;
            let n = m.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
            if n <= 0.0 {
                return Ok(x.sum_all()?.zeros_like()?);
            }
            Ok((x.mul(&m)?.sum_all()? / n)?)
        }
    }
}

/// Element-wise Huber of `pred - target`: `r^2 / 2` for `|r| <= delta`, `delta (|r| - delta/2)`
/// beyond, written as `q^2/2 + delta (|r| - q)` with `q = min(|r|, delta)` so it is one
/// differentiable expression.
pub fn huber_elementwise(pred: &Tensor, target: &Tensor, delta: f64) -> Result<Tensor> {
    same_dims("Huber target", pred, target)?;
    if delta.is_nan() || delta <= 0.0 {
        return Err(TrainError::Invalid(format!(
            "Huber delta {delta} must be positive"
        )));
    }
    let a = pred.sub(target)?.abs()?;
    let q = a.minimum(delta)?;
    Ok(((q.sqr()? * 0.5)? + (a.sub(&q)? * delta)?)?)
}

/// `L_pt = Huber(p, p_teacher)`: mean Huber over the 9-number pose encodings
/// (`absT_quaR_FoV`: translation, quaternion, two fields of view). `pose, teacher: [.., 9]`.
pub fn l_pt(pose: &Tensor, teacher: &Tensor, delta: f64) -> Result<Tensor> {
    last_dim("pose encoding", pose, 9)?;
    Ok(huber_elementwise(pose, teacher, delta)?.mean_all()?)
}

/// `L_dt = C_teacher ⊙ Huber(D_dpt, D_teacher)`, a mean over pixels. `depth, teacher, conf:
/// [.., H, W]`; `valid` (optional, same shape, 0/1) drops pixels the teacher has no depth for.
pub fn l_dt(
    depth: &Tensor,
    teacher: &Tensor,
    conf: &Tensor,
    valid: Option<&Tensor>,
    delta: f64,
) -> Result<Tensor> {
    same_dims("teacher confidence", depth, conf)?;
    let h = huber_elementwise(depth, teacher, delta)?;
    masked_mean(&h.mul(conf)?, valid)
}

/// `L_ssi = mean(dD^2) - mean(dD)^2` with `dD = log D_dpt - log D_pseudo`, per frame, then
/// averaged over frames: the variance of the log-ratio, zero for any `D_dpt = s D_pseudo`
/// (so it constrains structure, not scale; "shift" in log space is the scale).
/// `depth, pseudo: [S, H, W]` (positive; clamped at 1e-6 before the log); `valid: [S, H, W]`.
pub fn l_ssi(depth: &Tensor, pseudo: &Tensor, valid: Option<&Tensor>) -> Result<Tensor> {
    same_dims("pseudo-label depth", depth, pseudo)?;
    if depth.rank() != 3 {
        return Err(TrainError::from(ShapeError::new(
            "depth",
            "[S, H, W]",
            format!("{:?}", depth.dims()),
        )));
    }
    let dd = depth
        .clamp(1e-6, f64::INFINITY)?
        .log()?
        .sub(&pseudo.clamp(1e-6, f64::INFINITY)?.log()?)?;
    let s = depth.dim(0)?;
    let mut total = dd.sum_all()?.zeros_like()?;
    let mut frames = 0usize;
    for i in 0..s {
        let d = dd.get(i)?;
        let m = valid.map(|v| v.get(i)).transpose()?;
        let n = match &m {
            None => d.elem_count() as f64,
            Some(m) => m.to_dtype(DType::F64)?.sum_all()?.to_scalar::<f64>()?,
        };
        if n <= 0.0 {
            continue;
        }
        let mean = masked_mean(&d, m.as_ref())?;
        let mean_sq = masked_mean(&d.sqr()?, m.as_ref())?;
        total = (total + mean_sq.sub(&mean.sqr()?)?)?;
        frames += 1;
    }
    if frames == 0 {
        return Ok(total);
    }
    Ok((total / frames as f64)?)
}

/// Element-wise binary cross-entropy of probabilities `p` against targets `y` in [0, 1].
pub fn bce_elementwise(p: &Tensor, y: &Tensor) -> Result<Tensor> {
    same_dims("mask target", p, y)?;
    let p = p.clamp(EPS_PROB, 1.0 - EPS_PROB)?;
    let y = y.to_dtype(p.dtype())?;
    let pos = y.mul(&p.log()?)?;
    let neg = y.affine(-1.0, 1.0)?.mul(&p.affine(-1.0, 1.0)?.log()?)?;
    Ok(pos.add(&neg)?.neg()?)
}

/// Soft Dice loss `1 - (2 sum p y + 1) / (sum p + sum y + 1)` per frame, averaged over frames.
/// `p, y: [S, H, W]`.
pub fn dice(p: &Tensor, y: &Tensor) -> Result<Tensor> {
    same_dims("mask target", p, y)?;
    if p.rank() != 3 {
        return Err(TrainError::from(ShapeError::new(
            "mask",
            "[S, H, W]",
            format!("{:?}", p.dims()),
        )));
    }
    let y = y.to_dtype(p.dtype())?;
    let inter = p.mul(&y)?.sum((1, 2))?;
    let denom = ((p.sum((1, 2))? + y.sum((1, 2))?)? + DICE_SMOOTH)?;
    let ratio = ((inter * 2.0)? + DICE_SMOOTH)?.div(&denom)?;
    Ok(ratio.affine(-1.0, 1.0)?.mean_all()?)
}

/// `L_dyn = BCE(M_dyn, M*_dyn) + 0.5 Dice(M_dyn, M*_dyn)`. `prob, target: [S, H, W]`.
/// `pos_weight_max` bounds the class-balancing weight of the positive pixels (see
/// [`LossWeights::dyn_pos_weight_max`]); `1` gives the plain mean BCE.
pub fn l_dyn(prob: &Tensor, target: &Tensor, pos_weight_max: f64) -> Result<Tensor> {
    let bce = bce_elementwise(prob, target)?;
    let b = if pos_weight_max > 1.0 {
        let y = target.to_dtype(bce.dtype())?;
        let n = y.elem_count() as f64;
        let n_pos = y.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        // The weight is a constant of the batch (no gradient through the counts).
        let w_pos = if n_pos > 0.0 {
            ((n - n_pos) / n_pos).clamp(1.0, pos_weight_max)
        } else {
            1.0
        };
        let wts = y.affine(w_pos - 1.0, 1.0)?;
        let norm = n + (w_pos - 1.0) * n_pos;
        (bce.mul(&wts)?.sum_all()? / norm)?
    } else {
        bce.mean_all()?
    };
    Ok((b + (dice(prob, target)? * 0.5)?)?)
}

/// `L_wat = W_bound ⊙ BCE(M_wat, M*_wat) + 0.5 Dice(M_wat, M*_wat)`. `prob, target: [S, H, W]`;
/// `w_bound: [H, W]` (see `nemosplat_model::heads::disentangler::boundary_weight`), broadcast over
/// frames; the weighted BCE is a mean over pixels.
pub fn l_wat(prob: &Tensor, target: &Tensor, w_bound: &Tensor) -> Result<Tensor> {
    let b = bce_elementwise(prob, target)?;
    let r = b.rank();
    if w_bound.rank() != 2 || r < 2 || w_bound.dims() != &b.dims()[r - 2..] {
        return Err(TrainError::from(ShapeError::new(
            "boundary weight",
            format!("{:?}", &b.dims()[r.saturating_sub(2)..]),
            format!("{:?}", w_bound.dims()),
        )));
    }
    let wb = b.broadcast_mul(&w_bound.to_dtype(b.dtype())?)?.mean_all()?;
    Ok((wb + (dice(prob, target)? * 0.5)?)?)
}

/// `L_sem = 1 - E_hat · E_text`: the per-pixel embedding against the (L2-normalised) text
/// embedding of the pixel's class, a mean over pixels.
/// `embedding: [S, E, H, W]` (L2-normalised along E, as the disentangler outputs it);
/// `class_text: [K, E]` the text embedding of each class (index 0 the background's);
/// `class_map: [S, H, W]` class indices (u32); `valid: [S, H, W]` optional.
pub fn l_sem(
    embedding: &Tensor,
    class_text: &Tensor,
    class_map: &Tensor,
    valid: Option<&Tensor>,
) -> Result<Tensor> {
    let (s, e, h, w) = embedding.dims4()?;
    let (k, e2) = class_text.dims2()?;
    if e2 != e {
        return Err(TrainError::from(ShapeError::new(
            "class text embeddings",
            format!("[K, {e}] (the embedding width)"),
            format!("{:?}", class_text.dims()),
        )));
    }
    if class_map.dims() != [s, h, w] {
        return Err(TrainError::from(ShapeError::new(
            "class map",
            format!("[{s}, {h}, {w}]"),
            format!("{:?}", class_map.dims()),
        )));
    }
    let ids = class_map.to_dtype(DType::U32)?.flatten_all()?;
    let max = ids.max(0)?.to_scalar::<u32>()? as usize;
    if max >= k {
        return Err(TrainError::Invalid(format!(
            "class map holds class {max} but only {k} class embeddings were given"
        )));
    }
    let tgt = class_text.index_select(&ids, 0)?; // [S*H*W, E]
    let emb = embedding.permute((0, 2, 3, 1))?.reshape((s * h * w, e))?;
    let cos = emb.mul(&tgt.to_dtype(emb.dtype())?)?.sum(D::Minus1)?;
    let loss = cos.affine(-1.0, 1.0)?.reshape((s, h, w))?;
    masked_mean(&loss, valid)
}

/// `L_phys-render = mean_i ( ||I_raw,i - I_obs,i||^2 + lambda_lpips LPIPS(I_raw,i, I_obs,i) )`,
/// the squared error a mean over pixels and channels. `i_raw, i_obs: [S, H, W, 3]` in [0, 1];
/// `lpips`: the perceptual network (None, or `lambda_lpips = 0`, drops the term).
pub fn l_phys_render(
    i_raw: &Tensor,
    i_obs: &Tensor,
    lpips: Option<&nemosplat_eval::lpips::Lpips>,
    lambda_lpips: f64,
) -> Result<Tensor> {
    same_dims("rendered I_obs", i_raw, i_obs)?;
    if i_raw.rank() != 4 {
        return Err(TrainError::from(ShapeError::new(
            "I_raw",
            "[S, H, W, 3]",
            format!("{:?}", i_raw.dims()),
        )));
    }
    last_dim("I_raw", i_raw, 3)?;
    let l2 = i_raw.sub(i_obs)?.sqr()?.mean_all()?;
    match lpips {
        Some(net) if lambda_lpips != 0.0 => {
            let p = net.distance_tensor(i_raw, i_obs)?.mean_all()?;
            Ok((l2 + (p * lambda_lpips)?)?)
        }
        _ => Ok(l2),
    }
}

/// `L_dc = || D_dpt - D_gs ||_1`, a mean over the pixels in `mask` (where the Gaussians cover the
/// pixel: elsewhere the rendered depth is that of empty water). `[.., H, W]`.
pub fn l_dc(depth_dpt: &Tensor, depth_gs: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    same_dims("rendered Gaussian depth", depth_dpt, depth_gs)?;
    masked_mean(&depth_dpt.sub(depth_gs)?.abs()?, mask)
}
