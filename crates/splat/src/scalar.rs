//! The scalar type the rasterizer is generic over: `f32` for speed, `f64` for finite-difference
//! gradient checks (gradients are checked twice: against the fixtures and against f64 finite differences).

use num_traits::Float;
use std::fmt::{Debug, Display};

/// A floating-point scalar usable by every kernel in this crate.
pub trait Real:
    Float + Send + Sync + Debug + Display + Default + 'static + std::iter::Sum + crate::sh::Arith
{
    /// Converts an `f64` constant (rounding to nearest for `f32`).
    fn c(x: f64) -> Self;
    /// Widens to `f64` (exact for both implementors).
    fn f64(self) -> f64;
    /// `exp` used by the compositing kernels. For `f32` an inlined polynomial (within 2 ulp of
    /// the correctly rounded value, see the tests) so the hot loops need no libm call, whose
    /// caller-saved register spills cost more than the arithmetic; for `f64` the standard `exp`.
    fn kexp(self) -> Self;
    /// [`Real::kexp`] of an argument the caller has already put in `[-87, 0]` (the same bits:
    /// the `f32` polynomial skips its own clamp, two operations off the kernels' longest chain).
    fn kexp_in_range(self) -> Self {
        self.kexp()
    }
    /// Natural logarithm used by the projection: for `f32` the inlined [`ln_f32`] (libm's `logf`
    /// is a call the projection's lane loops cannot vectorise); for `f64` the standard `ln`.
    fn kln(self) -> Self;
    /// Saturating conversion to `i32` (Rust's `as`), which vectorises, unlike `to_i32()`.
    fn to_i32_sat(self) -> i32;
    /// `floor` as an integer, for values already clamped to a small range.
    #[inline(always)]
    fn floor_i(self) -> i64 {
        let t = self.to_i64().unwrap_or(0);
        if Self::c(t as f64) > self {
            t - 1
        } else {
            t
        }
    }
    /// `ceil` as an integer, for values already clamped to a small range.
    #[inline(always)]
    fn ceil_i(self) -> i64 {
        let t = self.to_i64().unwrap_or(0);
        if Self::c(t as f64) < self {
            t + 1
        } else {
            t
        }
    }
}

/// exp for f32 without a libm call: x = n ln2 + r (Cody-Waite), e^r by a degree-7 Taylor
/// polynomial on |r| <= ln2/2 (truncation error < 1e-8 relative), then scaled by 2^n.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    // Branch-free so that loops over it vectorise; exp(-87) ~ 1.6e-38 is still a normal float.
    exp_f32_in_range(x.clamp(-87.0, 88.0))
}

/// [`exp_f32`] for `x` in `[-87, 88]` (outside it the scale's exponent bits wrap).
#[inline(always)]
pub fn exp_f32_in_range(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let v = x * LOG2E + MAGIC;
    let n = v - MAGIC;
    // v's low mantissa bits hold n (v = 1.5 * 2^23 + n exactly); read them instead of a
    // saturating float-to-int cast, which would stop the loop from vectorising.
    let ni = v.to_bits() as i32 - 0x4B40_0000;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    // Estrin's scheme: the same polynomial in 4 dependent steps instead of Horner's 14, so
    // the lane loops that call this are not bound by the latency of one long chain.
    let r2 = r * r;
    let r4 = r2 * r2;
    let lo = (1.0 + r) + r2 * (0.5 + r * (1.0 / 6.0));
    let hi = (1.0 / 24.0 + r * (1.0 / 120.0)) + r2 * (1.0 / 720.0 + r * (1.0 / 5040.0));
    let p = lo + r4 * hi;
    let scale = f32::from_bits(((ni + 127) as u32) << 23);
    p * scale
}

/// ln for f32 without a libm call: fdlibm's (musl's former) `logf`, branch-free for positive
/// normal `x`: x = 2^k m with m in [sqrt(2)/2, sqrt(2)), ln(m) = 2 atanh(f / (2 + f)) by its
/// odd polynomial, within 1 ulp of the correctly rounded value (see the tests). Zero, negative,
/// subnormal, infinite and NaN arguments give some value but not the logarithm: the callers only
/// take it of ratios they know to be at least 1.
#[inline(always)]
pub fn ln_f32(x: f32) -> f32 {
    const LN2_HI: f32 = 6.931_381e-1;
    const LN2_LO: f32 = 9.058_001e-6;
    const LG1: f32 = 0.666_666_6;
    const LG2: f32 = 0.400_009_72;
    const LG3: f32 = 0.284_987_87;
    const LG4: f32 = 0.242_790_79;
    // Move x's mantissa from [1, 2) to [sqrt(2)/2, sqrt(2)) and read k off the exponent bits.
    let ix = x.to_bits().wrapping_add(0x3f80_0000 - 0x3f35_04f3);
    let k = (ix >> 23) as i32 - 0x7f;
    let m = f32::from_bits((ix & 0x007f_ffff) + 0x3f35_04f3);
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let z = s * s;
    let w = z * z;
    let t1 = w * (LG2 + w * LG4);
    let t2 = z * (LG1 + w * LG3);
    let r = t2 + t1;
    let hfsq = 0.5 * f * f;
    let dk = k as f32;
    s * (hfsq + r) + dk * LN2_LO - hfsq + f + dk * LN2_HI
}

