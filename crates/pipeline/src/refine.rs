//! Edge-aware refinement of the dynamic probability: the guided filter of He, Sun and Tang
//! ("Guided Image Filtering", ECCV 2010 / TPAMI 2013, Algorithm 1 with a colour guide), with
//! the recorded frame as the guide.
//!
//! The disentangler predicts `P_final` at the network's input size (224 wide for `small`) and
//! from 14-pixel patch tokens, so its edges are soft and its blobs spill over the background.
//! The filter fits, in every `(2r+1)^2` window, `q = a^T I + b` to the probability by ridge
//! regression on the frame's colours (`eps` the ridge), then averages the windows' models: the
//! output keeps the probability's layout but follows the colour edges of the frame. It is not
//! learned; its two constants were chosen on the validation sequences (`models/small/README.md`).
//!
//! [`guided_filter`] uses integral images (`O(1)` per pixel whatever `r`; about 70 bytes a pixel
//! at its peak); [`guided_filter_reference`]
//! sums every window directly, for the tests. Windows are clipped at the border and normalised
//! by the number of pixels inside, as in the paper's box filter.

use crate::{PipelineError, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// How `P_final` is refined before the threshold.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum MaskRefine {
    /// The network's probability, bilinearly resized to the frame.
    Off,
    /// The guided filter with the frame as the guide.
    #[default]
    Guided,
}

/// Inclusive window bounds `[lo, hi]` of `i` with radius `r` in `0..n`.
fn span(i: usize, r: usize, n: usize) -> (usize, usize) {
    (i.saturating_sub(r), (i + r).min(n - 1))
}

/// Window means of `x(q)` over the clipped `(2r+1)^2` windows of a `w x h` image, through an
/// integral image in f64 (exact sums), stored as f32: one channel at a time keeps the memory at
/// 12 bytes a pixel above the outputs.
fn box_mean(x: impl Fn(usize) -> f64, w: usize, h: usize, r: usize) -> Vec<f32> {
    let iw = w + 1;
    let mut s = vec![0.0f64; iw * (h + 1)];
    for y in 0..h {
        let mut row = 0.0f64;
        for xx in 0..w {
            row += x(y * w + xx);
            s[(y + 1) * iw + xx + 1] = s[y * iw + xx + 1] + row;
        }
    }
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        let (y0, y1) = span(y, r, h);
        for xx in 0..w {
            let (x0, x1) = span(xx, r, w);
            let n = ((y1 - y0 + 1) * (x1 - x0 + 1)) as f64;
            let sum = s[(y1 + 1) * iw + x1 + 1] - s[y0 * iw + x1 + 1] - s[(y1 + 1) * iw + x0]
                + s[y0 * iw + x0];
            out[y * w + xx] = (sum / n) as f32;
        }
    }
    out
}

fn check(guide: &[f32], p: &[f32], w: usize, h: usize, eps: f32) -> Result<()> {
    if w == 0 || h == 0 {
        return Err(PipelineError::Invalid(format!(
            "guided filter: empty {w}x{h} image"
        )));
    }
    if guide.len() != w * h * 3 || p.len() != w * h {
        return Err(PipelineError::Invalid(format!(
            "guided filter: guide has {} values and input {} for {w}x{h} (want [H, W, 3] and [H, W])",
            guide.len(),
            p.len()
        )));
    }
    if !(eps.is_finite() && eps > 0.0) {
        return Err(PipelineError::Invalid(format!(
            "guided filter: eps = {eps} must be positive and finite"
        )));
    }
    Ok(())
}

