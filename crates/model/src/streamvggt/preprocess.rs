//! Input preprocessing as StreamVGGT's `load_and_preprocess_images(mode="crop")`: resize to the
//! model width (518 for `full`) with the height scaled by the same factor and rounded (Python's
//! round half to even) to a multiple of 14, bicubic with antialiasing (PIL's `BICUBIC` filter,
//! the kernel of [`crate::nn::interp::bicubic_antialias`]), then centre-crop the height to the width
//! when taller. ImageNet normalisation happens inside the model. The mapping back to the
//! original pixels ([`Preprocessed::intrinsics_in_original`]) undoes scale and crop.
//!
//! PIL resizes 8-bit images with fixed-point weights and rounds after each pass; this works in
//! float, so pixels can differ from PIL's by about one 8-bit level.

use crate::nn::interp::{bicubic_antialias, matrix, resize};
use crate::{ModelError, Result};
use candle_core::{DType, Device, Tensor};
use nemosplat_splat::ShapeError;

/// How original pixels relate to model-input pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Preprocessed {
    pub original: (usize, usize),
    /// Model input `(height, width)`.
    pub input: (usize, usize),
    /// Input pixels per original pixel, horizontally and vertically (before the crop).
    pub scale: (f64, f64),
    /// Rows removed at the top by the centre crop (input pixels).
    pub crop_top: usize,
}

impl Preprocessed {
    /// `[fx, fy, cx, cy]` of model-input pixels in original pixels.
    pub fn intrinsics_in_original(&self, k: [f64; 4]) -> [f64; 4] {
        crate::streamvggt::pose::intrinsics_in_original(
            k,
            self.scale.0,
            self.scale.1,
            self.crop_top as f64,
        )
    }
}

/// Python's `round` (half to even).
fn round_half_even(x: f64) -> f64 {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 && r % 2.0 != 0.0 {
        r - x.signum()
    } else {
        r
    }
}

/// The model-input size for an original `height x width` image at model width `target`.
pub fn input_size(
    height: usize,
    width: usize,
    target: usize,
    patch: usize,
) -> (usize, usize, usize) {
    let h = round_half_even(height as f64 * (target as f64 / width as f64) / patch as f64) as usize
        * patch;
    let h = h.max(patch);
    let crop = if h > target { (h - target) / 2 } else { 0 };
    (h, h.min(target).max(patch), crop)
}

/// Resizes frames `rgb[i]: [H, W, 3]` (f32 in [0, 1], one size) to `[S, 3, H', W']`.
pub fn preprocess(
    frames: &[&[f32]],
    height: usize,
    width: usize,
    target: usize,
    patch: usize,
    dev: &Device,
) -> Result<(Tensor, Preprocessed)> {
    if frames.is_empty() {
        return Err(ModelError::Invalid("no frames to preprocess".into()));
    }
    if let Some((i, f)) = frames
        .iter()
        .enumerate()
        .find(|(_, f)| f.len() != 3 * height * width)
    {
        return Err(ModelError::from(ShapeError::new(
            "frame",
            format!(
                "{height}x{width}x3 = {} values (frame 0's size)",
                3 * height * width
            ),
            format!("{} values in frame {i}", f.len()),
        )));
    }
    let (h_res, h_out, crop) = input_size(height, width, target, patch);
    let ry = matrix(
        &bicubic_antialias(height, h_res),
        h_res,
        height,
        DType::F32,
        dev,
    )?;
    let rx = matrix(
        &bicubic_antialias(width, target),
        target,
        width,
        DType::F32,
        dev,
    )?;
    let mut all = Vec::with_capacity(frames.len() * 3 * height * width);
    for f in frames {
        all.extend_from_slice(f);
    }
    let x = Tensor::from_vec(all, (frames.len(), height, width, 3), dev)?
        .permute((0, 3, 1, 2))?
        .contiguous()?;
    let y = resize(&x, &ry, &rx)?.clamp(0f32, 1f32)?;
    let y = y.narrow(2, crop, h_out)?.contiguous()?;
    Ok((
        y,
        Preprocessed {
            original: (height, width),
            input: (h_out, target),
            scale: (target as f64 / width as f64, h_res as f64 / height as f64),
            crop_top: crop,
        },
    ))
}
