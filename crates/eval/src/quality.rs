//! No-reference underwater image quality: UCIQE (Yang & Sowmya 2015, the MATLAB recipe) and UIQM
//! (Panetta, Gao & Agaian 2016, paper constants) exactly as defined in
//! `shared/fixtures/metrics/uciqe_uiqm/README.md`. Input: sRGB `uint8` pixels `[H, W, 3]`.

use crate::{EvalError, Result};

/// UCIQE and its components.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Uciqe {
    pub uciqe: f64,
    pub sigma_c: f64,
    pub con_l: f64,
    pub mu_s: f64,
    pub l8_lo: u32,
    pub l8_hi: u32,
}

/// UIQM and its components.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Uiqm {
    pub uiqm: f64,
    pub uicm: f64,
    pub uism: f64,
    pub uiconm: f64,
}

fn check(rgb: &[u8], w: usize, h: usize) -> Result<()> {
    if rgb.len() != w * h * 3 || w == 0 || h == 0 {
        return Err(EvalError::Shape(format!(
            "expected [H={h}, W={w}, 3] = {} bytes, got {}",
            w * h * 3,
            rgb.len()
        )));
    }
    Ok(())
}

/// numpy's round (half to even).
fn round_half_even(x: f64) -> f64 {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 {
        2.0 * (x / 2.0).round()
    } else {
        r
    }
}