/// Solves `(S + eps I) a = v` for a symmetric positive definite 3x3 `S` (Cramer's rule).
fn solve3(s: [[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
    let det = |m: [[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(s);
    let mut a = [0.0; 3];
    for (k, ak) in a.iter_mut().enumerate() {
        let mut m = s;
        for row in 0..3 {
            m[row][k] = v[row];
        }
        *ak = det(m) / d;
    }
    a
}

/// The per-window linear model `(a, b)` from window means of `I`, `p`, `I p` and `I I^T`.
fn coefficients(mi: [f64; 3], mp: f64, mip: [f64; 3], mii: [f64; 6], eps: f64) -> ([f64; 3], f64) {
    // mii: I_r I_r, I_r I_g, I_r I_b, I_g I_g, I_g I_b, I_b I_b.
    let cov = |u: usize, v: usize, m: f64| m - mi[u] * mi[v];
    let s = [
        [
            cov(0, 0, mii[0]) + eps,
            cov(0, 1, mii[1]),
            cov(0, 2, mii[2]),
        ],
        [
            cov(0, 1, mii[1]),
            cov(1, 1, mii[3]) + eps,
            cov(1, 2, mii[4]),
        ],
        [
            cov(0, 2, mii[2]),
            cov(1, 2, mii[4]),
            cov(2, 2, mii[5]) + eps,
        ],
    ];
    let v = [0, 1, 2].map(|k| mip[k] - mi[k] * mp);
    let a = solve3(s, v);
    let b = mp - a[0] * mi[0] - a[1] * mi[1] - a[2] * mi[2];
    (a, b)
}

/// The guided filter of `p: [H, W]` with the colour guide `guide: [H, W, 3]` (both in [0, 1]),
/// window radius `r` pixels and ridge `eps`; the output is clamped to [0, 1].
pub fn guided_filter(
    guide: &[f32],
    p: &[f32],
    w: usize,
    h: usize,
    r: usize,
    eps: f32,
) -> Result<Vec<f32>> {
    check(guide, p, w, h, eps)?;
    let n = w * h;
    let g = |q: usize, k: usize| guide[3 * q + k] as f64;
    let pv = |q: usize| p[q] as f64;
    // Window means of I (3), p, I p (3) and the 6 distinct products I_u I_v, a channel per
    // task.
    const PAIRS: [(usize, usize); 6] = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)];
    let mut means: Vec<Vec<f32>> = (0..13)
        .into_par_iter()
        .map(|c| match c {
            0..=2 => box_mean(|q| g(q, c), w, h, r),
            3 => box_mean(pv, w, h, r),
            4..=6 => box_mean(|q| g(q, c - 4) * pv(q), w, h, r),
            _ => {
                let (u, v) = PAIRS[c - 7];
                box_mean(|q| g(q, u) * g(q, v), w, h, r)
            }
        })
        .collect();
    let mii = means.split_off(7);
    let mip = means.split_off(4);
    let mp = means.split_off(3).remove(0);
    let mi = means;
    // The windows' linear models, a (3) and b, then their window means.
    let mut ab = vec![[0.0f32; 4]; n];
    for (q, o) in ab.iter_mut().enumerate() {
        let (a, b) = coefficients(
            [0, 1, 2].map(|k| mi[k][q] as f64),
            mp[q] as f64,
            [0, 1, 2].map(|k| mip[k][q] as f64),
            [0, 1, 2, 3, 4, 5].map(|k| mii[k][q] as f64),
            eps as f64,
        );
        *o = [a[0] as f32, a[1] as f32, a[2] as f32, b as f32];
    }
    drop((mi, mp, mip, mii));
    let mab: Vec<Vec<f32>> = (0..4)
        .into_par_iter()
        .map(|k| box_mean(|q| ab[q][k] as f64, w, h, r))
        .collect();
    Ok((0..n)
        .map(|q| {
            let v = mab[0][q] as f64 * g(q, 0)
                + mab[1][q] as f64 * g(q, 1)
                + mab[2][q] as f64 * g(q, 2)
                + mab[3][q] as f64;
            v.clamp(0.0, 1.0) as f32
        })
        .collect())
}

/// [`guided_filter`] summing every window directly (`O(r^2)` per pixel): the tests' reference.
pub fn guided_filter_reference(
    guide: &[f32],
    p: &[f32],
    w: usize,
    h: usize,
    r: usize,
    eps: f32,
) -> Result<Vec<f32>> {
    check(guide, p, w, h, eps)?;
    let at = |x: usize, y: usize| -> ([f64; 3], f64) {
        let q = y * w + x;
        ([0, 1, 2].map(|k| guide[3 * q + k] as f64), p[q] as f64)
    };
    let mut ab = vec![([0.0f64; 3], 0.0f64); w * h];
    for y in 0..h {
        for x in 0..w {
            let ((y0, y1), (x0, x1)) = (span(y, r, h), span(x, r, w));
            let cnt = ((y1 - y0 + 1) * (x1 - x0 + 1)) as f64;
            let (mut mi, mut mp, mut mip, mut mii) = ([0.0; 3], 0.0, [0.0; 3], [0.0; 6]);
            for yy in y0..=y1 {
                for xx in x0..=x1 {
                    let (i, pv) = at(xx, yy);
                    mp += pv / cnt;
                    let pairs = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)];
                    for k in 0..3 {
                        mi[k] += i[k] / cnt;
                        mip[k] += i[k] * pv / cnt;
                    }
                    for (j, (u, v)) in pairs.iter().enumerate() {
                        mii[j] += i[*u] * i[*v] / cnt;
                    }
                }
            }
            ab[y * w + x] = coefficients(mi, mp, mip, mii, eps as f64);
        }
    }
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let ((y0, y1), (x0, x1)) = (span(y, r, h), span(x, r, w));
            let cnt = ((y1 - y0 + 1) * (x1 - x0 + 1)) as f64;
            let (mut ma, mut mb) = ([0.0f64; 3], 0.0f64);
            for yy in y0..=y1 {
                for xx in x0..=x1 {
                    let (a, b) = ab[yy * w + xx];
                    for k in 0..3 {
                        ma[k] += a[k] / cnt;
                    }
                    mb += b / cnt;
                }
            }
            let (i, _) = at(x, y);
            let v = ma[0] * i[0] + ma[1] * i[1] + ma[2] * i[2] + mb;
            out[y * w + x] = v.clamp(0.0, 1.0) as f32;
        }
    }
    Ok(out)
}
