//! The one quaternion module of the workspace: rotation matrices of quaternions and back,
//! normalisation and slerp. Every crate converts through here (the rasterizer, the network's
//! pose decoding and encoding, pose files, the synthetic generator, the refinement).
//!
//! Conventions: `wxyz` is scalar-first (gsplat, COLMAP, our PLY layout after reordering);
//! `xyzw` is scalar-last (VGGT's pose encoding, TUM files, AnySplat). Matrices are row-major
//! `[[r00, r01, r02], ...]` acting on column vectors.

use crate::scalar::{Mat3, Real};
use std::ops::{Add, Mul, Neg, Sub};

/// Rotation matrix of a unit quaternion `(w, x, y, z)`: gsplat's `_quat_to_rotmat`, the
/// formula the rasterizer's gradients are written for.
#[inline(always)]
pub fn rotmat_from_unit_wxyz<T: Real>(q: [T; 4]) -> Mat3<T> {
    // gsplat's `2 (x y - w z)` and friends are `s (x y - z w)` at s = 2, to the bit (products
    // commute exactly).
    rotmat_from_xyzw_with_s(xyzw_from_wxyz(q), T::c(2.0))
}

/// `q / |q|` and `|q|`, the norm floored at 1e-12 (gsplat's `F.normalize`).
#[inline(always)]
pub fn normalize<T: Real>(q: [T; 4]) -> ([T; 4], T) {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let d = n.max(T::c(1e-12));
    ([q[0] / d, q[1] / d, q[2] / d, q[3] / d], d)
}

/// Rotation of a quaternion `(x, y, z, w)` that need not be unit, with `s = 2 / |q|^2`
/// (VGGT's `quat_to_mat`, what StreamVGGT's pose decoding does). The zero quaternion gives
/// the identity.
pub fn rotmat_from_xyzw_unnormalised(q: [f64; 4]) -> Mat3<f64> {
    let n = q.iter().map(|v| v * v).sum::<f64>();
    rotmat_from_xyzw_with_s(q, if n > 0.0 { 2.0 / n } else { 0.0 })
}

/// The rotation formula of a quaternion `(x, y, z, w)` for a given `s` (`2 / |q|^2` up to each
/// reference's guard against zero: VGGT's above, AnySplat's `2 / (|q|^2 + 1e-8)` in f32).
#[inline(always)]
pub fn rotmat_from_xyzw_with_s<T: Real>(q: [T; 4], s: T) -> Mat3<T> {
    rotmat_formula(q, s, T::one())
}

/// [`rotmat_from_xyzw_with_s`]'s formula for any type with `+`, `-` and `*` (also the projection's
/// SIMD lanes, which must evaluate it in the same order to give the same bits).
#[inline(always)]
pub(crate) fn rotmat_formula<A>(q: [A; 4], s: A, one: A) -> [[A; 3]; 3]
where
    A: Copy + Add<Output = A> + Sub<Output = A> + Mul<Output = A>,
{
    let [x, y, z, w] = q;
    [
        [
            one - s * (y * y + z * z),
            s * (x * y - z * w),
            s * (x * z + y * w),
        ],
        [
            s * (x * y + z * w),
            one - s * (x * x + z * z),
            s * (y * z - x * w),
        ],
        [
            s * (x * z - y * w),
            s * (y * z + x * w),
            one - s * (x * x + y * y),
        ],
    ]
}

