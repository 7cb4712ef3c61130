//! The refinement's per-frame objective and its vector-Jacobian product, over plain slices and
//! generic over the scalar (f32 to run, f64 for the finite-difference tests):
//!
//! - the formation model on the rasterizer's outputs (paper, Eq. underwater_formation), with
//!   coverage: a pixel whose rays meet surfaces with accumulated opacity `alpha` at expected depth
//!   `z` and the rest open water renders `I = rgb e^{-beta_D z} + B_inf (1 - alpha e^{-beta_B z})`
//!   (`rgb` is the rasterizer's alpha-premultiplied colour), so a ray that meets nothing renders
//!   exactly `B_inf`;
//! - the rendering loss `(1 - lambda) L1 + lambda (1 - SSIM)` of 3DGS (Kerbl et al. 2023, 11-tap
//!   Gaussian window, sigma 1.5, zero padding, the map averaged);
//! - `L_dc` as a scale-invariant log-depth prior to the network's depth (Eigen et al. 2014 with
//!   lambda 1: the variance of the log ratio), since the network's depth has no metric scale;
//! - the gray-world prior on the water-free render (SeaSplat, Yang et al. 2025; Sea-thru's
//!   white balance): the mean colour of the covered pixels, `g_c = sum rgb_c / sum alpha`, has
//!   equal channels, `L_gw = sum_c (g_c - mean(g))^2`. The recording alone cannot tell a red
//!   surface far away in clear water from a grey one in red-absorbing water (colour and
//!   attenuation trade per Gaussian); the prior picks the balanced split, which is where the
//!   restored frames go wrong without it (red left dark);
//! - the open-water prior: coverage costs in proportion to how hazy its surface is,
//!   `L_ow = mean_p alpha_p h_p` with `h_p = 1 - mean_c e^{-beta_B z_p}`. A ray through open water
//!   and one that meets a surface far away record the same `B_inf`, so nothing in the rendering
//!   loss removes Gaussians painted into open water; they leave no trace in `I` but restoring
//!   behind them divides by a vanishing transmission. The prior lets such pixels empty (open
//!   water, masked) while near surfaces, which the recording pins, barely pay. Differentiated
//!   in full (coverage, depth and `beta_B`): held as a constant weight instead, it thinned
//!   the whole scene (boulder_201: depth AbsRel 0.22 -> 0.32, restored J 16.8 -> 15.6 dB).

use nemosplat_splat::Real;
use rayon::prelude::*;

/// SSIM's constants for data range 1.
const C1: f64 = 0.01 * 0.01;
const C2: f64 = 0.03 * 0.03;

/// The 11-tap Gaussian window (sigma 1.5), normalised to sum 1.
fn window<T: Real>() -> [T; 11] {
    let mut w = [0f64; 11];
    for (i, v) in w.iter_mut().enumerate() {
        let d = i as f64 - 5.0;
        *v = (-d * d / (2.0 * 1.5 * 1.5)).exp();
    }
    let s: f64 = w.iter().sum();
    w.map(|v| T::c(v / s))
}

/// Separable 'same' blur of a `[H, W]` plane with zero padding. The window is symmetric, so
/// this linear map is its own adjoint (what the SSIM backward relies on).
pub fn blur<T: Real>(x: &[T], w: usize, h: usize) -> Vec<T> {
    let k = window::<T>();
    let mut tmp = vec![T::zero(); w * h];
    tmp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let src = &x[y * w..(y + 1) * w];
        // Columns whose 11 taps are all inside the row: tap by tap over the whole run, so the
        // loop vectorises across columns; each output still adds its taps in order from zero,
        // as the per-pixel loop below does, so the bits are the same.
        let lo = 5.min(w);
        let hi = w.saturating_sub(5).max(lo);
        if lo < hi {
            for (t, &kv) in k.iter().enumerate() {
                let taps = &src[lo + t - 5..hi + t - 5];
                for (o, &v) in row[lo..hi].iter_mut().zip(taps) {
                    *o = *o + kv * v;
                }
            }
        }
        for xx in (0..lo).chain(hi..w) {
            let mut s = T::zero();
            for (t, &kv) in k.iter().enumerate() {
                let xi = xx as isize + t as isize - 5;
                if xi >= 0 && (xi as usize) < w {
                    s = s + kv * src[xi as usize];
                }
            }
            row[xx] = s;
        }
    });
    let mut out = vec![T::zero(); w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (t, &kv) in k.iter().enumerate() {
            let yi = y as isize + t as isize - 5;
            if yi < 0 || yi as usize >= h {
                continue;
            }
            let src = &tmp[yi as usize * w..(yi as usize + 1) * w];
            for (o, &v) in row.iter_mut().zip(src) {
                *o = *o + kv * v;
            }
        }
    });
    out
}

