//! Resizing as interpolation matrices, so every resize is two matmuls with an exact backward:
//! `out = R_y · x · R_xᵀ` per channel. Weights are computed in f64.
//!
//! - [`bicubic_antialias`]: torch `F.interpolate(mode="bicubic", antialias=True)` = PIL's bicubic
//!   (separable, cubic a = -0.5, support scaled by the downsampling factor, weights normalised),
//!   as the DINOv2 position-embedding resize uses (`shared/fixtures/streamvggt/README.md`).
//! - [`bilinear_align_corners`]: `mode="bilinear", align_corners=True` (the DPT head).

use crate::Result;
use candle_core::{DType, Device, Tensor};

fn cubic(x: f64) -> f64 {
    let a = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * a
    } else {
        0.0
    }
}

/// `[out, in]` row-major weights of the antialiased bicubic resize of one axis.
pub fn bicubic_antialias(input: usize, output: usize) -> Vec<f64> {
    let scale = input as f64 / output as f64;
    let fs = scale.max(1.0);
    let support = 2.0 * fs;
    let mut m = vec![0.0; output * input];
    for i in 0..output {
        let center = scale * (i as f64 + 0.5);
        // PIL truncates toward zero, then clips to [0, in).
        let lo = ((center - support + 0.5) as i64).max(0) as usize;
        let hi = ((center + support + 0.5) as i64).clamp(0, input as i64) as usize;
        let row = &mut m[i * input..(i + 1) * input];
        let mut sum = 0.0;
        for j in lo..hi {
            let w = cubic((j as f64 - center + 0.5) / fs);
            row[j] = w;
            sum += w;
        }
        if sum != 0.0 {
            for j in lo..hi {
                row[j] /= sum;
            }
        }
    }
    m
}

/// `[out, in]` weights of bilinear resizing with `align_corners=True`.
pub fn bilinear_align_corners(input: usize, output: usize) -> Vec<f64> {
    let mut m = vec![0.0; output * input];
    for i in 0..output {
        let src = if output > 1 {
            i as f64 * (input as f64 - 1.0) / (output as f64 - 1.0)
        } else {
            0.0
        };
        let j0 = (src.floor() as usize).min(input - 1);
        let j1 = (j0 + 1).min(input - 1);
        let t = src - j0 as f64;
        m[i * input + j0] += 1.0 - t;
        m[i * input + j1] += t;
    }
    m
}

/// An `[out, in]` matrix as a tensor of `dtype`.
pub fn matrix(w: &[f64], out: usize, input: usize, dtype: DType, dev: &Device) -> Result<Tensor> {
    let v: Vec<f32> = w.iter().map(|&x| x as f32).collect();
    Ok(Tensor::from_vec(v, (out, input), dev)?.to_dtype(dtype)?)
}

/// Resizes `x: [N, C, h, w]` to `[N, C, H, W]` with row and column matrices `ry: [H, h]`,
/// `rx: [W, w]`.
pub fn resize(x: &Tensor, ry: &Tensor, rx: &Tensor) -> Result<Tensor> {
    let y = x.broadcast_matmul(&rx.t()?.contiguous()?)?; // [N, C, h, W]
    Ok(ry.broadcast_matmul(&y.contiguous()?)?)
}

/// Bilinear (`align_corners=True`) resize of `x: [N, C, h, w]` to `(out_h, out_w)`.
pub fn bilinear_resize(x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if (h, w) == (out_h, out_w) {
        return Ok(x.clone());
    }
    let (dt, dev) = (x.dtype(), x.device());
    let ry = matrix(&bilinear_align_corners(h, out_h), out_h, h, dt, dev)?;
    let rx = matrix(&bilinear_align_corners(w, out_w), out_w, w, dt, dev)?;
    resize(x, &ry, &rx)
}