/// The backward of [`rotmat_formula`] (s = 2) at a unit quaternion `qn = (w, x, y, z)`:
/// `d loss / d qn` from `gr = d loss / d R`, for scalars and the SIMD lanes of the projection's
/// backward, which must evaluate it in the same order to give the same bits.
#[inline(always)]
pub(crate) fn rotmat_unit_wxyz_backward<A>(qn: [A; 4], gr: &[[A; 3]; 3], two: A) -> [A; 4]
where
    A: Copy + Add<Output = A> + Sub<Output = A> + Mul<Output = A> + Neg<Output = A>,
{
    let [w, qx, qy, qz] = qn;
    let g_w = two
        * (-qz * gr[0][1] + qy * gr[0][2] + qz * gr[1][0] - qx * gr[1][2] - qy * gr[2][0]
            + qx * gr[2][1]);
    let g_qx = two
        * (qy * gr[0][1] + qz * gr[0][2] + qy * gr[1][0] - two * qx * gr[1][1] - w * gr[1][2]
            + qz * gr[2][0]
            + w * gr[2][1]
            - two * qx * gr[2][2]);
    let g_qy = two
        * (-two * qy * gr[0][0] + qx * gr[0][1] + w * gr[0][2] + qx * gr[1][0] + qz * gr[1][2]
            - w * gr[2][0]
            + qz * gr[2][1]
            - two * qy * gr[2][2]);
    let g_qz = two
        * (-two * qz * gr[0][0] - w * gr[0][1] + qx * gr[0][2] + w * gr[1][0]
            - two * qz * gr[1][1]
            + qy * gr[1][2]
            + qx * gr[2][0]
            + qy * gr[2][1]);
    [g_w, g_qx, g_qy, g_qz]
}