/// UCIQE = 0.4680 sigma_c + 0.2745 con_l + 0.2576 mu_s on MATLAB's uint8 Lab (D50).
pub fn uciqe(rgb: &[u8], w: usize, h: usize) -> Result<Uciqe> {
    check(rgb, w, h)?;
    const M: [[f64; 3]; 3] = [
        [0.4360747, 0.3850649, 0.1430804],
        [0.2225045, 0.7168786, 0.0606169],
        [0.0139322, 0.0971045, 0.7141733],
    ];
    const WHITE: [f64; 3] = [0.96422, 1.0, 0.82521];
    let lin = |c: u8| {
        let v = c as f64 / 255.0;
        if v <= 0.04045 {
            v / 12.92
        } else {
            ((v + 0.055) / 1.055).powf(2.4)
        }
    };
    let f = |t: f64| {
        if t > 216.0 / 24389.0 {
            t.cbrt()
        } else {
            (24389.0 / 27.0 * t + 16.0) / 116.0
        }
    };
    let n = w * h;
    let mut l8 = vec![0u8; n];
    let mut chroma = vec![0f64; n];
    let mut sat = vec![0f64; n];
    for p in 0..n {
        let rgb_l = [lin(rgb[3 * p]), lin(rgb[3 * p + 1]), lin(rgb[3 * p + 2])];
        let mut xyz = [0f64; 3];
        for i in 0..3 {
            xyz[i] = (M[i][0] * rgb_l[0] + M[i][1] * rgb_l[1] + M[i][2] * rgb_l[2]) / WHITE[i];
        }
        let (fx, fy, fz) = (f(xyz[0]), f(xyz[1]), f(xyz[2]));
        let (ls, as_, bs) = (116.0 * fy - 16.0, 500.0 * (fx - fy), 200.0 * (fy - fz));
        let q = |v: f64| round_half_even(v).clamp(0.0, 255.0);
        let (lq, aq, bq) = (q(ls * 255.0 / 100.0), q(as_ + 128.0), q(bs + 128.0));
        l8[p] = lq as u8;
        let (l, a, b) = (lq / 255.0, aq / 255.0, bq / 255.0);
        let c = (a * a + b * b).sqrt();
        chroma[p] = c;
        sat[p] = c / (c * c + l * l).sqrt();
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let mu_s = mean(&sat);
    let mc = mean(&chroma);
    let sigma_c = (chroma
        .iter()
        .map(|&c| (1.0 - (mc / c) * (mc / c)).abs())
        .sum::<f64>()
        / n as f64)
        .sqrt();
    let mut hist = [0usize; 256];
    for &v in &l8 {
        hist[v as usize] += 1;
    }
    let (mut lo, mut hi, mut cum) = (None, None, 0usize);
    for (k, &c) in hist.iter().enumerate() {
        cum += c;
        let cdf = cum as f64 / n as f64;
        if lo.is_none() && cdf > 0.01 {
            lo = Some(k as u32);
        }
        if hi.is_none() && cdf >= 0.99 {
            hi = Some(k as u32);
        }
    }
    let (l8_lo, l8_hi) = (lo.unwrap_or(0), hi.unwrap_or(255));
    let con_l = (l8_hi as f64 - l8_lo as f64) / 255.0;
    Ok(Uciqe {
        uciqe: 0.4680 * sigma_c + 0.2745 * con_l + 0.2576 * mu_s,
        sigma_c,
        con_l,
        mu_s,
        l8_lo,
        l8_hi,
    })
}

/// Asymmetric alpha-trimmed mean (alpha = 0.1 each side) and the variance about it over all pixels.
fn trimmed_stats(mut x: Vec<f64>) -> (f64, f64) {
    let k = x.len();
    let (tl, tr) = (k.div_ceil(10), k / 10);
    let all_mean_src = x.clone();
    x.sort_by(|a, b| a.total_cmp(b));
    let kept = &x[tl..k - tr];
    let mu = kept.iter().sum::<f64>() / (k - tl - tr) as f64;
    let var = all_mean_src
        .iter()
        .map(|v| (v - mu) * (v - mu))
        .sum::<f64>()
        / k as f64;
    (mu, var)
}

/// scipy.ndimage.sobel magnitude (mode 'reflect': x[-1] = x[0]) of one channel, `[H, W]`.
fn sobel_mag(c: &[f64], w: usize, h: usize) -> Vec<f64> {
    let at = |r: isize, col: isize| {
        let rr = if r < 0 {
            -r - 1
        } else if r >= h as isize {
            2 * h as isize - r - 1
        } else {
            r
        };
        let cc = if col < 0 {
            -col - 1
        } else if col >= w as isize {
            2 * w as isize - col - 1
        } else {
            col
        };
        c[rr as usize * w + cc as usize]
    };
    let mut out = vec![0f64; w * h];
    for r in 0..h as isize {
        for col in 0..w as isize {
            // axis 0: derivative along rows, smoothing along columns.
            let d0 = |cc: isize| at(r + 1, cc) - at(r - 1, cc);
            let gx = d0(col - 1) + 2.0 * d0(col) + d0(col + 1);
            let d1 = |rr: isize| at(rr, col + 1) - at(rr, col - 1);
            let gy = d1(r - 1) + 2.0 * d1(r) + d1(r + 1);
            out[r as usize * w + col as usize] = gx.hypot(gy);
        }
    }
    out
}

/// (max, min) over block (`bx`, `by`) of 10x10 pixels anchored top-left, all `ch` interleaved
/// channels of `x` (`[H, W, ch]`).
fn block_extrema(x: &[f64], w: usize, ch: usize, bx: usize, by: usize) -> (f64, f64) {
    let (mut mx, mut mn) = (f64::NEG_INFINITY, f64::INFINITY);
    for r in by * 10..by * 10 + 10 {
        let row = &x[(r * w + bx * 10) * ch..(r * w + bx * 10 + 10) * ch];
        for &v in row {
            mx = mx.max(v);
            mn = mn.min(v);
        }
    }
    (mx, mn)
}

/// EME over `k1 x k2` 10x10 blocks anchored top-left.
fn eme(x: &[f64], w: usize, k1: usize, k2: usize) -> f64 {
    let mut s = 0.0;
    for by in 0..k2 {
        for bx in 0..k1 {
            let (mx, mn) = block_extrema(x, w, 1, bx, by);
            if mn != 0.0 && mx != 0.0 {
                s += (mx / mn).ln();
            }
        }
    }
    2.0 / (k1 * k2) as f64 * s
}

/// UIQM = 0.0282 UICM + 0.2953 UISM + 3.5753 UIConM (float64 on the 0..255 scale, 10x10 blocks).
pub fn uiqm(rgb: &[u8], w: usize, h: usize) -> Result<Uiqm> {
    check(rgb, w, h)?;
    let (k1, k2) = (w / 10, h / 10);
    if k1 == 0 || k2 == 0 {
        return Err(EvalError::Shape(format!(
            "UIQM needs at least 10x10 pixels, got {w}x{h}"
        )));
    }
    let n = w * h;
    let ch = |c: usize| (0..n).map(|p| rgb[3 * p + c] as f64).collect::<Vec<f64>>();
    let (r, g, b) = (ch(0), ch(1), ch(2));
    let rg: Vec<f64> = (0..n).map(|p| r[p] - g[p]).collect();
    let yb: Vec<f64> = (0..n).map(|p| (r[p] + g[p]) / 2.0 - b[p]).collect();
    let (mu_rg, var_rg) = trimmed_stats(rg);
    let (mu_yb, var_yb) = trimmed_stats(yb);
    let uicm = -0.0268 * (mu_rg * mu_rg + mu_yb * mu_yb).sqrt() + 0.1586 * (var_rg + var_yb).sqrt();
    let eme_of = |c: &[f64]| {
        let mut mag = sobel_mag(c, w, h);
        let m = mag.iter().fold(0f64, |a, &v| a.max(v));
        if m > 0.0 {
            mag.iter_mut().for_each(|v| *v *= 255.0 / m);
        }
        let edge: Vec<f64> = mag.iter().zip(c).map(|(a, b)| a * b).collect();
        eme(&edge, w, k1, k2)
    };
    let uism = 0.299 * eme_of(&r) + 0.587 * eme_of(&g) + 0.114 * eme_of(&b);
    let rgb_f: Vec<f64> = rgb.iter().map(|&v| v as f64).collect();
    let mut s = 0.0;
    for by in 0..k2 {
        for bx in 0..k1 {
            let (mx, mn) = block_extrema(&rgb_f, w, 3, bx, by);
            let (top, bot) = (mx - mn, mx + mn);
            if top != 0.0 && bot != 0.0 {
                let q = top / bot;
                s += q * q.ln();
            }
        }
    }
    let uiconm = -s / (k1 * k2) as f64;
    Ok(Uiqm {
        uiqm: 0.0282 * uicm + 0.2953 * uism + 3.5753 * uiconm,
        uicm,
        uism,
        uiconm,
    })
}