/// Mean SSIM of `x` against `y` (`[H, W, 3]`) and its gradient with respect to `x`.
pub fn ssim_with_grad<T: Real>(x: &[T], y: &[T], w: usize, h: usize) -> (T, Vec<T>) {
    let n = w * h;
    let per: Vec<(T, Vec<T>)> = (0..3usize)
        .into_par_iter()
        .map(|c| ssim_channel(x, y, c, w, h))
        .collect();
    let mut grad = vec![T::zero(); 3 * n];
    let mut total = T::zero();
    for (c, (s, g)) in per.into_iter().enumerate() {
        total = total + s;
        for p in 0..n {
            grad[3 * p + c] = g[p];
        }
    }
    (total / T::c((3 * n) as f64), grad)
}

/// Channel `c`'s SSIM sum over the map and the gradient of the mean over all `3 H W` entries.
fn ssim_channel<T: Real>(x: &[T], y: &[T], c: usize, w: usize, h: usize) -> (T, Vec<T>) {
    let n = w * h;
    let (c1, c2) = (T::c(C1), T::c(C2));
    let two = T::c(2.0);
    let u = T::one() / T::c((3 * n) as f64);
    let xc: Vec<T> = (0..n).map(|p| x[3 * p + c]).collect();
    let yc: Vec<T> = (0..n).map(|p| y[3 * p + c]).collect();
    let sq = |a: &[T], b: &[T]| -> Vec<T> { a.iter().zip(b).map(|(&u, &v)| u * v).collect() };
    let mx = blur(&xc, w, h);
    let my = blur(&yc, w, h);
    let exx = blur(&sq(&xc, &xc), w, h);
    let eyy = blur(&sq(&yc, &yc), w, h);
    let exy = blur(&sq(&xc, &yc), w, h);
    let mut total = T::zero();
    let mut m1 = vec![T::zero(); n];
    let mut m2 = vec![T::zero(); n];
    let mut m3 = vec![T::zero(); n];
    for p in 0..n {
        let (ux, uy) = (mx[p], my[p]);
        let a1 = two * ux * uy + c1;
        let a2 = two * (exy[p] - ux * uy) + c2;
        let b1 = ux * ux + uy * uy + c1;
        let b2 = (exx[p] - ux * ux) + (eyy[p] - uy * uy) + c2;
        let s = a1 * a2 / (b1 * b2);
        total = total + s;
        // d S / d mu_x, d S / d E[x^2], d S / d E[xy] (mu_y and E[y^2] fixed), times 1 / (3 n).
        m1[p] = u * s * (two * uy / a1 - two * uy / a2 - two * ux / b1 + two * ux / b2);
        m2[p] = u * (-s / b2);
        m3[p] = u * (s * two / a2);
    }
    // mu_x = G x, E[x^2] = G x^2, E[xy] = G (x y), with G self-adjoint.
    let (g1, g2, g3) = (blur(&m1, w, h), blur(&m2, w, h), blur(&m3, w, h));
    let grad = (0..n)
        .map(|p| g1[p] + two * xc[p] * g2[p] + yc[p] * g3[p])
        .collect();
    (total, grad)
}

/// One frame's medium as the objective sees it: per pixel `beta_D`, `beta_B` (`[H, W, 3]`) and
/// the frame's `B_inf`.
#[derive(Clone, Debug)]
pub struct MediumView<'a, T> {
    pub beta_d: &'a [T],
    pub beta_b: &'a [T],
    pub b_inf: [T; 3],
}

/// The rasterizer's outputs the objective reads, `[H, W, 3]` and `[H, W]`.
#[derive(Clone, Debug)]
pub struct Rendered<'a, T> {
    pub width: usize,
    pub height: usize,
    pub rgb: &'a [T],
    pub alpha: &'a [T],
    pub depth_expected: &'a [T],
}

