//! The projection of [`super::forward_one`] for eight Gaussians at a time, as lane loops across
//! Gaussians (structure of arrays) that the SIMD copies of [`crate::simd::multiversion`]
//! vectorise. `forward_one` stays the reference: every step here is its IEEE operation in its
//! order (the same zero products of the Jacobian, the same left-to-right sums, `max` / `min` with
//! its NaN rule, the same inlined `kexp` / `kln`), so the two give the same bits at every SIMD
//! level (`project_lanes_give_the_bits_of_forward_one` checks every field of every cull reason).
//! The culling tests become lane masks: all eight lanes run every step, and a lane takes the
//! fields its scalar twin would have set before its early return.

use super::{CamCtx, CullReason, Projected, RasterizeMode, ALPHA_THRESHOLD};
use crate::gaussians::Gaussians;
use crate::quat;
use crate::scalar::Real;
use crate::sh::{eval_bases, Arith};
use std::ops::{Add, Div, Mul, Neg, Sub};

/// Gaussians per lane group.
pub(crate) const LANES: usize = 8;

/// One value per lane.
#[derive(Clone, Copy, Debug)]
pub(crate) struct V<T>(pub(crate) [T; LANES]);

/// One flag per lane.
type M = [bool; LANES];

// Every lane operation is a plain loop, no closure: a closure is a function of its own, which
// LLVM may keep out of line, and then it runs without the SIMD copy's instruction set.
macro_rules! lane_unary {
    ($($name:ident),*) => {$(
        #[inline(always)]
        fn $name(self) -> Self {
            let mut o = self.0;
            for l in 0..LANES {
                o[l] = self.0[l].$name();
            }
            V(o)
        }
    )*};
}

macro_rules! lane_binary {
    ($($name:ident),*) => {$(
        #[inline(always)]
        fn $name(self, b: Self) -> Self {
            let mut o = self.0;
            for l in 0..LANES {
                o[l] = self.0[l].$name(b.0[l]);
            }
            V(o)
        }
    )*};
}

macro_rules! lane_test {
    ($($name:ident $op:tt),*) => {$(
        #[inline(always)]
        fn $name(self, b: Self) -> M {
            let mut m = [false; LANES];
            for l in 0..LANES {
                m[l] = self.0[l] $op b.0[l];
            }
            m
        }
    )*};
}

impl<T: Real> V<T> {
    #[inline(always)]
    fn splat(x: T) -> Self {
        V([x; LANES])
    }
    lane_unary!(sqrt, kexp, kln, ceil);
    lane_binary!(max, min);
    lane_test!(lt <, gt >, le <=, ge >=);
    /// `m ? a : b` lane by lane.
    #[inline(always)]
    fn select(m: M, a: Self, b: Self) -> Self {
        let mut o = b.0;
        for l in 0..LANES {
            if m[l] {
                o[l] = a.0[l];
            }
        }
        V(o)
    }
}

macro_rules! lane_op {
    ($tr:ident, $f:ident, $op:tt) => {
        impl<T: Real> $tr for V<T> {
            type Output = Self;
            #[inline(always)]
            fn $f(self, b: Self) -> Self {
                let mut o = self.0;
                for l in 0..LANES {
                    o[l] = self.0[l] $op b.0[l];
                }
                V(o)
            }
        }
    };
}
lane_op!(Add, add, +);
lane_op!(Sub, sub, -);
lane_op!(Mul, mul, *);
lane_op!(Div, div, /);

impl<T: Real> Neg for V<T> {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        let mut o = self.0;
        for l in 0..LANES {
            o[l] = -self.0[l];
        }
        V(o)
    }
}

impl<T: Real> Arith for V<T> {
    #[inline(always)]
    fn k(c: f64) -> Self {
        V::splat(T::c(c))
    }
}

#[inline(always)]
fn or(a: M, b: M) -> M {
    let mut o = a;
    for l in 0..LANES {
        o[l] = a[l] | b[l];
    }
    o
}

