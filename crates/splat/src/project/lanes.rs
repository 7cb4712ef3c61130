//! The projection of [`super::forward_one`] for eight Gaussians at a time, as lane loops across
//! Gaussians (structure of arrays) that the SIMD copies of [`crate::simd::multiversion`]
//! vectorise. `forward_one` stays the reference: every step here is its IEEE operation in its
//! order (the same zero products of the Jacobian, the same left-to-right sums, `max` / `min` with
//! its NaN rule, the same inlined `kexp` / `kln`), so the two give the same bits at every SIMD
//! level (`project_lanes_give_the_bits_of_forward_one` checks every field of every cull reason).
//! The culling tests become lane masks: all eight lanes run every step, and a lane takes the
//! fields its scalar twin would have set before its early return.
//!
//! The backward of the projection ([`backward_group`], the chain rule from screen-space to
//! parameter and camera gradients) is [`super::backward_one`] the same way: one shared
//! [`LaneFwd`] recomputes the forward, then every step is the scalar's operation in its order
//! (`backward_lanes_give_the_bits_of_backward_one`).

use super::{CamCtx, CamGrad, CullReason, Projected, RasterizeMode, ScreenGrad, ALPHA_THRESHOLD};
use crate::gaussians::Gaussians;
use crate::quat;
use crate::scalar::Real;
use crate::sh::{eval_bases, Arith, Dual3};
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

/// What [`super::forward_one`] computes for eight Gaussians (its `Fwd`, one a lane) that the
/// projection's output and the backward ([`backward_group`]) read, and the culling tests as
/// lane masks (a lane's later tests are meaningful only where its earlier ones failed).
pub(crate) struct LaneFwd<T> {
    mu: [V<T>; 3],
    mean_c: [V<T>; 3],
    qn: [V<T>; 4],
    qnorm: V<T>,
    rot: [[V<T>; 3]; 3],
    scale: [V<T>; 3],
    m: [[V<T>; 3]; 3],
    cov3: [[V<T>; 3]; 3],
    opacity: V<T>,
    /// The FOV-clamped `x / z`, `y / z` and whether each was clamped.
    tx_lim: [V<T>; 2],
    tx_clamped: [M; 2],
    j: [[V<T>; 3]; 2],
    /// `j cov_c` (`mat23_mul33`).
    js: [[V<T>; 3]; 2],
    cov2: [V<T>; 3],
    det: V<T>,
    det_orig: V<T>,
    conic: [V<T>; 3],
    compensation: V<T>,
    oeff: V<T>,
    rad: [V<T>; 2],
    mean2d: [V<T>; 2],
    dir: [V<T>; 3],
    near: M,
    far: M,
    degenerate: M,
    faint: M,
    small: M,
    off: M,
}

impl<T: Real> LaneFwd<T> {
    /// Lanes whose Gaussian is drawn (`CullReason::Visible`).
    #[inline(always)]
    fn visible(&self) -> M {
        let culled = or(
            or(or(self.near, self.far), or(self.degenerate, self.faint)),
            or(self.small, self.off),
        );
        let mut v = culled;
        for l in 0..LANES {
            v[l] = !culled[l];
        }
        v
    }
}

/// The camera-space centres of Gaussians `idx`: `(mu, mean_c)`.
#[inline(always)]
fn centres<T: Real>(
    g: &Gaussians<T>,
    idx: &[usize; LANES],
    cc: &CamCtx<T>,
) -> ([V<T>; 3], [V<T>; 3]) {
    let s = V::splat;
    let mu: [V<T>; 3] = fields(&g.means, idx);
    let rv = mat_vec(&cc.rot, &mu);
    let mean_c = [
        rv[0] + s(cc.trans[0]),
        rv[1] + s(cc.trans[1]),
        rv[2] + s(cc.trans[2]),
    ];
    (mu, mean_c)
}