impl Real for f32 {
    #[inline(always)]
    fn c(x: f64) -> Self {
        x as f32
    }
    #[inline(always)]
    fn f64(self) -> f64 {
        self as f64
    }
    #[inline(always)]
    fn kexp(self) -> Self {
        exp_f32(self)
    }
    #[inline(always)]
    fn kexp_in_range(self) -> Self {
        exp_f32_in_range(self)
    }
    #[inline(always)]
    fn kln(self) -> Self {
        ln_f32(self)
    }
    #[inline(always)]
    fn to_i32_sat(self) -> i32 {
        self as i32
    }
}

impl Real for f64 {
    #[inline(always)]
    fn c(x: f64) -> Self {
        x
    }
    #[inline(always)]
    fn f64(self) -> f64 {
        self
    }
    #[inline(always)]
    fn kexp(self) -> Self {
        self.exp()
    }
    #[inline(always)]
    fn kln(self) -> Self {
        self.ln()
    }
    #[inline(always)]
    fn to_i32_sat(self) -> i32 {
        self as i32
    }
}

/// 3x3 row-major matrix.
pub type Mat3<T> = [[T; 3]; 3];
/// 4x4 row-major matrix.
pub type Mat4<T> = [[T; 4]; 4];

#[inline(always)]
pub(crate) fn matmul3<T: Real>(a: &Mat3<T>, b: &Mat3<T>) -> Mat3<T> {
    let mut out = [[T::zero(); 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    out
}

#[inline(always)]
pub(crate) fn transpose3<T: Real>(a: &Mat3<T>) -> Mat3<T> {
    let mut out = [[T::zero(); 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = a[j][i];
        }
    }
    out
}

#[inline(always)]
pub(crate) fn matvec3<T: Real>(a: &Mat3<T>, v: &[T; 3]) -> [T; 3] {
    [
        a[0][0] * v[0] + a[0][1] * v[1] + a[0][2] * v[2],
        a[1][0] * v[0] + a[1][1] * v[1] + a[1][2] * v[2],
        a[2][0] * v[0] + a[2][1] * v[1] + a[2][2] * v[2],
    ]
}

/// Inverse of a general 4x4 matrix by Gauss-Jordan elimination with partial pivoting.
/// Returns `None` when the matrix is singular.
pub fn invert4<T: Real>(m: &Mat4<T>) -> Option<Mat4<T>> {
    let mut a = *m;
    let mut inv = [[T::zero(); 4]; 4];
    for (i, row) in inv.iter_mut().enumerate() {
        row[i] = T::one();
    }
    for col in 0..4 {
        let mut piv = col;
        for r in col + 1..4 {
            if a[r][col].abs() > a[piv][col].abs() {
                piv = r;
            }
        }
        if a[piv][col] == T::zero() || !a[piv][col].is_finite() {
            return None;
        }
        a.swap(col, piv);
        inv.swap(col, piv);
        let d = a[col][col];
        for j in 0..4 {
            a[col][j] = a[col][j] / d;
            inv[col][j] = inv[col][j] / d;
        }
        for r in 0..4 {
            if r != col {
                let f = a[r][col];
                if f != T::zero() {
                    for j in 0..4 {
                        a[r][j] = a[r][j] - f * a[col][j];
                        inv[r][j] = inv[r][j] - f * inv[col][j];
                    }
                }
            }
        }
    }
    Some(inv)
}

/// Casts a 4x4 matrix between scalar types.
pub fn cast4<A: Real, B: Real>(m: &Mat4<A>) -> Mat4<B> {
    let mut out = [[B::zero(); 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            out[i][j] = B::c(m[i][j].f64());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_f32_is_within_two_ulp_of_the_correctly_rounded_value() {
        let mut worst = 0i64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let want = (x as f64).exp() as f32;
            let got = exp_f32(x);
            let ulps = (got.to_bits() as i64 - want.to_bits() as i64).abs();
            worst = worst.max(ulps);
            x += 0.000_37;
        }
        assert!(worst <= 2, "exp_f32 is {worst} ulp off");
        assert_eq!(exp_f32(0.0), 1.0, "exp(0)");
        assert!(exp_f32(-100.0) < 2e-38, "underflow clamps to exp(-87)");
    }

    #[test]
    fn ln_f32_is_within_one_ulp_of_the_correctly_rounded_value() {
        let mut worst = 0i64;
        // Every float in [1, 2) a stride apart, then ratios up to 2^40 (the projection takes
        // ln of opacity / (1/255), in [1, 255]), and the first binades below 1.
        let mut check = |x: f32| {
            let want = (x as f64).ln() as f32;
            let got = ln_f32(x);
            worst = worst.max((got.to_bits() as i64 - want.to_bits() as i64).abs());
        };
        for b in (1.0f32.to_bits()..2.0f32.to_bits()).step_by(97) {
            check(f32::from_bits(b));
        }
        let mut x = 1e-30f32;
        while x < 1e12 {
            check(x);
            x *= 1.000_37;
        }
        assert!(worst <= 1, "ln_f32 is {worst} ulp off");
        assert_eq!(ln_f32(1.0), 0.0, "ln(1)");
        assert_eq!(ln_f32(255.0), 255f32.ln(), "ln(255)");
    }

    #[test]
    fn floor_and_ceil_match_std() {
        for v in [-2.5f32, -2.0, -0.3, 0.0, 0.3, 1.0, 1.7, 640.2] {
            assert_eq!(v.floor_i(), v.floor() as i64, "floor {v}");
            assert_eq!(v.ceil_i(), v.ceil() as i64, "ceil {v}");
        }
    }
}
