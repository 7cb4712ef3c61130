//! Full-reference image metrics on `[H, W, 3]` images in [0, 1], computed in float64
//! (`shared/fixtures/metrics/image_pairs/README.md`, "Exact definitions").

use crate::{EvalError, Result};

fn check(a: &[f64], b: &[f64], w: usize, h: usize) -> Result<()> {
    if a.len() != b.len() || a.len() != w * h * 3 || w == 0 || h == 0 {
        return Err(EvalError::Shape(format!(
            "images must both be [H={h}, W={w}, 3] = {} values, got {} and {}",
            w * h * 3,
            a.len(),
            b.len()
        )));
    }
    Ok(())
}

/// Mean squared error over all entries.
pub fn mse(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>() / a.len().max(1) as f64
}

/// PSNR with data range 1: `10 log10(1 / MSE)`; `f64::INFINITY` for identical images.
pub fn psnr(a: &[f64], b: &[f64]) -> Result<f64> {
    if a.len() != b.len() || a.is_empty() {
        return Err(EvalError::Shape(format!(
            "{} vs {} values",
            a.len(),
            b.len()
        )));
    }
    Ok(psnr_from_mse(mse(a, b)))
}

/// PSNR with data range 1 of a mean squared error: `10 log10(1 / mse)`, infinite for 0, NaN
/// for NaN (nothing scored). The one PSNR of the workspace: every other is built on it.
pub fn psnr_from_mse(mse: f64) -> f64 {
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (1.0 / mse).log10()
    }
}

/// Squared error and entry count of two `[N, 3]` f32 images over the pixels where `mask: [N]`
/// holds (all pixels without a mask), accumulated into `(se, n)` so that several frames pool.
pub fn accumulate_se(a: &[f32], b: &[f32], mask: Option<&[bool]>, acc: &mut (f64, usize)) {
    for (p, (x, y)) in a.chunks_exact(3).zip(b.chunks_exact(3)).enumerate() {
        if mask.is_some_and(|m| !m[p]) {
            continue;
        }
        for c in 0..3 {
            let d = f64::from(x[c]) - f64::from(y[c]);
            acc.0 += d * d;
        }
        acc.1 += 3;
    }
}

/// PSNR of pooled squared errors `(se, n)`; NaN when nothing was scored.
pub fn psnr_of_se((se, n): (f64, usize)) -> f64 {
    if n == 0 {
        f64::NAN
    } else {
        psnr_from_mse(se / n as f64)
    }
}

/// PSNR of two `[N, 3]` f32 images on the pixels of `mask` (NaN when it is empty).
pub fn masked_psnr(a: &[f32], b: &[f32], mask: Option<&[bool]>) -> f64 {
    let mut acc = (0.0, 0);
    accumulate_se(a, b, mask, &mut acc);
    psnr_of_se(acc)
}

/// The 11-tap Gaussian window (sigma 1.5) normalised to sum 1.
fn gauss11() -> [f64; 11] {
    let mut g = [0f64; 11];
    for (i, v) in g.iter_mut().enumerate() {
        let x = i as f64 - 5.0;
        *v = (-(x * x) / (2.0 * 1.5 * 1.5)).exp();
    }
    let s: f64 = g.iter().sum();
    g.map(|v| v / s)
}

/// Separable 11x11 Gaussian correlation of one channel with zero padding, 'same' size.
fn blur(x: &[f64], w: usize, h: usize, g: &[f64; 11]) -> Vec<f64> {
    let mut tmp = vec![0f64; w * h];
    for r in 0..h {
        for c in 0..w {
            let mut s = 0.0;
            for (k, gk) in g.iter().enumerate() {
                let cc = c as isize + k as isize - 5;
                if cc >= 0 && (cc as usize) < w {
                    s += gk * x[r * w + cc as usize];
                }
            }
            tmp[r * w + c] = s;
        }
    }
    let mut out = vec![0f64; w * h];
    for r in 0..h {
        for c in 0..w {
            let mut s = 0.0;
            for (k, gk) in g.iter().enumerate() {
                let rr = r as isize + k as isize - 5;
                if rr >= 0 && (rr as usize) < h {
                    s += gk * tmp[rr as usize * w + c];
                }
            }
            out[r * w + c] = s;
        }
    }
    out
}

/// The SSIM map `[3][H*W]` of the 3DGS definition (zero padding).
fn ssim_map(a: &[f64], b: &[f64], w: usize, h: usize) -> Vec<Vec<f64>> {
    let g = gauss11();
    let (c1, c2) = (0.01f64 * 0.01, 0.03f64 * 0.03);
    (0..3)
        .map(|ch| {
            let pa: Vec<f64> = (0..w * h).map(|p| a[3 * p + ch]).collect();
            let pb: Vec<f64> = (0..w * h).map(|p| b[3 * p + ch]).collect();
            let sq =
                |v: &[f64], u: &[f64]| v.iter().zip(u).map(|(x, y)| x * y).collect::<Vec<f64>>();
            let (mu_a, mu_b) = (blur(&pa, w, h, &g), blur(&pb, w, h, &g));
            let (e_aa, e_bb, e_ab) = (
                blur(&sq(&pa, &pa), w, h, &g),
                blur(&sq(&pb, &pb), w, h, &g),
                blur(&sq(&pa, &pb), w, h, &g),
            );
            (0..w * h)
                .map(|p| {
                    let (ma, mb) = (mu_a[p], mu_b[p]);
                    let va = e_aa[p] - ma * ma;
                    let vb = e_bb[p] - mb * mb;
                    let cab = e_ab[p] - ma * mb;
                    ((2.0 * ma * mb + c1) * (2.0 * cab + c2))
                        / ((ma * ma + mb * mb + c1) * (va + vb + c2))
                })
                .collect()
        })
        .collect()
}

/// SSIM as INRIA 3DGS `utils/loss_utils.ssim`: 11x11 Gaussian (sigma 1.5), zero padding,
/// population moments, mean over every pixel and channel (borders included).
pub fn ssim_3dgs(a: &[f64], b: &[f64], w: usize, h: usize) -> Result<f64> {
    check(a, b, w, h)?;
    let m = ssim_map(a, b, w, h);
    Ok(m.iter().flatten().sum::<f64>() / (3 * w * h) as f64)
}

/// SSIM as `skimage.metrics.structural_similarity(gaussian_weights=True, sigma=1.5,
/// use_sample_covariance=False, data_range=1, channel_axis=-1)` on float64: the same map, averaged
/// over the interior that excludes 5 pixels on every side (where padding cannot matter).
pub fn ssim_skimage(a: &[f64], b: &[f64], w: usize, h: usize) -> Result<f64> {
    check(a, b, w, h)?;
    if w <= 10 || h <= 10 {
        return Err(EvalError::Shape(format!(
            "skimage SSIM needs images larger than 11x11, got {w}x{h}"
        )));
    }
    let m = ssim_map(a, b, w, h);
    let mut s = 0.0;
    let mut n = 0usize;
    for ch in &m {
        for r in 5..h - 5 {
            for c in 5..w - 5 {
                s += ch[r * w + c];
                n += 1;
            }
        }
    }
    Ok(s / n as f64)
}