/// [`super::forward_one`] without the colour for Gaussians `idx` whose centres are `mu`,
/// `mean_c` ([`centres`]).
#[inline(always)]
fn lane_forward<T: Real>(
    g: &Gaussians<T>,
    idx: &[usize; LANES],
    cc: &CamCtx<T>,
    mu: [V<T>; 3],
    mean_c: [V<T>; 3],
) -> LaneFwd<T> {
    let s = V::splat;
    let zero = s(T::zero());
    let z = mean_c[2];
    let near = z.lt(s(cc.near));
    let far = z.gt(s(cc.far));
    // quat::normalize, then quat::rotmat_from_unit_wxyz (xyzw order, s = 2).
    let q: [V<T>; 4] = fields(&g.quats_wxyz, idx);
    let qn_len = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let qnorm = qn_len.max(s(T::c(1e-12)));
    let qn = [q[0] / qnorm, q[1] / qnorm, q[2] / qnorm, q[3] / qnorm];
    let [w, x, y, zq] = qn;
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
    let r_cam = splat3(&cc.rot);
    let cov_c = mat_mul(&mat_mul(&r_cam, &cov3), &transpose(&r_cam));
    let (xc, yc) = (mean_c[0], mean_c[1]);
    let (rx, cx_cl) = clamp(xc / z, -cc.lim_x_neg, cc.lim_x_pos);
    let (ry, cy_cl) = clamp(yc / z, -cc.lim_y_neg, cc.lim_y_pos);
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
    LaneFwd {
        mu,
        mean_c,
        qn,
        qnorm,
        rot,
        scale,
        m,
        cov3,
        opacity,
        tx_lim: [rx, ry],
        tx_clamped: [cx_cl, cy_cl],
        j,
        js,
        cov2: [a0, b0, c0],
        det,
        det_orig,
        conic,
        compensation,
        oeff,
        rad: [rad_x, rad_y],
        mean2d: [mx, my],
        dir,
        near,
        far,
        degenerate,
        faint,
        small,
        off,
    }
}