/// `I = rgb e^{-beta_D z} + B_inf (1 - alpha e^{-beta_B z})`, `[H, W, 3]`.
pub fn compose<T: Real>(r: &Rendered<'_, T>, m: &MediumView<'_, T>) -> Vec<T> {
    let n = r.width * r.height;
    let mut out = vec![T::zero(); 3 * n];
    for p in 0..n {
        let z = r.depth_expected[p].max(T::zero());
        for c in 0..3 {
            let k = 3 * p + c;
            let ed = (-m.beta_d[k] * z).exp();
            let eb = (-m.beta_b[k] * z).exp();
            out[k] = r.rgb[k] * ed + m.b_inf[c] * (T::one() - r.alpha[p] * eb);
        }
    }
    out
}

/// Weights and options of the per-frame objective.
#[derive(Clone, Copy, Debug)]
pub struct ObjectiveWeights {
    /// D-SSIM's share of the rendering loss (3DGS: 0.2).
    pub dssim: f64,
    /// Weight of the scale-invariant log-depth prior.
    pub depth: f64,
    /// Weight of the gray-world prior on the water-free render.
    pub gray_world: f64,
    /// Weight of the open-water prior.
    pub open_water: f64,
}

/// The per-frame loss and its gradients with respect to the rasterizer's outputs and the medium.
#[derive(Clone, Debug)]
pub struct FrameLoss<T> {
    pub loss: f64,
    pub l1: f64,
    pub ssim: f64,
    pub depth: f64,
    /// `L_gw` (unweighted).
    pub gray_world: f64,
    /// `L_ow` (unweighted).
    pub open_water: f64,
    /// `[H, W, 3]`
    pub d_rgb: Vec<T>,
    /// `[H, W]`
    pub d_alpha: Vec<T>,
    /// `[H, W]`
    pub d_depth_expected: Vec<T>,
    /// `[H, W, 3]`
    pub d_beta_d: Vec<T>,
    /// `[H, W, 3]`
    pub d_beta_b: Vec<T>,
    pub d_b_inf: [T; 3],
}

impl<T: Real> FrameLoss<T> {
    /// The rendering loss `(1 - lambda) L1 + lambda (1 - SSIM)` of `n` pixels with every
    /// gradient zero and no prior yet.
    fn rendering(n: usize, l1: f64, ssim: f64, dssim: f64) -> Self {
        FrameLoss {
            loss: (1.0 - dssim) * l1 + dssim * (1.0 - ssim),
            l1,
            ssim,
            depth: 0.0,
            gray_world: 0.0,
            open_water: 0.0,
            d_rgb: vec![T::zero(); 3 * n],
            d_alpha: vec![T::zero(); n],
            d_depth_expected: vec![T::zero(); n],
            d_beta_d: vec![T::zero(); 3 * n],
            d_beta_b: vec![T::zero(); 3 * n],
            d_b_inf: [T::zero(); 3],
        }
    }
}

/// `scale * sign(d)` (0 at 0): the L1 term's derivative at residual `d`.
#[inline(always)]
fn l1_grad<T: Real>(d: T, scale: T) -> T {
    let s = if d > T::zero() {
        T::one()
    } else if d < T::zero() {
        -T::one()
    } else {
        T::zero()
    };
    scale * s
}

/// Pixels the depth prior reads: surface (alpha >= 0.5) with a positive depth on both sides.
fn depth_pixels<T: Real>(r: &Rendered<'_, T>, prior: &[T]) -> Vec<usize> {
    (0..r.width * r.height)
        .filter(|&p| {
            r.alpha[p] >= T::c(0.5) && r.depth_expected[p] > T::c(1e-6) && prior[p] > T::c(1e-6)
        })
        .collect()
}

