//! The scalar type the rasterizer is generic over: `f32` for speed, `f64` for finite-difference
//! gradient checks (DEVELOPERS.md, "gradients twice").

use num_traits::Float;
use std::fmt::{Debug, Display};

/// A floating-point scalar usable by every kernel in this crate.
pub trait Real: Float + Send + Sync + Debug + Display + Default + 'static + std::iter::Sum {
    /// Converts an `f64` constant (rounding to nearest for `f32`).
    fn c(x: f64) -> Self;
    /// Widens to `f64` (exact for both implementors).
    fn f64(self) -> f64;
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