/// Unit quaternion `(w, x, y, z)` with `w >= 0` of a rotation matrix: the trace when it is
/// positive, else the largest diagonal entry (Shepperd's method in the branch order and
/// arithmetic of euclideanspace.com and nalgebra's `from_rotation_matrix`, so pose files keep
/// their bytes), stable for every rotation including half turns.
pub fn wxyz_from_rotmat(r: &Mat3<f64>) -> [f64; 4] {
    let tr = r[0][0] + r[1][1] + r[2][2];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [
            0.25 * s,
            (r[2][1] - r[1][2]) / s,
            (r[0][2] - r[2][0]) / s,
            (r[1][0] - r[0][1]) / s,
        ]
    } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
        let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt() * 2.0;
        [
            (r[2][1] - r[1][2]) / s,
            0.25 * s,
            (r[0][1] + r[1][0]) / s,
            (r[0][2] + r[2][0]) / s,
        ]
    } else if r[1][1] > r[2][2] {
        let s = (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt() * 2.0;
        [
            (r[0][2] - r[2][0]) / s,
            (r[0][1] + r[1][0]) / s,
            0.25 * s,
            (r[1][2] + r[2][1]) / s,
        ]
    } else {
        let s = (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt() * 2.0;
        [
            (r[1][0] - r[0][1]) / s,
            (r[0][2] + r[2][0]) / s,
            (r[1][2] + r[2][1]) / s,
            0.25 * s,
        ]
    };
    if q[0] < 0.0 {
        q.map(|v| -v)
    } else {
        q
    }
}

/// `(w, x, y, z)` from `(x, y, z, w)`.
#[inline(always)]
pub fn wxyz_from_xyzw<T: Copy>(q: [T; 4]) -> [T; 4] {
    [q[3], q[0], q[1], q[2]]
}

/// `(x, y, z, w)` from `(w, x, y, z)`.
#[inline(always)]
pub fn xyzw_from_wxyz<T: Copy>(q: [T; 4]) -> [T; 4] {
    [q[1], q[2], q[3], q[0]]
}

/// Spherical linear interpolation between unit quaternions (either order of components, the
/// same in both), along the shorter arc; linear (then normalised by the caller's use) when the
/// two are within 1.8 degrees, where slerp's division loses precision.
pub fn slerp(a: [f64; 4], b: [f64; 4], t: f64) -> [f64; 4] {
    let mut b = b;
    let mut d: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
    if d < 0.0 {
        b = b.map(|v| -v);
        d = -d;
    }
    if d > 0.9995 {
        return [0, 1, 2, 3].map(|i| a[i] + t * (b[i] - a[i]));
    }
    let th = d.acos();
    let (sa, sb) = (((1.0 - t) * th).sin() / th.sin(), (t * th).sin() / th.sin());
    [0, 1, 2, 3].map(|i| sa * a[i] + sb * b[i])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Mat3<f64>, b: &Mat3<f64>, tol: f64) -> bool {
        (0..3).all(|i| (0..3).all(|j| (a[i][j] - b[i][j]).abs() <= tol))
    }

    /// Quaternions covering every Shepperd branch (w, x, y, z largest) and both signs.
    fn cases() -> Vec<[f64; 4]> {
        let raw = [
            [1.0, 0.0, 0.0, 0.0],
            [0.9, 0.1, -0.3, 0.2],
            [0.1, 0.95, 0.2, -0.1],
            [0.05, -0.2, 0.9, 0.3],
            [0.0, 0.1, -0.2, -0.97],
            [0.0, 1.0, 0.0, 0.0],
            [-0.6, 0.3, 0.5, -0.5],
        ];
        raw.iter().map(|q| normalize(*q).0).collect()
    }

    #[test]
    fn matrix_and_back_is_the_identity_up_to_sign() {
        for q in cases() {
            let r = rotmat_from_unit_wxyz(q);
            let back = wxyz_from_rotmat(&r);
            // q and -q are one rotation: compare up to the sign (w = 0 leaves it open).
            let dot: f64 = (0..4).map(|i| back[i] * q[i]).sum();
            let sign = dot.signum();
            for i in 0..4 {
                assert!(
                    (back[i] - sign * q[i]).abs() < 1e-12,
                    "{q:?} -> {back:?} (component {i})"
                );
            }
            assert!(back[0] >= 0.0, "w must be non-negative: {back:?}");
        }
    }

    #[test]
    fn the_two_matrix_formulas_agree_and_the_unnormalised_one_is_scale_invariant() {
        for q in cases() {
            let a = rotmat_from_unit_wxyz(q);
            let b = rotmat_from_xyzw_unnormalised(xyzw_from_wxyz(q).map(|v| 3.7 * v));
            assert!(close(&a, &b, 1e-12), "{q:?}: {a:?} vs {b:?}");
        }
        let id = rotmat_from_xyzw_unnormalised([0.0; 4]);
        assert!(
            close(
                &id,
                &[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                0.0
            ),
            "zero quaternion must give the identity: {id:?}"
        );
    }

    #[test]
    fn rotations_are_orthonormal_and_proper() {
        for q in cases() {
            let r = rotmat_from_unit_wxyz(q);
            let rt = crate::scalar::transpose3(&r);
            let p = crate::scalar::matmul3(&r, &rt);
            assert!(
                close(
                    &p,
                    &[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                    1e-12
                ),
                "R R^T != I for {q:?}"
            );
            let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
                - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
                + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
            assert!((det - 1.0).abs() < 1e-12, "det {det} for {q:?}");
        }
    }

    #[test]
    fn slerp_hits_its_ends_and_halves_the_angle() {
        let a = [1.0, 0.0, 0.0, 0.0];
        let h = 0.7f64;
        let b = [h.cos(), 0.0, h.sin(), 0.0];
        let m = slerp(a, b, 0.5);
        let want = [(h / 2.0).cos(), 0.0, (h / 2.0).sin(), 0.0];
        for i in 0..4 {
            assert!((m[i] - want[i]).abs() < 1e-12, "midpoint {m:?} vs {want:?}");
            assert!((slerp(a, b, 0.0)[i] - a[i]).abs() < 1e-12, "t = 0");
            assert!((slerp(a, b, 1.0)[i] - b[i]).abs() < 1e-12, "t = 1");
        }
        // The shorter arc: -b is the same rotation.
        let m2 = slerp(a, b.map(|v| -v), 0.5);
        for i in 0..4 {
            assert!((m2[i] - want[i]).abs() < 1e-12, "shorter arc {m2:?}");
        }
    }
}