/// The loss of frame `r` against `target: [H, W, 3]` through medium `m`, with the depth prior
/// `prior: [H, W]` (<= 0 where the network saw no surface), and its vector-Jacobian product.
///
/// The bits of [`frame_loss_reference`]: the per-pixel work runs on every core, each
/// transmittance `e^{-beta z}` is computed once and reused by the composition, its gradient
/// and the open-water prior (the reference evaluates each up to three times), and every sum
/// over the pixels (L1, `d B_inf`, the priors' totals) is still added in pixel order, on one
/// core, from the same terms.
pub fn frame_loss<T: Real>(
    r: &Rendered<'_, T>,
    m: &MediumView<'_, T>,
    target: &[T],
    prior: &[T],
    wts: &ObjectiveWeights,
) -> FrameLoss<T> {
    let n = r.width * r.height;
    let (pred, ed, eb) = compose_with_transmittance(r, m);
    let lam = T::c(wts.dssim);
    let inv = T::one() / T::c((3 * n) as f64);
    let mut g: Vec<T> = pred
        .par_iter()
        .zip(target.par_iter())
        .with_min_len(PAR_MIN)
        .map(|(&a, &b)| l1_grad(a - b, (T::one() - lam) * inv))
        .collect();
    let mut l1 = 0.0;
    for (&a, &b) in pred.iter().zip(target) {
        l1 += (a - b).abs().f64();
    }
    l1 /= (3 * n) as f64;
    let mut ssim = 1.0;
    if wts.dssim > 0.0 {
        let (s, gs) = ssim_with_grad(&pred, target, r.width, r.height);
        ssim = s.f64();
        g.par_iter_mut()
            .zip(gs.par_iter())
            .with_min_len(PAR_MIN)
            .for_each(|(gi, &v)| *gi = *gi - lam * v);
    }
    let mut out = FrameLoss::rendering(n, l1, ssim, wts.dssim);
    // Per pixel, the reference's loop body; its `d B_inf` terms kept to be summed in order.
    let mut binf_terms = vec![T::zero(); 3 * n];
    out.d_rgb
        .par_chunks_mut(3)
        .zip(out.d_alpha.par_iter_mut())
        .zip(out.d_depth_expected.par_iter_mut())
        .zip(out.d_beta_d.par_chunks_mut(3))
        .zip(out.d_beta_b.par_chunks_mut(3))
        .zip(binf_terms.par_chunks_mut(3))
        .enumerate()
        .with_min_len(PAR_MIN / 3)
        .for_each(|(p, (((((d_rgb, d_alpha), d_depth), d_bd), d_bb), binf))| {
            let zr = r.depth_expected[p];
            let z = zr.max(T::zero());
            let a = r.alpha[p];
            let mut dz = T::zero();
            for c in 0..3 {
                let k = 3 * p + c;
                let (bd, bb, b) = (m.beta_d[k], m.beta_b[k], m.b_inf[c]);
                let (edk, ebk) = (ed[k], eb[k]);
                let gk = g[k];
                d_rgb[c] = gk * edk;
                *d_alpha = *d_alpha - gk * b * ebk;
                dz = dz + gk * (-bd * r.rgb[k] * edk + b * a * bb * ebk);
                d_bd[c] = gk * (-z * r.rgb[k] * edk);
                d_bb[c] = gk * (b * a * z * ebk);
                binf[c] = gk * (T::one() - a * ebk);
            }
            if zr > T::zero() {
                *d_depth = dz;
            }
        });
    for t in binf_terms.chunks_exact(3) {
        for c in 0..3 {
            out.d_b_inf[c] = out.d_b_inf[c] + t[c];
        }
    }
    if wts.gray_world > 0.0 {
        add_gray_world(r, T::c(wts.gray_world), &mut out);
        out.loss += wts.gray_world * out.gray_world;
    }
    if wts.open_water > 0.0 {
        add_open_water_with(r, m, &eb, T::c(wts.open_water), &mut out);
        out.loss += wts.open_water * out.open_water;
    }
    if wts.depth > 0.0 {
        add_depth_prior(r, prior, wts.depth, &mut out);
    }
    out
}

/// Pixels a parallel pass hands each task at least.
const PAR_MIN: usize = 4096;

/// [`compose`] on every core, with the transmittances `e^{-beta_D z}` and `e^{-beta_B z}`
/// (`[H, W, 3]` each) it used.
fn compose_with_transmittance<T: Real>(
    r: &Rendered<'_, T>,
    m: &MediumView<'_, T>,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let n = r.width * r.height;
    let mut out = vec![T::zero(); 3 * n];
    let mut ed = vec![T::zero(); 3 * n];
    let mut eb = vec![T::zero(); 3 * n];
    out.par_chunks_mut(3)
        .zip(ed.par_chunks_mut(3))
        .zip(eb.par_chunks_mut(3))
        .enumerate()
        .with_min_len(PAR_MIN / 3)
        .for_each(|(p, ((o, e_d), e_b))| {
            let z = r.depth_expected[p].max(T::zero());
            for c in 0..3 {
                let k = 3 * p + c;
                e_d[c] = (-m.beta_d[k] * z).exp();
                e_b[c] = (-m.beta_b[k] * z).exp();
                o[c] = r.rgb[k] * e_d[c] + m.b_inf[c] * (T::one() - r.alpha[p] * e_b[c]);
            }
        });
    (out, ed, eb)
}