#[inline(always)]
fn and(a: M, b: M) -> M {
    let mut o = a;
    for l in 0..LANES {
        o[l] = a[l] & b[l];
    }
    o
}

/// `m * v` for a camera matrix `m` (the same sums as `matvec3`).
#[inline(always)]
fn mat_vec<T: Real>(m: &[[T; 3]; 3], v: &[V<T>; 3]) -> [V<T>; 3] {
    let s = V::splat;
    let mut o = *v;
    for r in 0..3 {
        o[r] = s(m[r][0]) * v[0] + s(m[r][1]) * v[1] + s(m[r][2]) * v[2];
    }
    o
}

/// The lanes' 3x3 product `a b` (the same sums as `matmul3`).
#[inline(always)]
fn mat_mul<T: Real>(a: &[[V<T>; 3]; 3], b: &[[V<T>; 3]; 3]) -> [[V<T>; 3]; 3] {
    let mut o = *a;
    for i in 0..3 {
        for j in 0..3 {
            o[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    o
}

#[inline(always)]
fn transpose<T: Copy>(a: &[[T; 3]; 3]) -> [[T; 3]; 3] {
    let mut o = *a;
    for i in 0..3 {
        for j in 0..3 {
            o[i][j] = a[j][i];
        }
    }
    o
}

#[inline(always)]
fn dot3<T: Real>(a: &[V<T>; 3], b: &[V<T>; 3]) -> V<T> {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The `K` values a Gaussian of `v` (`[N, K]`) for the group's lanes, as `K` lane vectors.
/// The lanes' rows are copied into one block first (a single copy for a group of consecutive
/// Gaussians), so that the transposition reads a fixed-size array at constant offsets, which
/// LLVM turns into shuffles, instead of one bounds-checked load a lane.
#[inline(always)]
fn fields<T: Real, const K: usize>(v: &[T], idx: &[usize; LANES]) -> [V<T>; K] {
    let mut blk = [[T::zero(); K]; LANES];
    if idx[LANES - 1] == idx[0] + LANES - 1 {
        for (l, row) in v[K * idx[0]..K * (idx[0] + LANES)]
            .chunks_exact(K)
            .enumerate()
        {
            blk[l].copy_from_slice(row);
        }
    } else {
        for l in 0..LANES {
            blk[l].copy_from_slice(&v[K * idx[l]..K * (idx[l] + 1)]);
        }
    }
    let mut o = [V::splat(T::zero()); K];
    for (k, ok) in o.iter_mut().enumerate() {
        for l in 0..LANES {
            ok.0[l] = blk[l][k];
        }
    }
    o
}

/// Projects Gaussians `idx` (one a lane; a group's tail repeats its last index) for `cc`.
#[inline(always)]
pub(crate) fn project_group<T: Real>(
    g: &Gaussians<T>,
    idx: &[usize; LANES],
    cc: &CamCtx<T>,
) -> [Projected<T>; LANES] {
    let s = V::splat;
    let zero = s(T::zero());
    let mu: [V<T>; 3] = fields(&g.means, idx);
    let rv = mat_vec(&cc.rot, &mu);
    let mean_c = [
        rv[0] + s(cc.trans[0]),
        rv[1] + s(cc.trans[1]),
        rv[2] + s(cc.trans[2]),
    ];
    let z = mean_c[2];
    let near = z.lt(s(cc.near));
    let far = z.gt(s(cc.far));
    let mut out = [Projected::default(); LANES];
    for l in 0..LANES {
        out[l].depth = z.0[l];
    }
    if or(near, far).iter().all(|&c| c) {
        for l in 0..LANES {
            out[l].cull = if near[l] {
                CullReason::Near
            } else {
                CullReason::Far
            };
        }
        return out;
    }
    // quat::normalize, then quat::rotmat_from_unit_wxyz (xyzw order, s = 2).
    let q: [V<T>; 4] = fields(&g.quats_wxyz, idx);
    let qn_len = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let d = qn_len.max(s(T::c(1e-12)));
    let [w, x, y, zq] = [q[0] / d, q[1] / d, q[2] / d, q[3] / d];
    let (one, two) = (s(T::one()), s(T::c(2.0)));
    let rot = quat::rotmat_formula([x, y, zq, w], two, one);
    let log_scale: [V<T>; 3] = fields(&g.log_scales, idx);
    let scale = [
        log_scale[0].kexp(),
        log_scale[1].kexp(),
        log_scale[2].kexp(),
    ];
    let mut m = rot;
    for row in m.iter_mut() {
        for c in 0..3 {
            row[c] = row[c] * scale[c];
        }
    }
    let cov3 = mat_mul(&m, &transpose(&m));
    // forward_one's sigmoid (with kexp).
    let logit: [V<T>; 1] = fields(&g.opacity_logits, idx);
    let opacity = one / (one + (-logit[0]).kexp());
    let mut r_cam = [[zero; 3]; 3];
    for r in 0..3 {
        for c in 0..3 {
            r_cam[r][c] = s(cc.rot[r][c]);
        }
    }
    let cov_c = mat_mul(&mat_mul(&r_cam, &cov3), &transpose(&r_cam));
    let (xc, yc) = (mean_c[0], mean_c[1]);
    let rx = clamp(xc / z, -cc.lim_x_neg, cc.lim_x_pos);
    let ry = clamp(yc / z, -cc.lim_y_neg, cc.lim_y_pos);
    let tx = z * rx;
    let ty = z * ry;
    let z2 = z * z;
    let j = [
        [s(cc.fx) / z, zero, s(-cc.fx) * tx / z2],
        [zero, s(cc.fy) / z, s(-cc.fy) * ty / z2],
    ];
    // mat23_mul33.
    let mut js = [[zero; 3]; 2];
    for r in 0..2 {
        for c in 0..3 {
            js[r][c] = j[r][0] * cov_c[0][c] + j[r][1] * cov_c[1][c] + j[r][2] * cov_c[2][c];
        }
    }
    let a0 = dot3(&js[0], &j[0]);
    let b0 = dot3(&js[0], &j[1]);
    let c0 = dot3(&js[1], &j[1]);
    let det_orig = a0 * c0 - b0 * b0;
    let a = a0 + s(cc.eps2d);
    let c = c0 + s(cc.eps2d);
    let det = a * c - b0 * b0;
    let degenerate = det.le(zero);
    let conic = [c / det, -b0 / det, a / det];
    let compensation = (det_orig / det).max(zero).sqrt();
    let oeff = match cc.mode {
        RasterizeMode::Classic => opacity,
        RasterizeMode::Antialiased => opacity * compensation,
    };
    let thr = s(T::c(ALPHA_THRESHOLD));
    let faint = oeff.lt(thr);
    let extend = s(T::c(3.33)).min((two * (oeff / thr).kln()).sqrt());
    let rad_x = (extend * a.sqrt()).ceil();
    let rad_y = (extend * c.sqrt()).ceil();
    let clip = s(cc.radius_clip);
    let small = and(rad_x.le(clip), rad_y.le(clip));
    let mx = (s(cc.fx) * xc + s(cc.cx) * z) / z;
    let my = (s(cc.fy) * yc + s(cc.cy) * z) / z;
    let off = or(
        or((mx + rad_x).le(zero), (mx - rad_x).ge(s(cc.width))),
        or((my + rad_y).le(zero), (my - rad_y).ge(s(cc.height))),
    );
    let dir = [
        mu[0] - s(cc.campos[0]),
        mu[1] - s(cc.campos[1]),
        mu[2] - s(cc.campos[2]),
    ];
    let color = sh_color(g, idx, dir);
    for l in 0..LANES {
        let o = &mut out[l];
        o.cull = if near[l] {
            CullReason::Near
        } else if far[l] {
            CullReason::Far
        } else if degenerate[l] {
            CullReason::Degenerate
        } else {
            o.conic = [conic[0].0[l], conic[1].0[l], conic[2].0[l]];
            o.compensation = compensation.0[l];
            o.opacity_eff = oeff.0[l];
            if faint[l] {
                CullReason::Opacity
            } else if small[l] {
                CullReason::Radius
            } else {
                o.mean2d = [mx.0[l], my.0[l]];
                if off[l] {
                    CullReason::OffScreen
                } else {
                    o.radii = [super::to_i32(rad_x.0[l]), super::to_i32(rad_y.0[l])];
                    o.color = [color[0].0[l], color[1].0[l], color[2].0[l]];
                    CullReason::Visible
                }
            }
        };
    }
    out
}

/// `clamp_flag`'s value: below `lo` gives `lo`, else above `hi` gives `hi`.
#[inline(always)]
fn clamp<T: Real>(v: V<T>, lo: T, hi: T) -> V<T> {
    let (lo, hi) = (V::splat(lo), V::splat(hi));
    V::select(v.lt(lo), lo, V::select(v.gt(hi), hi, v))
}

/// `sh::sh_to_color`'s clamped colour for the lanes.
#[inline(always)]
fn sh_color<T: Real>(g: &Gaussians<T>, idx: &[usize; LANES], dir: [V<T>; 3]) -> [V<T>; 3] {
    // One copy per degree, so that each lane's coefficients have a constant stride.
    match g.sh_degree {
        0 => sh_color_k::<T, 1, 3>(g, idx, dir),
        1 => sh_color_k::<T, 4, 12>(g, idx, dir),
        2 => sh_color_k::<T, 9, 27>(g, idx, dir),
        3 => sh_color_k::<T, 16, 48>(g, idx, dir),
        _ => sh_color_k::<T, 25, 75>(g, idx, dir),
    }
}

/// [`sh_color`] for `K` coefficients (`K3 = 3 K` values a Gaussian).
#[inline(always)]
fn sh_color_k<T: Real, const K: usize, const K3: usize>(
    g: &Gaussians<T>,
    idx: &[usize; LANES],
    dir: [V<T>; 3],
) -> [V<T>; 3] {
    let s = V::splat;
    let mut b = [s(T::zero()); 25];
    if K == 1 {
        b[0] = s(T::c(0.2820947917738781));
    } else {
        // sh::normalize3.
        let n = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
        let d = n.max(s(T::c(1e-12)));
        eval_bases(g.sh_degree, dir[0] / d, dir[1] / d, dir[2] / d, &mut b);
    }
    let sh: [V<T>; K3] = fields(&g.sh, idx);
    let mut raw = [s(T::zero()); 3];
    for (i, bi) in b.iter().enumerate().take(K) {
        for (c, r) in raw.iter_mut().enumerate() {
            *r = *r + *bi * sh[3 * i + c];
        }
    }
    let (half, zero) = (s(T::c(0.5)), s(T::zero()));
    [
        (raw[0] + half).max(zero),
        (raw[1] + half).max(zero),
        (raw[2] + half).max(zero),
    ]
}

#[cfg(test)]
mod tests {
    use super::super::{project_all, project_all_reference, CamCtx, Projected, RasterizeMode};
    use crate::simd::{force_level, Level};
    use crate::{quat, Camera, Gaussians, Real};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Gaussians of every kind the culling tells apart: in view, behind the camera, beyond the
    /// far plane, faint, tiny, off screen, needle-thin (degenerate at a negative eps2d),
    /// outside the FOV clamp, overflowing, on the near plane; `n` is not a multiple of 8.
    fn scene(n: usize, degree: usize, seed: u64) -> Gaussians<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut g = Gaussians::empty(degree);
        let k = crate::num_sh_coeffs(degree);
        for _ in 0..n {
            let kind = rng.gen_range(0..10);
            let mut z: f64 = rng.gen_range(0.5..12.0);
            let (mut x, mut y) = (rng.gen_range(-0.7..0.7) * z, rng.gen_range(-0.5..0.5) * z);
            let mut ls = [rng.gen_range(-6.0..-1.0); 3];
            let mut logit = rng.gen_range(-3.0..4.0);
            match kind {
                1 => z = -z,
                2 => z += 60.0,
                3 => logit = -7.0,
                4 => ls = [-12.0; 3],
                5 => x = 3.0 * z,
                6 => ls = [0.5, -14.0, -14.0],
                7 => y = rng.gen_range(1.0..2.0) * z,
                8 => ls[0] = 60.0,
                9 => z = 0.01,
                _ => {}
            }
            g.means.extend([x, y, z]);
            for _ in 0..4 {
                g.quats_wxyz.push(rng.gen_range(-1.0..1.0));
            }
            g.log_scales.extend(ls);
            g.opacity_logits.push(logit);
            for _ in 0..3 * k {
                g.sh.push(rng.gen_range(-1.0..1.0));
            }
        }
        g
    }

    /// A camera turned and moved off the origin (every entry of the rotation matters).
    fn camera<T: Real>() -> Camera<T> {
        let (qn, _) = quat::normalize([0.9, 0.1, -0.2, 0.15]);
        let r = quat::rotmat_from_unit_wxyz(qn);
        let mut m = [[0.0; 4]; 4];
        for i in 0..3 {
            m[i][..3].copy_from_slice(&r[i]);
        }
        m[0][3] = 0.3;
        m[1][3] = -0.2;
        m[2][3] = 0.5;
        m[3][3] = 1.0;
        let mut cam = Camera::from_parts(64, 48, [50.0, 52.0, 31.0, 25.5], m);
        cam.near = T::c(0.01);
        cam.far = T::c(50.0);
        cam
    }

    fn bits<T: Real>(p: &Projected<T>) -> Vec<u64> {
        let mut v: Vec<u64> = [
            p.mean2d[0],
            p.mean2d[1],
            p.depth,
            p.opacity_eff,
            p.compensation,
        ]
        .iter()
        .chain(&p.conic)
        .chain(&p.color)
        .map(|x| x.f64().to_bits())
        .collect();
        v.extend([p.radii[0] as u64, p.radii[1] as u64, p.cull as u64]);
        v
    }

    fn check<T: Real>(
        g: &Gaussians<T>,
        eps2d: f64,
        clip: f64,
        mode: RasterizeMode,
    ) -> crate::Result<()> {
        let cc = CamCtx::new(&camera::<T>(), T::c(eps2d), T::c(clip), mode)?;
        let want = project_all_reference(g, &cc);
        let mut culls = [0usize; 7];
        for p in &want {
            culls[p.cull as usize] += 1;
        }
        for level in [Level::Portable, Level::Avx2, Level::Avx512] {
            force_level(Some(level));
            let got = project_all(g, &cc);
            force_level(None);
            assert_eq!(got.len(), want.len(), "{level:?}: count");
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                assert_eq!(
                    bits(a),
                    bits(b),
                    "{level:?}, degree {}, eps2d {eps2d}, {mode}: Gaussian {i} ({:?})",
                    g.sh_degree,
                    b.cull
                );
            }
        }
        // Every cull reason but Radius (which needs a clip) is in the scene.
        let reasons = if clip > 0.0 { 7 } else { 6 };
        assert!(
            culls.iter().take(reasons).filter(|&&c| c > 0).count() >= reasons - 1,
            "the scene misses cull reasons: {culls:?}"
        );
        Ok(())
    }

    #[test]
    fn project_lanes_give_the_bits_of_forward_one() -> crate::Result<()> {
        for degree in 0..=4 {
            let g = scene(1003, degree, 7 + degree as u64);
            for (eps2d, clip, mode) in [
                (0.3, 0.0, RasterizeMode::Classic),
                (0.3, 2.0, RasterizeMode::Antialiased),
                (-0.3, 0.0, RasterizeMode::Classic),
            ] {
                check(&g, eps2d, clip, mode)?;
                check(&g.cast::<f32>(), eps2d, clip, mode)?;
            }
        }
        Ok(())
    }
}
