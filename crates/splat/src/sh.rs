//! Real spherical harmonics of degree 0 to 4 with the constants, signs and order of Sloan's
//! `_eval_sh_bases_fast` as gsplat 1.5.3 uses them (`shared/fixtures/raster/README.md`, convention 8).
//!
//! The bases are written once, generic over [`Arith`], and evaluated with plain scalars for the
//! forward pass and with forward-mode dual numbers ([`Dual3`]) for the gradient with respect to the
//! view direction, so the derivative can never drift from the function.

use crate::scalar::Real;
use std::ops::{Add, Mul, Sub};

/// The degree-0 basis constant `1 / (2 sqrt(pi))`: a DC coefficient `f` gives colour
/// `0.5 + SH_C0 * f` (gsplat and INRIA add 0.5).
pub const SH_C0: f64 = 0.2820947917738781;

/// Minimal arithmetic needed to evaluate the SH polynomials.
pub trait Arith: Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> {
    /// A constant.
    fn k(c: f64) -> Self;
}

/// A value with its gradient with respect to three inputs (forward-mode AD).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Dual3<T> {
    pub v: T,
    pub d: [T; 3],
}

impl<T: Arith> Add for Dual3<T> {
    type Output = Self;
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        Dual3 {
            v: self.v + o.v,
            d: [self.d[0] + o.d[0], self.d[1] + o.d[1], self.d[2] + o.d[2]],
        }
    }
}
impl<T: Arith> Sub for Dual3<T> {
    type Output = Self;
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        Dual3 {
            v: self.v - o.v,
            d: [self.d[0] - o.d[0], self.d[1] - o.d[1], self.d[2] - o.d[2]],
        }
    }
}
impl<T: Arith> Mul for Dual3<T> {
    type Output = Self;
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        Dual3 {
            v: self.v * o.v,
            d: [
                self.d[0] * o.v + self.v * o.d[0],
                self.d[1] * o.v + self.v * o.d[1],
                self.d[2] * o.v + self.v * o.d[2],
            ],
        }
    }
}
impl<T: Arith> Arith for Dual3<T> {
    #[inline(always)]
    fn k(c: f64) -> Self {
        Dual3 {
            v: T::k(c),
            d: [T::k(0.0); 3],
        }
    }
}

/// Plain values (every [`Real`] is an [`Arith`]; `k` is [`Real::c`]).
impl Arith for f64 {
    #[inline(always)]
    fn k(c: f64) -> Self {
        c
    }
}

impl Arith for f32 {
    #[inline(always)]
    fn k(c: f64) -> Self {
        c as f32
    }
}

/// Evaluates the first `(degree+1)^2` bases at the unit direction (x, y, z) into `out`.
#[inline(always)]
pub fn eval_bases<S: Arith>(degree: usize, x: S, y: S, z: S, out: &mut [S; 25]) {
    out[0] = S::k(0.2820947917738781);
    if degree == 0 {
        return;
    }
    let c1 = S::k(0.48860251190292);
    out[1] = S::k(-0.48860251190292) * y;
    out[2] = c1 * z;
    out[3] = S::k(-0.48860251190292) * x;
    if degree == 1 {
        return;
    }
    let z2 = z * z;
    let fc1 = x * x - y * y;
    let fs1 = S::k(2.0) * x * y;
    out[4] = S::k(0.5462742152960395) * fs1;
    out[5] = S::k(-1.092548430592079) * y * z;
    out[6] = S::k(0.9461746957575601) * z2 - S::k(0.3153915652525201);
    out[7] = S::k(-1.092548430592079) * x * z;
    out[8] = S::k(0.5462742152960395) * fc1;
    if degree == 2 {
        return;
    }
    let fc2 = x * fc1 - y * fs1;
    let fs2 = x * fs1 + y * fc1;
    let tmp_b = S::k(-2.285228997322329) * z2 + S::k(0.4570457994644658);
    out[9] = S::k(-0.5900435899266435) * fs2;
    out[10] = S::k(1.445305721320277) * z * fs1;
    out[11] = tmp_b * y;
    out[12] = z * (S::k(1.865881662950577) * z2 - S::k(1.119528997770346));
    out[13] = tmp_b * x;
    out[14] = S::k(1.445305721320277) * z * fc1;
    out[15] = S::k(-0.5900435899266435) * fc2;
    if degree == 3 {
        return;
    }
    let fc3 = x * fc2 - y * fs2;
    let fs3 = x * fs2 + y * fc2;
    let tmp_c = S::k(3.31161143515146) * z2 - S::k(0.47308734787878);
    let tmp_d = z * (S::k(-4.683325804901025) * z2 + S::k(2.007139630671868));
    out[16] = S::k(0.6258357354491763) * fs3;
    out[17] = S::k(-1.770130769779931) * z * fs2;
    out[18] = tmp_c * fs1;
    out[19] = tmp_d * y;
    out[20] =
        S::k(1.984313483298443) * z2 * (S::k(1.865881662950577) * z2 - S::k(1.119528997770346))
            - S::k(1.006230589874905) * (S::k(0.9461746957575601) * z2 - S::k(0.3153915652525201));
    out[21] = tmp_d * x;
    out[22] = tmp_c * fc1;
    out[23] = S::k(-1.770130769779931) * z * fc2;
    out[24] = S::k(0.6258357354491763) * fc3;
}