/// The scale-invariant log-depth prior into `out.depth` and `out.loss` (times `weight`), its
/// gradient added to `d_depth_expected`.
fn add_depth_prior<T: Real>(r: &Rendered<'_, T>, prior: &[T], weight: f64, out: &mut FrameLoss<T>) {
    let px = depth_pixels(r, prior);
    if px.len() <= 1 {
        return;
    }
    let d: Vec<T> = px
        .iter()
        .map(|&p| r.depth_expected[p].ln() - prior[p].ln())
        .collect();
    let k = T::c(px.len() as f64);
    let mean = d.iter().copied().sum::<T>() / k;
    let var = d.iter().map(|&v| (v - mean) * (v - mean)).sum::<T>() / k;
    out.depth = var.f64();
    out.loss += weight * out.depth;
    let wd = T::c(weight);
    for (&p, &v) in px.iter().zip(&d) {
        out.d_depth_expected[p] =
            out.d_depth_expected[p] + wd * T::c(2.0) * (v - mean) / (k * r.depth_expected[p]);
    }
}

/// [`frame_loss`] one pixel after another (the reference it is tested against).
pub fn frame_loss_reference<T: Real>(
    r: &Rendered<'_, T>,
    m: &MediumView<'_, T>,
    target: &[T],
    prior: &[T],
    wts: &ObjectiveWeights,
) -> FrameLoss<T> {
    let n = r.width * r.height;
    let pred = compose(r, m);
    let lam = T::c(wts.dssim);
    // d L / d I for the L1 part.
    let inv = T::one() / T::c((3 * n) as f64);
    let mut l1 = 0.0;
    let mut g: Vec<T> = pred
        .iter()
        .zip(target)
        .map(|(&a, &b)| {
            let d = a - b;
            l1 += d.abs().f64();
            l1_grad(d, (T::one() - lam) * inv)
        })
        .collect();
    l1 /= (3 * n) as f64;
    let mut ssim = 1.0;
    if wts.dssim > 0.0 {
        let (s, gs) = ssim_with_grad(&pred, target, r.width, r.height);
        ssim = s.f64();
        for (gi, &v) in g.iter_mut().zip(&gs) {
            *gi = *gi - lam * v;
        }
    }
    let mut out = FrameLoss::rendering(n, l1, ssim, wts.dssim);
    for p in 0..n {
        let zr = r.depth_expected[p];
        let z = zr.max(T::zero());
        let a = r.alpha[p];
        let mut dz = T::zero();
        for c in 0..3 {
            let k = 3 * p + c;
            let (bd, bb, b) = (m.beta_d[k], m.beta_b[k], m.b_inf[c]);
            let ed = (-bd * z).exp();
            let eb = (-bb * z).exp();
            let gk = g[k];
            out.d_rgb[k] = gk * ed;
            out.d_alpha[p] = out.d_alpha[p] - gk * b * eb;
            dz = dz + gk * (-bd * r.rgb[k] * ed + b * a * bb * eb);
            out.d_beta_d[k] = gk * (-z * r.rgb[k] * ed);
            out.d_beta_b[k] = gk * (b * a * z * eb);
            out.d_b_inf[c] = out.d_b_inf[c] + gk * (T::one() - a * eb);
        }
        if zr > T::zero() {
            out.d_depth_expected[p] = dz;
        }
    }
    if wts.gray_world > 0.0 {
        add_gray_world(r, T::c(wts.gray_world), &mut out);
        out.loss += wts.gray_world * out.gray_world;
    }
    if wts.open_water > 0.0 {
        add_open_water(r, m, T::c(wts.open_water), &mut out);
        out.loss += wts.open_water * out.open_water;
    }
    if wts.depth > 0.0 {
        add_depth_prior(r, prior, wts.depth, &mut out);
    }
    out
}