/// A camera matrix in every lane.
#[inline(always)]
fn splat3<T: Real>(m: &[[T; 3]; 3]) -> [[V<T>; 3]; 3] {
    let mut o = [[V::splat(T::zero()); 3]; 3];
    for r in 0..3 {
        for c in 0..3 {
            o[r][c] = V::splat(m[r][c]);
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
    let (mu, mean_c) = centres(g, idx, cc);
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
    let f = lane_forward(g, idx, cc, mu, mean_c);
    let color = sh_color(g, idx, f.dir);
    for l in 0..LANES {
        let o = &mut out[l];
        o.cull = if f.near[l] {
            CullReason::Near
        } else if f.far[l] {
            CullReason::Far
        } else if f.degenerate[l] {
            CullReason::Degenerate
        } else {
            o.conic = [f.conic[0].0[l], f.conic[1].0[l], f.conic[2].0[l]];
            o.compensation = f.compensation.0[l];
            o.opacity_eff = f.oeff.0[l];
            if f.faint[l] {
                CullReason::Opacity
            } else if f.small[l] {
                CullReason::Radius
            } else {
                o.mean2d = [f.mean2d[0].0[l], f.mean2d[1].0[l]];
                if f.off[l] {
                    CullReason::OffScreen
                } else {
                    o.radii = [super::to_i32(f.rad[0].0[l]), super::to_i32(f.rad[1].0[l])];
                    o.color = [color[0].0[l], color[1].0[l], color[2].0[l]];
                    CullReason::Visible
                }
            }
        };
    }
    out
}

/// `clamp_flag`: below `lo` gives `lo`, else above `hi` gives `hi`, and whether it clamped.
#[inline(always)]
fn clamp<T: Real>(v: V<T>, lo: T, hi: T) -> (V<T>, M) {
    let (lo, hi) = (V::splat(lo), V::splat(hi));
    let (below, above) = (v.lt(lo), v.gt(hi));
    (
        V::select(below, lo, V::select(above, hi, v)),
        or(below, above),
    )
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

/// One chunk of the parameter gradients (`[n, 3]`, `[n, 4]`, `[n, 3]`, `[n]`, `[n, 3K]` for
/// the chunk's `n` Gaussians), zero on entry: culled Gaussians keep zero gradients.
pub(crate) struct ChunkOut<'a, T> {
    pub means: &'a mut [T],
    pub quats: &'a mut [T],
    pub log_scales: &'a mut [T],
    pub opacity_logits: &'a mut [T],
    pub sh: &'a mut [T],
}

/// The screen-space gradients of the group's lanes: mean2d (2), conic (3), depth, colour (3),
/// effective opacity.
#[inline(always)]
fn screen_lanes<T: Real>(sg: &[ScreenGrad<T>], n: usize) -> [V<T>; 10] {
    let mut o = [V::splat(T::zero()); 10];
    for l in 0..LANES {
        let q = &sg[l.min(n - 1)];
        let vals = [
            q.mean2d[0],
            q.mean2d[1],
            q.conic[0],
            q.conic[1],
            q.conic[2],
            q.depth,
            q.color[0],
            q.color[1],
            q.color[2],
            q.opacity_eff,
        ];
        for (k, v) in vals.into_iter().enumerate() {
            o[k].0[l] = v;
        }
    }
    o
}

/// [`super::backward_one`] for Gaussians `idx[..n]` (rows `row0..row0 + n` of `out`), whose
/// screen-space gradients are `sg[..n]`; their camera gradients are added to `acc` in lane
/// order, as the scalar loop adds them. Lanes from `n` on repeat the last Gaussian and are
/// dropped. Every step is `backward_one`'s IEEE operation in its order, including its additions
/// to zero. The SH degree is a run-time loop bound, not a type parameter: one copy of this
/// (large) function a scalar type keeps the build time of the crate low.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward_group<T: Real>(
    g: &Gaussians<T>,
    idx: &[usize; LANES],
    n: usize,
    cc: &CamCtx<T>,
    sg: &[ScreenGrad<T>],
    out: &mut ChunkOut<'_, T>,
    row0: usize,
    acc: &mut CamGrad<T>,
) {
    let s = V::splat;
    let (zero, one, two, half) = (s(T::zero()), s(T::one()), s(T::c(2.0)), s(T::c(0.5)));
    let (mu, mean_c) = centres(g, idx, cc);
    let f = lane_forward(g, idx, cc, mu, mean_c);
    let vis = f.visible();
    if !vis.iter().take(n).any(|&v| v) {
        // backward_one returns a zero camera gradient for a culled Gaussian, and adding it
        // is not a no-op on a -0 sum.
        for _ in 0..n {
            acc.add(&CamGrad::default());
        }
        return;
    }
    let [m0, m1, y0, y1, y2, g_depth, c0, c1, c2, g_oeff] = screen_lanes(sg, n);
    let k3 = 3 * crate::num_sh_coeffs(g.sh_degree);
    let sh = sh_lanes(&g.sh, k3, idx);
    let (g_sh, g_dir) = sh_backward(g.sh_degree, &sh, f.dir, [c0, c1, c2]);
    let mut g_mu = [zero + g_dir[0], zero + g_dir[1], zero + g_dir[2]];
    let campos = [zero - g_dir[0], zero - g_dir[1], zero - g_dir[2]];

    // Opacity and compensation.
    let (g_opac, g_comp) = match cc.mode {
        RasterizeMode::Classic => (g_oeff, zero),
        RasterizeMode::Antialiased => (g_oeff * f.compensation, g_oeff * f.opacity),
    };
    let g_logit = g_opac * f.opacity * (one - f.opacity);

    let [a0, b0, c0_] = f.cov2;
    let a = a0 + s(cc.eps2d);
    let c = c0_ + s(cc.eps2d);
    let det = f.det;
    let (mut g_a0, mut g_b0, mut g_c0) = (zero, zero, zero);
    if cc.mode == RasterizeMode::Antialiased {
        let comp = f.compensation;
        let on = comp.gt(zero);
        let r = f.det_orig / det;
        let g_r = g_comp * half / comp;
        g_a0 = V::select(on, g_a0 + g_r * (c0_ - r * c) / det, g_a0);
        g_c0 = V::select(on, g_c0 + g_r * (a0 - r * a) / det, g_c0);
        g_b0 = V::select(on, g_b0 + g_r * (-two * b0 * (one - r)) / det, g_b0);
    }
    // Conic = inverse of the blurred covariance: dL/dX = -Y G_Y Y.
    let [ya, yb, yc] = f.conic;
    let gy = [[y0, half * y1], [half * y1, y2]];
    let ym = [[ya, yb], [yb, yc]];
    let t = super::mat22_mul(&super::mat22_mul(&ym, &gy), &ym);
    g_a0 = g_a0 - t[0][0];
    g_c0 = g_c0 - t[1][1];
    g_b0 = g_b0 - (t[0][1] + t[1][0]);

    // cov2d = J Σc Jᵀ.
    let g2 = [[g_a0, half * g_b0], [half * g_b0, g_c0]];
    let (g_j, g_covc) = super::cov2d_backward(&g2, &f.j, &f.js, two, zero);

    // mean2d = ((fx x + cx z)/z, (fy y + cy z)/z).
    let z = f.mean_c[2];
    let (fx, fy) = (s(cc.fx), s(cc.fy));
    let [mx, my] = f.mean2d;
    let mut g_x = zero + m0 * fx / z;
    let mut g_z = g_depth + m0 * (s(cc.cx) - mx) / z;
    let mut g_y = zero + m1 * fy / z;
    g_z = g_z + m1 * (s(cc.cy) - my) / z;

    // Jacobian entries.
    let z2 = z * z;
    let z3 = z2 * z;
    let tx = z * f.tx_lim[0];
    let ty = z * f.tx_lim[1];
    g_z = g_z - g_j[0][0] * fx / z2 + g_j[0][2] * two * fx * tx / z3 - g_j[1][1] * fy / z2
        + g_j[1][2] * two * fy * ty / z3;
    let g_tx = -g_j[0][2] * fx / z2;
    let g_ty = -g_j[1][2] * fy / z2;
    let [clamped_x, clamped_y] = f.tx_clamped;
    g_z = V::select(clamped_x, g_z + g_tx * f.tx_lim[0], g_z);
    g_x = V::select(clamped_x, g_x, g_x + g_tx);
    g_z = V::select(clamped_y, g_z + g_ty * f.tx_lim[1], g_z);
    g_y = V::select(clamped_y, g_y, g_y + g_ty);

    // μc = R μ + t, Σc = R Σ Rᵀ.
    let g_mc = [g_x, g_y, g_z];
    let rt = transpose(&cc.rot);
    let gm = mat_vec(&rt, &g_mc);
    let mut cam_rot = [[zero; 3]; 3];
    for a in 0..3 {
        g_mu[a] = g_mu[a] + gm[a];
        for b in 0..3 {
            cam_rot[a][b] = g_mc[a] * f.mu[b];
        }
    }
    let (rt_l, rot_l) = (splat3(&rt), splat3(&cc.rot));
    let g_cov3 = mat_mul(&mat_mul(&rt_l, &g_covc), &rot_l);
    let rs = mat_mul(&mat_mul(&g_covc, &rot_l), &f.cov3);
    for a in 0..3 {
        for b in 0..3 {
            cam_rot[a][b] = cam_rot[a][b] + two * rs[a][b];
        }
    }

    // Σ = M Mᵀ, M = R diag(s).
    let g_m = mat_mul(&g_cov3, &f.m);
    let (g_rot, g_s) = super::scaled_rotation_backward(&g_m, &f.rot, &f.scale, two, zero);
    let g_log_scale = [
        g_s[0] * f.scale[0],
        g_s[1] * f.scale[1],
        g_s[2] * f.scale[2],
    ];

    // R(q̂) and the normalisation of q.
    let gq = quat::rotmat_unit_wxyz_backward(f.qn, &g_rot, two);
    let qn = f.qn;
    let dotq = gq[0] * qn[0] + gq[1] * qn[1] + gq[2] * qn[2] + gq[3] * qn[3];
    let mut g_quat = gq;
    for a in 0..4 {
        g_quat[a] = (gq[a] - qn[a] * dotq) / f.qnorm;
    }

    for l in 0..n {
        if !vis[l] {
            acc.add(&CamGrad::default());
            continue;
        }
        let row = row0 + l;
        for a in 0..3 {
            out.means[3 * row + a] = g_mu[a].0[l];
            out.log_scales[3 * row + a] = g_log_scale[a].0[l];
        }
        for a in 0..4 {
            out.quats[4 * row + a] = g_quat[a].0[l];
        }
        out.opacity_logits[row] = g_logit.0[l];
        for k in 0..k3 {
            out.sh[k3 * row + k] = g_sh[k].0[l];
        }
        let mut cg = CamGrad::default();
        for a in 0..3 {
            for b in 0..3 {
                cg.rot[a][b] = cam_rot[a][b].0[l];
            }
            cg.trans[a] = g_mc[a].0[l];
            cg.campos[a] = campos[a].0[l];
        }
        acc.add(&cg);
    }
}

/// The SH coefficients of Gaussians `idx` (`k3` values each, at most 75) as lane vectors.
#[inline(always)]
fn sh_lanes<T: Real>(v: &[T], k3: usize, idx: &[usize; LANES]) -> [V<T>; 75] {
    let mut o = [V::splat(T::zero()); 75];
    for l in 0..LANES {
        let row = &v[k3 * idx[l]..k3 * (idx[l] + 1)];
        for (k, &x) in row.iter().enumerate() {
            o[k].0[l] = x;
        }
    }
    o
}

/// `sh::sh_to_color_backward` for the lanes: the gradient with respect to the coefficients
/// (added to zero; the first `3 (degree + 1)^2` of 75) and to the unnormalised direction.
#[inline(always)]
fn sh_backward<T: Real>(
    degree: usize,
    sh: &[V<T>; 75],
    dir: [V<T>; 3],
    grad_color: [V<T>; 3],
) -> ([V<T>; 75], [V<T>; 3]) {
    let s = V::splat;
    let (zero, half) = (s(T::zero()), s(T::c(0.5)));
    let k = crate::num_sh_coeffs(degree);
    let mut g_sh = [zero; 75];
    if degree == 0 {
        let b0 = s(T::c(0.2820947917738781));
        for c in 0..3 {
            // torch.clamp_min passes the gradient where raw >= 0.
            let pass = (b0 * sh[c] + half).ge(zero);
            g_sh[c] = V::select(pass, zero + b0 * grad_color[c], zero);
        }
        return (g_sh, [zero; 3]);
    }
    // sh::normalize3.
    let n = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
    let norm = n.max(s(T::c(1e-12)));
    let d = [dir[0] / norm, dir[1] / norm, dir[2] / norm];
    let one = s(T::one());
    let dx = Dual3 {
        v: d[0],
        d: [one, zero, zero],
    };
    let dy = Dual3 {
        v: d[1],
        d: [zero, one, zero],
    };
    let dz = Dual3 {
        v: d[2],
        d: [zero, zero, one],
    };
    let mut b = [Dual3 {
        v: zero,
        d: [zero; 3],
    }; 25];
    eval_bases(degree, dx, dy, dz, &mut b);
    let mut raw = [zero; 3];
    for (i, bi) in b.iter().enumerate().take(k) {
        for (c, r) in raw.iter_mut().enumerate() {
            *r = *r + bi.v * sh[3 * i + c];
        }
    }
    let mut g = [zero; 3];
    for c in 0..3 {
        g[c] = V::select((raw[c] + half).ge(zero), grad_color[c], zero);
    }
    let mut g_dir = [zero; 3];
    for (i, bi) in b.iter().enumerate().take(k) {
        let mut w = zero;
        for c in 0..3 {
            g_sh[3 * i + c] = zero + bi.v * g[c];
            w = w + g[c] * sh[3 * i + c];
        }
        for a in 0..3 {
            g_dir[a] = g_dir[a] + w * bi.d[a];
        }
    }
    // sh::normalize3_backward.
    let dot = d[0] * g_dir[0] + d[1] * g_dir[1] + d[2] * g_dir[2];
    (
        g_sh,
        [
            (g_dir[0] - d[0] * dot) / norm,
            (g_dir[1] - d[1] * dot) / norm,
            (g_dir[2] - d[2] * dot) / norm,
        ],
    )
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

    /// Every parameter and camera gradient of `params_chunk` in lanes against `backward_one`,
    /// bit for bit, at every SIMD level, for chunks whose length is not a multiple of 8.
    fn check_backward<T: Real>(
        g: &Gaussians<T>,
        eps2d: f64,
        mode: RasterizeMode,
        seed: u64,
    ) -> crate::Result<()> {
        use super::super::{params_chunk, ChunkOut, ParamKernel, ScreenGrad};
        let cc = CamCtx::new(&camera::<T>(), T::c(eps2d), T::zero(), mode)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut r = || T::c(rng.gen_range(-1.0..1.0));
        let screen: Vec<ScreenGrad<T>> = (0..g.len())
            .map(|_| ScreenGrad {
                mean2d: [r(), r()],
                conic: [r(), r(), r()],
                depth: r(),
                color: [r(), r(), r()],
                opacity_eff: r(),
            })
            .collect();
        let n = g.len();
        let k3 = g.sh.len() / n;
        let run = |kernel: ParamKernel| {
            let mut bufs = [
                vec![T::zero(); 3 * n],
                vec![T::zero(); 4 * n],
                vec![T::zero(); 3 * n],
                vec![T::zero(); n],
                vec![T::zero(); k3 * n],
            ];
            let mut cams = Vec::new();
            // Uneven chunks: 0..37, 37..n.
            let [means, quats, log_scales, opac, sh] = &mut bufs;
            for (i0, i1) in [(0, 37), (37, n)] {
                let out = ChunkOut {
                    means: &mut means[3 * i0..3 * i1],
                    quats: &mut quats[4 * i0..4 * i1],
                    log_scales: &mut log_scales[3 * i0..3 * i1],
                    opacity_logits: &mut opac[i0..i1],
                    sh: &mut sh[k3 * i0..k3 * i1],
                };
                let c = params_chunk(g, &cc, &screen, i0, out, kernel);
                cams.extend(
                    c.rot
                        .iter()
                        .flatten()
                        .chain(&c.trans)
                        .chain(&c.campos)
                        .map(|x| x.f64().to_bits()),
                );
            }
            let mut all: Vec<u64> = bufs.iter().flatten().map(|x| x.f64().to_bits()).collect();
            all.extend(cams);
            // A NaN's sign and payload depend on operand order, which the vector code may
            // swap; every NaN compares as one value (a NaN where the reference has a number,
            // or the reverse, still fails).
            for b in all.iter_mut().filter(|b| f64::from_bits(**b).is_nan()) {
                *b = f64::NAN.to_bits();
            }
            all
        };
        let want = run(ParamKernel::Reference);
        assert!(
            want.iter().any(|&b| f64::from_bits(b) != 0.0),
            "the reference gradients are all zero"
        );
        for level in [Level::Portable, Level::Avx2, Level::Avx512] {
            force_level(Some(level));
            let got = run(ParamKernel::Lanes);
            force_level(None);
            let first = got.iter().zip(&want).position(|(a, b)| a != b);
            assert_eq!(
                first, None,
                "{level:?}, degree {}, eps2d {eps2d}, {mode}: first differing value",
                g.sh_degree
            );
        }
        Ok(())
    }

    #[test]
    fn backward_lanes_give_the_bits_of_backward_one() -> crate::Result<()> {
        for degree in 0..=4 {
            let g = scene(1003, degree, 17 + degree as u64);
            for (eps2d, mode) in [
                (0.3, RasterizeMode::Classic),
                (0.3, RasterizeMode::Antialiased),
                (-0.3, RasterizeMode::Classic),
            ] {
                check_backward(&g, eps2d, mode, 5)?;
                check_backward(&g.cast::<f32>(), eps2d, mode, 5)?;
            }
        }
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