/// Normalises `v` as `torch.nn.functional.normalize` does (divides by `max(|v|, 1e-12)`).
#[inline(always)]
pub fn normalize3<T: Real>(v: [T; 3]) -> ([T; 3], T) {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let d = n.max(T::c(1e-12));
    ([v[0] / d, v[1] / d, v[2] / d], d)
}

/// Colour of one Gaussian: `max(sum_k B_k(dir) sh[k] + 0.5, 0)` with `dir = normalise(mean - campos)`.
/// `sh`: `[K, 3]`. Returns the clamped colour and the raw (pre-clamp) value.
#[inline]
pub fn sh_to_color<T: Real>(degree: usize, sh: &[T], dir_unnorm: [T; 3]) -> ([T; 3], [T; 3]) {
    let k = (degree + 1) * (degree + 1);
    let mut b = [T::zero(); 25];
    if degree == 0 {
        b[0] = T::c(0.2820947917738781);
    } else {
        let (d, _) = normalize3(dir_unnorm);
        let mut bb = [T::zero(); 25];
        eval_bases(degree, d[0], d[1], d[2], &mut bb);
        b = bb;
    }
    let mut raw = [T::zero(); 3];
    for (i, bi) in b.iter().enumerate().take(k) {
        for c in 0..3 {
            raw[c] = raw[c] + *bi * sh[i * 3 + c];
        }
    }
    let mut col = [T::zero(); 3];
    for c in 0..3 {
        raw[c] = raw[c] + T::c(0.5);
        col[c] = raw[c].max(T::zero());
    }
    (col, raw)
}

/// Backward of [`sh_to_color`]: given the colour gradient, accumulates `d loss / d sh` into
/// `grad_sh` (`[K, 3]`) and returns `d loss / d dir_unnorm`. The pre-clamp colour (for the
/// clamp's mask) is recomputed from the same bases, bit-identical to the forward.
#[inline]
pub fn sh_to_color_backward<T: Real>(
    degree: usize,
    sh: &[T],
    dir_unnorm: [T; 3],
    grad_color: [T; 3],
    grad_sh: &mut [T],
) -> [T; 3] {
    let k = (degree + 1) * (degree + 1);
    if degree == 0 {
        let b0 = T::c(0.2820947917738781);
        for c in 0..3 {
            // torch.clamp_min passes the gradient where raw >= 0.
            if b0 * sh[c] + T::c(0.5) >= T::zero() {
                grad_sh[c] = grad_sh[c] + b0 * grad_color[c];
            }
        }
        return [T::zero(); 3];
    }
    let (d, norm) = normalize3(dir_unnorm);
    let mut b = [Dual3::<T>::default(); 25];
    let dx = Dual3 {
        v: d[0],
        d: [T::one(), T::zero(), T::zero()],
    };
    let dy = Dual3 {
        v: d[1],
        d: [T::zero(), T::one(), T::zero()],
    };
    let dz = Dual3 {
        v: d[2],
        d: [T::zero(), T::zero(), T::one()],
    };
    eval_bases(degree, dx, dy, dz, &mut b);
    let mut raw = [T::zero(); 3];
    for (i, bi) in b.iter().enumerate().take(k) {
        for c in 0..3 {
            raw[c] = raw[c] + bi.v * sh[i * 3 + c];
        }
    }
    let mut g = [T::zero(); 3];
    for c in 0..3 {
        // torch.clamp_min passes the gradient where raw >= 0.
        if raw[c] + T::c(0.5) >= T::zero() {
            g[c] = grad_color[c];
        }
    }
    let mut g_dir = [T::zero(); 3];
    for (i, bi) in b.iter().enumerate().take(k) {
        let mut w = T::zero();
        for c in 0..3 {
            grad_sh[i * 3 + c] = grad_sh[i * 3 + c] + bi.v * g[c];
            w = w + g[c] * sh[i * 3 + c];
        }
        for a in 0..3 {
            g_dir[a] = g_dir[a] + w * bi.d[a];
        }
    }
    normalize3_backward(d, norm, g_dir)
}

/// Backward of `v / max(|v|, eps)` (assumes |v| > eps, as for any camera-to-Gaussian direction).
#[inline(always)]
pub fn normalize3_backward<T: Real>(unit: [T; 3], norm: T, g_unit: [T; 3]) -> [T; 3] {
    let dot = unit[0] * g_unit[0] + unit[1] * g_unit[1] + unit[2] * g_unit[2];
    [
        (g_unit[0] - unit[0] * dot) / norm,
        (g_unit[1] - unit[1] * dot) / norm,
        (g_unit[2] - unit[2] * dot) / norm,
    ]
}