/// `L_gw` of the render into `out.gray_world`, and its gradient, times `w`, added to `d_rgb`
/// and `d_alpha`. `g_c = S_c / A` with `S_c = sum_p rgb_pc`, `A = sum_p alpha_p`; the mean's own
/// derivative cancels (`sum_c (g_c - mean) = 0`), so `dL/dg_c = 2 (g_c - mean)`.
fn add_gray_world<T: Real>(r: &Rendered<'_, T>, w: T, out: &mut FrameLoss<T>) {
    let n = r.width * r.height;
    let area = r.alpha.iter().copied().sum::<T>();
    if area <= T::c(1e-6) {
        return;
    }
    let mut g = [T::zero(); 3];
    for p in 0..n {
        for (c, gc) in g.iter_mut().enumerate() {
            *gc = *gc + r.rgb[3 * p + c];
        }
    }
    let g = g.map(|s| s / area);
    let mean = (g[0] + g[1] + g[2]) / T::c(3.0);
    let dg = g.map(|v| T::c(2.0) * (v - mean));
    out.gray_world = g.iter().map(|&v| ((v - mean) * (v - mean)).f64()).sum();
    let d_area = -(dg[0] * g[0] + dg[1] * g[1] + dg[2] * g[2]) / area;
    for p in 0..n {
        for c in 0..3 {
            out.d_rgb[3 * p + c] = out.d_rgb[3 * p + c] + w * dg[c] / area;
        }
        out.d_alpha[p] = out.d_alpha[p] + w * d_area;
    }
}

/// [`add_open_water`] from the transmittances `eb = e^{-beta_B z}` ([`compose_with_transmittance`]),
/// its per-pixel work on every core and its total summed in pixel order.
fn add_open_water_with<T: Real>(
    r: &Rendered<'_, T>,
    m: &MediumView<'_, T>,
    eb: &[T],
    w: T,
    out: &mut FrameLoss<T>,
) {
    let n = r.width * r.height;
    let inv = T::one() / T::c(n as f64);
    let third = T::one() / T::c(3.0);
    let mut terms = vec![T::zero(); n];
    out.d_alpha
        .par_iter_mut()
        .zip(out.d_depth_expected.par_iter_mut())
        .zip(out.d_beta_b.par_chunks_mut(3))
        .zip(terms.par_iter_mut())
        .enumerate()
        .with_min_len(PAR_MIN)
        .for_each(|(p, (((d_alpha, d_depth), d_bb), term))| {
            let zr = r.depth_expected[p];
            let z = zr.max(T::zero());
            let a = r.alpha[p];
            let e = [eb[3 * p], eb[3 * p + 1], eb[3 * p + 2]];
            let h = T::one() - third * (e[0] + e[1] + e[2]);
            *term = a * h * inv;
            *d_alpha = *d_alpha + w * h * inv;
            let mut dz = T::zero();
            for c in 0..3 {
                let k = 3 * p + c;
                dz = dz + third * m.beta_b[k] * e[c];
                d_bb[c] = d_bb[c] + w * a * third * z * e[c] * inv;
            }
            if zr > T::zero() {
                *d_depth = *d_depth + w * a * dz * inv;
            }
        });
    let mut total = 0.0;
    for t in &terms {
        total += t.f64();
    }
    out.open_water = total;
}

/// `L_ow = mean_p alpha_p h_p` into `out.open_water`, and its gradient times `w` added to
/// `d_alpha`, `d_depth_expected` (where the depth is positive, as the composition reads it) and
/// `d_beta_b`.
fn add_open_water<T: Real>(
    r: &Rendered<'_, T>,
    m: &MediumView<'_, T>,
    w: T,
    out: &mut FrameLoss<T>,
) {
    let n = r.width * r.height;
    let inv = T::one() / T::c(n as f64);
    let third = T::one() / T::c(3.0);
    let mut total = 0.0;
    for p in 0..n {
        let zr = r.depth_expected[p];
        let z = zr.max(T::zero());
        let a = r.alpha[p];
        let eb = [0, 1, 2].map(|c| (-m.beta_b[3 * p + c] * z).exp());
        let h = T::one() - third * (eb[0] + eb[1] + eb[2]);
        total += (a * h * inv).f64();
        out.d_alpha[p] = out.d_alpha[p] + w * h * inv;
        let mut dz = T::zero();
        for c in 0..3 {
            let k = 3 * p + c;
            dz = dz + third * m.beta_b[k] * eb[c];
            out.d_beta_b[k] = out.d_beta_b[k] + w * a * third * z * eb[c] * inv;
        }
        if zr > T::zero() {
            out.d_depth_expected[p] = out.d_depth_expected[p] + w * a * dz * inv;
        }
    }
    out.open_water = total;
}
