//! EWA projection of 3D Gaussians to screen-space conics, with culling and SH colour: gsplat 1.5.3
//! `_fully_fused_projection` / `ProjectionEWA3DGSFused.cu` semantics
//! (`shared/fixtures/raster/README.md`, conventions 1 to 5 and 8), and its hand-written backward.

use crate::camera::Camera;
use crate::error::{Result, SplatError};
use crate::gaussians::Gaussians;
use crate::quat;
use crate::scalar::{invert4, matmul3, matvec3, transpose3, Mat3, Mat4, Real};
use crate::sh::{sh_to_color, sh_to_color_backward};
use crate::simd::multiversion;
use serde::{Deserialize, Serialize};

mod lanes;
pub(crate) use lanes::ChunkOut;

/// How opacity is treated for small footprints (gsplat `rasterize_mode`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RasterizeMode {
    /// Opacity as given (3DGS).
    #[default]
    Classic,
    /// Opacity multiplied by the eps2d compensation `sqrt(det(cov)/det(cov + eps2d I))` (Mip-Splatting).
    Antialiased,
}

impl std::str::FromStr for RasterizeMode {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "classic" => Ok(RasterizeMode::Classic),
            "antialiased" => Ok(RasterizeMode::Antialiased),
            other => Err(format!(
                "unknown rasterize mode `{other}` (expected classic or antialiased)"
            )),
        }
    }
}

impl std::fmt::Display for RasterizeMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            RasterizeMode::Classic => "classic",
            RasterizeMode::Antialiased => "antialiased",
        })
    }
}

/// Why a Gaussian was not rasterized. The numeric codes are the fixtures' `cull_reason`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[repr(u8)]
pub enum CullReason {
    #[default]
    Visible = 0,
    /// z < near (this includes everything behind the camera). z == near is kept.
    Near = 1,
    /// z > far.
    Far = 2,
    /// opacity_eff < 1/255.
    Opacity = 3,
    /// The opacity-aware bounding box lies outside the image.
    OffScreen = 4,
    /// Both radii <= radius_clip.
    Radius = 5,
    /// The blurred 2D covariance has a non-positive determinant.
    Degenerate = 6,
}

/// The alpha threshold of gsplat's kernels.
pub const ALPHA_THRESHOLD: f64 = 1.0 / 255.0;

/// Per-Gaussian screen-space quantities (the fixtures' intermediates).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Projected<T> {
    /// Projected centre in pixels (x = column, y = row), unclamped.
    pub mean2d: [T; 2],
    /// Camera-space z of the centre.
    pub depth: T,
    /// (a, b, c) of the inverse blurred 2D covariance.
    pub conic: [T; 3],
    /// Composited colour after the +0.5 and the clamp at 0.
    pub color: [T; 3],
    /// opacity (classic) or opacity * compensation (antialiased).
    pub opacity_eff: T,
    /// sqrt(max(0, det(cov2d) / det(cov2d + eps2d I))).
    pub compensation: T,
    /// Opacity-aware pixel radii (x, y); 0 when culled.
    pub radii: [i32; 2],
    /// Culling decision.
    pub cull: CullReason,
}

impl<T> Projected<T> {
    /// Whether the Gaussian passed every culling test.
    pub fn visible(&self) -> bool {
        self.cull == CullReason::Visible
    }
}

/// Camera quantities shared by every Gaussian.
#[derive(Clone, Debug)]
pub(crate) struct CamCtx<T: Real> {
    pub rot: Mat3<T>,
    pub trans: [T; 3],
    pub campos: [T; 3],
    pub inv: Mat4<T>,
    pub view: Mat4<T>,
    pub fx: T,
    pub fy: T,
    pub cx: T,
    pub cy: T,
    pub width: T,
    pub height: T,
    pub near: T,
    pub far: T,
    pub lim_x_pos: T,
    pub lim_x_neg: T,
    pub lim_y_pos: T,
    pub lim_y_neg: T,
    pub eps2d: T,
    pub radius_clip: T,
    pub mode: RasterizeMode,
}

impl<T: Real> CamCtx<T> {
    pub(crate) fn new(
        cam: &Camera<T>,
        eps2d: T,
        radius_clip: T,
        mode: RasterizeMode,
    ) -> Result<Self> {
        cam.validate()?;
        let v = cam.cam_from_world;
        let inv =
            invert4(&v).ok_or_else(|| SplatError::Camera("cam_from_world is singular".into()))?;
        let rot = [
            [v[0][0], v[0][1], v[0][2]],
            [v[1][0], v[1][1], v[1][2]],
            [v[2][0], v[2][1], v[2][2]],
        ];
        let w = T::c(cam.width as f64);
        let h = T::c(cam.height as f64);
        let half = T::c(0.5);
        let tan_fovx = half * w / cam.fx;
        let tan_fovy = half * h / cam.fy;
        let k = T::c(0.3);
        Ok(CamCtx {
            rot,
            trans: [v[0][3], v[1][3], v[2][3]],
            campos: [inv[0][3], inv[1][3], inv[2][3]],
            inv,
            view: v,
            fx: cam.fx,
            fy: cam.fy,
            cx: cam.cx,
            cy: cam.cy,
            width: w,
            height: h,
            near: cam.near,
            far: cam.far,
            lim_x_pos: (w - cam.cx) / cam.fx + k * tan_fovx,
            lim_x_neg: cam.cx / cam.fx + k * tan_fovx,
            lim_y_pos: (h - cam.cy) / cam.fy + k * tan_fovy,
            lim_y_neg: cam.cy / cam.fy + k * tan_fovy,
            eps2d,
            radius_clip,
            mode,
        })
    }
}

/// Everything the forward computes for one Gaussian that its backward needs again.
#[derive(Default)]
struct Fwd<T> {
    qn: [T; 4],
    qnorm: T,
    rot: Mat3<T>,
    scale: [T; 3],
    m: Mat3<T>,
    cov3: Mat3<T>,
    mean_c: [T; 3],
    cov_c: Mat3<T>,
    j: [[T; 3]; 2],
    tx_clamped: [bool; 2],
    tx_lim: [T; 2],
    cov2: [T; 3],
    det: T,
    det_orig: T,
    opacity: T,
    proj: Projected<T>,
    dir: [T; 3],
}

#[inline(always)]
fn forward_one<T: Real>(g: &Gaussians<T>, i: usize, cc: &CamCtx<T>, with_color: bool) -> Fwd<T> {
    let zero = T::zero();
    let mu = [g.means[3 * i], g.means[3 * i + 1], g.means[3 * i + 2]];
    let rv = matvec3(&cc.rot, &mu);
    let mean_c = [
        rv[0] + cc.trans[0],
        rv[1] + cc.trans[1],
        rv[2] + cc.trans[2],
    ];
    // Depth culling first: it needs only the centre, and a camera inside a fused scene has
    // much of it behind (the rest of this function is the bulk of a projection's cost).
    let z = mean_c[2];
    if z < cc.near || z > cc.far {
        let mut f = Fwd {
            mean_c,
            ..Fwd::default()
        };
        f.proj.depth = z;
        f.proj.cull = if z < cc.near {
            CullReason::Near
        } else {
            CullReason::Far
        };
        return f;
    }
    let q = [
        g.quats_wxyz[4 * i],
        g.quats_wxyz[4 * i + 1],
        g.quats_wxyz[4 * i + 2],
        g.quats_wxyz[4 * i + 3],
    ];
    let (qn, qnorm) = quat::normalize(q);
    let rot = quat::rotmat_from_unit_wxyz(qn);
    // `kexp` / `kln` (inlined polynomials for f32) rather than libm: the lane copy of this
    // function (`lanes`) must evaluate the same functions, and a libm call does not vectorise.
    let scale = [
        g.log_scales[3 * i].kexp(),
        g.log_scales[3 * i + 1].kexp(),
        g.log_scales[3 * i + 2].kexp(),
    ];
    let mut m = rot;
    for r in m.iter_mut() {
        for c in 0..3 {
            r[c] = r[c] * scale[c];
        }
    }
    let cov3 = matmul3(&m, &transpose3(&m));
    let mut f = Fwd {
        qn,
        qnorm,
        rot,
        scale,
        m,
        cov3,
        mean_c,
        cov_c: [[zero; 3]; 3],
        j: [[zero; 3]; 2],
        tx_clamped: [false; 2],
        tx_lim: [zero; 2],
        cov2: [zero; 3],
        det: zero,
        det_orig: zero,
        // gaussians::sigmoid with kexp.
        opacity: T::one() / (T::one() + (-g.opacity_logits[i]).kexp()),
        proj: Projected::default(),
        dir: [zero; 3],
    };
    let [x, y, _] = mean_c;
    f.proj.depth = z;
    f.cov_c = matmul3(&matmul3(&cc.rot, &cov3), &transpose3(&cc.rot));
    // The FOV clamp enters only the Jacobian (gsplat `_persp_proj`).
    let (rx, cx_cl) = clamp_flag(x / z, -cc.lim_x_neg, cc.lim_x_pos);
    let (ry, cy_cl) = clamp_flag(y / z, -cc.lim_y_neg, cc.lim_y_pos);
    let tx = z * rx;
    let ty = z * ry;
    f.tx_clamped = [cx_cl, cy_cl];
    f.tx_lim = [rx, ry];
    let z2 = z * z;
    f.j = [
        [cc.fx / z, zero, -cc.fx * tx / z2],
        [zero, cc.fy / z, -cc.fy * ty / z2],
    ];
    let js = mat23_mul33(&f.j, &f.cov_c);
    let a0 = dot3(&js[0], &f.j[0]);
    let b0 = dot3(&js[0], &f.j[1]);
    let c0 = dot3(&js[1], &f.j[1]);
    f.cov2 = [a0, b0, c0];
    f.det_orig = a0 * c0 - b0 * b0;
    let a = a0 + cc.eps2d;
    let c = c0 + cc.eps2d;
    let det = a * c - b0 * b0;
    f.det = det;
    if det <= zero {
        f.proj.cull = CullReason::Degenerate;
        return f;
    }
    f.proj.conic = [c / det, -b0 / det, a / det];
    f.proj.compensation = (f.det_orig / det).max(zero).sqrt();
    let oeff = match cc.mode {
        RasterizeMode::Classic => f.opacity,
        RasterizeMode::Antialiased => f.opacity * f.proj.compensation,
    };
    f.proj.opacity_eff = oeff;
    let thr = T::c(ALPHA_THRESHOLD);
    if oeff < thr {
        f.proj.cull = CullReason::Opacity;
        return f;
    }
    let extend = T::c(3.33).min((T::c(2.0) * (oeff / thr).kln()).sqrt());
    let rad_x = (extend * a.sqrt()).ceil();
    let rad_y = (extend * c.sqrt()).ceil();
    if rad_x <= cc.radius_clip && rad_y <= cc.radius_clip {
        f.proj.cull = CullReason::Radius;
        return f;
    }
    let mx = (cc.fx * x + cc.cx * z) / z;
    let my = (cc.fy * y + cc.cy * z) / z;
    f.proj.mean2d = [mx, my];
    if mx + rad_x <= zero || mx - rad_x >= cc.width || my + rad_y <= zero || my - rad_y >= cc.height
    {
        f.proj.cull = CullReason::OffScreen;
        return f;
    }
    // Radii are small integers here (the box intersects the image).
    f.proj.radii = [to_i32(rad_x), to_i32(rad_y)];
    f.dir = [
        mu[0] - cc.campos[0],
        mu[1] - cc.campos[1],
        mu[2] - cc.campos[2],
    ];
    if with_color {
        let k = g.num_coeffs();
        let (col, _) = sh_to_color(g.sh_degree, &g.sh[i * k * 3..(i + 1) * k * 3], f.dir);
        f.proj.color = col;
    }
    f
}

#[inline(always)]
fn to_i32<T: Real>(v: T) -> i32 {
    v.to_i32().unwrap_or(i32::MAX)
}

/// torch.clamp with a flag telling whether the clamp was active (strictly outside [lo, hi]).
#[inline(always)]
fn clamp_flag<T: Real>(v: T, lo: T, hi: T) -> (T, bool) {
    if v < lo {
        (lo, true)
    } else if v > hi {
        (hi, true)
    } else {
        (v, false)
    }
}

#[inline(always)]
fn dot3<T: Real>(a: &[T; 3], b: &[T; 3]) -> T {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
fn mat23_mul33<T: Real>(j: &[[T; 3]; 2], s: &Mat3<T>) -> [[T; 3]; 2] {
    let mut out = [[T::zero(); 3]; 2];
    for r in 0..2 {
        for c in 0..3 {
            out[r][c] = j[r][0] * s[0][c] + j[r][1] * s[1][c] + j[r][2] * s[2][c];
        }
    }
    out
}

/// Projects every Gaussian (parallel over Gaussians): [`forward_one`] one at a time, the
/// reference of [`project_all`].
pub(crate) fn project_all_reference<T: Real>(
    g: &Gaussians<T>,
    cc: &CamCtx<T>,
) -> Vec<Projected<T>> {
    use rayon::prelude::*;
    (0..g.len())
        .into_par_iter()
        .with_min_len(1024)
        .map(|i| forward_one(g, i, cc, true).proj)
        .collect()
}

/// Projects every Gaussian, eight at a time in SIMD lanes ([`lanes`]), parallel over groups:
/// the bits of [`project_all_reference`] at every SIMD level, several times faster.
pub(crate) fn project_all<T: Real>(g: &Gaussians<T>, cc: &CamCtx<T>) -> Vec<Projected<T>> {
    use rayon::prelude::*;
    let n = g.len();
    if n == 0 {
        return Vec::new();
    }
    let mut out = (0..n.div_ceil(lanes::LANES))
        .into_par_iter()
        .with_min_len(1024 / lanes::LANES)
        .map(|group| project_group_at(g, cc, group))
        .collect::<Vec<_>>()
        .into_flattened();
    out.truncate(n);
    out
}

// Capped at AVX2: its AVX-512 copy measured 1.5x slower here (LLVM pairs the eight-lane
// operations into sixteen-lane ones with a shuffle around each).
multiversion!(
    avx2,
    /// Group `group` of [`project_all`] (its tail lanes repeat the last Gaussian).
    fn project_group_at<T: Real>(
        g: &Gaussians<T>,
        cc: &CamCtx<T>,
        group: usize,
    ) -> [Projected<T>; lanes::LANES] {
        let last = g.len() - 1;
        let mut idx = [0; lanes::LANES];
        for (l, i) in idx.iter_mut().enumerate() {
            *i = (group * lanes::LANES + l).min(last);
        }
        lanes::project_group(g, &idx, cc)
    }
);

/// How the parameter gradients are computed from the screen-space ones.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum ParamKernel {
    /// Eight Gaussians at a time in SIMD lanes ([`lanes::backward_group`]): the same bits.
    Lanes,
    /// [`backward_one`] one Gaussian at a time (the reference).
    Reference,
}

/// Parameter gradients of Gaussians `i0..i0 + n` (`n`: the rows of `out`, zero on entry) and
/// their camera gradients, summed in index order, with `kernel`.
pub(crate) fn params_chunk<T: Real>(
    g: &Gaussians<T>,
    cc: &CamCtx<T>,
    screen: &[ScreenGrad<T>],
    i0: usize,
    out: lanes::ChunkOut<'_, T>,
    kernel: ParamKernel,
) -> CamGrad<T> {
    match kernel {
        ParamKernel::Lanes => params_chunk_lanes(g, cc, screen, i0, out),
        ParamKernel::Reference => params_chunk_reference(g, cc, screen, i0, out),
    }
}

fn params_chunk_reference<T: Real>(
    g: &Gaussians<T>,
    cc: &CamCtx<T>,
    screen: &[ScreenGrad<T>],
    i0: usize,
    out: lanes::ChunkOut<'_, T>,
) -> CamGrad<T> {
    let k3 = g.num_coeffs() * 3;
    let mut acc = CamGrad::default();
    for (j, o) in out.opacity_logits.iter_mut().enumerate() {
        let i = i0 + j;
        let param_out = ParamGradOut {
            means: &mut out.means[3 * j..3 * j + 3],
            quats: &mut out.quats[4 * j..4 * j + 4],
            log_scales: &mut out.log_scales[3 * j..3 * j + 3],
            opacity_logit: o,
            sh: &mut out.sh[k3 * j..k3 * j + k3],
        };
        let cg = backward_one(g, i, cc, &screen[i], param_out);
        acc.add(&cg);
    }
    acc
}

/// [`params_chunk`] eight Gaussians at a time (the last group's tail lanes repeat its last
/// Gaussian and are dropped), compiled for AVX2 only: the lane backward is the crate's largest
/// function, and one copy (not one a level, as `multiversion!` makes) keeps its build time
/// low. Below AVX2 the reference runs (the same bits).
fn params_chunk_lanes<T: Real>(
    g: &Gaussians<T>,
    cc: &CamCtx<T>,
    screen: &[ScreenGrad<T>],
    i0: usize,
    out: lanes::ChunkOut<'_, T>,
) -> CamGrad<T> {
    #[cfg(target_arch = "x86_64")]
    if crate::simd::level() >= crate::simd::Level::Avx2 {
        // SAFETY: `level` detected AVX2 on this CPU.
        #[allow(unsafe_code)]
        return unsafe { params_chunk_avx2(g, cc, screen, i0, out) };
    }
    params_chunk_reference(g, cc, screen, i0, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(unsafe_code)]
unsafe fn params_chunk_avx2<T: Real>(
    g: &Gaussians<T>,
    cc: &CamCtx<T>,
    screen: &[ScreenGrad<T>],
    i0: usize,
    mut out: lanes::ChunkOut<'_, T>,
) -> CamGrad<T> {
    let n = out.opacity_logits.len();
    let mut acc = CamGrad::default();
    let mut row = 0;
    while row < n {
        let m = (n - row).min(lanes::LANES);
        let mut idx = [0usize; lanes::LANES];
        for (l, i) in idx.iter_mut().enumerate() {
            *i = i0 + row + l.min(m - 1);
        }
        let sg = &screen[i0 + row..i0 + row + m];
        lanes::backward_group(g, &idx, m, cc, sg, &mut out, row, &mut acc);
        row += m;
    }
    acc
}

/// Gradient of the loss with respect to one Gaussian's screen-space quantities.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ScreenGrad<T> {
    pub mean2d: [T; 2],
    pub conic: [T; 3],
    pub depth: T,
    pub color: [T; 3],
    pub opacity_eff: T,
}

/// Gradient contributions of one Gaussian to the camera: `d/dR`, `d/dt` and `d/dcampos`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct CamGrad<T> {
    pub rot: Mat3<T>,
    pub trans: [T; 3],
    pub campos: [T; 3],
}

impl<T: Real> CamGrad<T> {
    pub(crate) fn add(&mut self, o: &CamGrad<T>) {
        for i in 0..3 {
            for j in 0..3 {
                self.rot[i][j] = self.rot[i][j] + o.rot[i][j];
            }
            self.trans[i] = self.trans[i] + o.trans[i];
            self.campos[i] = self.campos[i] + o.campos[i];
        }
    }
}

/// Parameter gradients of one Gaussian, written into the caller's slices.
pub(crate) struct ParamGradOut<'a, T> {
    pub means: &'a mut [T],
    pub quats: &'a mut [T],
    pub log_scales: &'a mut [T],
    pub opacity_logit: &'a mut T,
    pub sh: &'a mut [T],
}

/// Backward of the projection of Gaussian `i`. Culled Gaussians receive zero gradients.
pub(crate) fn backward_one<T: Real>(
    g: &Gaussians<T>,
    i: usize,
    cc: &CamCtx<T>,
    sg: &ScreenGrad<T>,
    out: ParamGradOut<'_, T>,
) -> CamGrad<T> {
    let zero = T::zero();
    let two = T::c(2.0);
    let half = T::c(0.5);
    let f = forward_one(g, i, cc, false);
    let mut cg = CamGrad::default();
    if !f.proj.visible() {
        return cg;
    }
    let z = f.mean_c[2];
    let mu = [g.means[3 * i], g.means[3 * i + 1], g.means[3 * i + 2]];
    let mut g_mu = [zero; 3];

    // Colour from SH.
    let k = g.num_coeffs();
    let g_dir = sh_to_color_backward(
        g.sh_degree,
        &g.sh[i * k * 3..(i + 1) * k * 3],
        f.dir,
        sg.color,
        out.sh,
    );
    for a in 0..3 {
        g_mu[a] = g_mu[a] + g_dir[a];
        cg.campos[a] = cg.campos[a] - g_dir[a];
    }

    // Opacity and compensation.
    let (g_opac, g_comp) = match cc.mode {
        RasterizeMode::Classic => (sg.opacity_eff, zero),
        RasterizeMode::Antialiased => (
            sg.opacity_eff * f.proj.compensation,
            sg.opacity_eff * f.opacity,
        ),
    };
    *out.opacity_logit = g_opac * f.opacity * (T::one() - f.opacity);

    let [a0, b0, c0] = f.cov2;
    let a = a0 + cc.eps2d;
    let c = c0 + cc.eps2d;
    let det = f.det;
    let (mut g_a0, mut g_b0, mut g_c0) = (zero, zero, zero);
    let comp = f.proj.compensation;
    if cc.mode == RasterizeMode::Antialiased && comp > zero {
        let r = f.det_orig / det;
        let g_r = g_comp * half / comp;
        g_a0 = g_a0 + g_r * (c0 - r * c) / det;
        g_c0 = g_c0 + g_r * (a0 - r * a) / det;
        g_b0 = g_b0 + g_r * (-two * b0 * (T::one() - r)) / det;
    }
    // Conic = inverse of the blurred covariance: dL/dX = -Y G_Y Y.
    let [ya, yb, yc] = f.proj.conic;
    let gy = [
        [sg.conic[0], half * sg.conic[1]],
        [half * sg.conic[1], sg.conic[2]],
    ];
    let ym = [[ya, yb], [yb, yc]];
    let t = mat22_mul(&mat22_mul(&ym, &gy), &ym);
    g_a0 = g_a0 - t[0][0];
    g_c0 = g_c0 - t[1][1];
    g_b0 = g_b0 - (t[0][1] + t[1][0]);

    // cov2d = J Σc Jᵀ.
    let g2 = [[g_a0, half * g_b0], [half * g_b0, g_c0]];
    let js = mat23_mul33(&f.j, &f.cov_c);
    let (g_j, g_covc) = cov2d_backward(&g2, &f.j, &js, two, zero);

    // mean2d = ((fx x + cx z)/z, (fy y + cy z)/z).
    let (mut g_x, mut g_y, mut g_z) = (zero, zero, sg.depth);
    let [mx, my] = f.proj.mean2d;
    g_x = g_x + sg.mean2d[0] * cc.fx / z;
    g_z = g_z + sg.mean2d[0] * (cc.cx - mx) / z;
    g_y = g_y + sg.mean2d[1] * cc.fy / z;
    g_z = g_z + sg.mean2d[1] * (cc.cy - my) / z;

    // Jacobian entries.
    let z2 = z * z;
    let z3 = z2 * z;
    let tx = z * f.tx_lim[0];
    let ty = z * f.tx_lim[1];
    g_z = g_z - g_j[0][0] * cc.fx / z2 + g_j[0][2] * two * cc.fx * tx / z3 - g_j[1][1] * cc.fy / z2
        + g_j[1][2] * two * cc.fy * ty / z3;
    let g_tx = -g_j[0][2] * cc.fx / z2;
    let g_ty = -g_j[1][2] * cc.fy / z2;
    if f.tx_clamped[0] {
        g_z = g_z + g_tx * f.tx_lim[0];
    } else {
        g_x = g_x + g_tx;
    }
    if f.tx_clamped[1] {
        g_z = g_z + g_ty * f.tx_lim[1];
    } else {
        g_y = g_y + g_ty;
    }

    // μc = R μ + t, Σc = R Σ Rᵀ.
    let g_mc = [g_x, g_y, g_z];
    let rt = transpose3(&cc.rot);
    let gm = matvec3(&rt, &g_mc);
    for a in 0..3 {
        g_mu[a] = g_mu[a] + gm[a];
        cg.trans[a] = g_mc[a];
        for b in 0..3 {
            cg.rot[a][b] = g_mc[a] * mu[b];
        }
    }
    let g_cov3 = matmul3(&matmul3(&rt, &g_covc), &cc.rot);
    let rs = matmul3(&matmul3(&g_covc, &cc.rot), &f.cov3);
    for a in 0..3 {
        for b in 0..3 {
            cg.rot[a][b] = cg.rot[a][b] + two * rs[a][b];
        }
    }

    // Σ = M Mᵀ, M = R diag(s).
    let g_m = matmul3(&g_cov3, &f.m);
    let (g_rot, g_s) = scaled_rotation_backward(&g_m, &f.rot, &f.scale, two, zero);
    for b in 0..3 {
        out.log_scales[b] = g_s[b] * f.scale[b];
    }

    // R(q̂) and the normalisation of q.
    let gq = quat::rotmat_unit_wxyz_backward(f.qn, &g_rot, two);
    let dotq = gq[0] * f.qn[0] + gq[1] * f.qn[1] + gq[2] * f.qn[2] + gq[3] * f.qn[3];
    for a in 0..4 {
        out.quats[a] = (gq[a] - f.qn[a] * dotq) / f.qnorm;
    }
    out.means.copy_from_slice(&g_mu);
    cg
}

/// The backward of `cov2d = J Σc Jᵀ`: `(d/dJ, d/dΣc)` from `g2 = d/d cov2d` (symmetric),
/// `js = J Σc`, for scalars or lanes (`lanes::backward_group` shares it, in the same order).
#[inline(always)]
#[allow(clippy::type_complexity)]
pub(crate) fn cov2d_backward<S: Copy + std::ops::Add<Output = S> + std::ops::Mul<Output = S>>(
    g2: &[[S; 2]; 2],
    j: &[[S; 3]; 2],
    js: &[[S; 3]; 2],
    two: S,
    zero: S,
) -> ([[S; 3]; 2], [[S; 3]; 3]) {
    let mut g_j = [[zero; 3]; 2];
    for r in 0..2 {
        for col in 0..3 {
            g_j[r][col] = two * (g2[r][0] * js[0][col] + g2[r][1] * js[1][col]);
        }
    }
    let mut g_covc = [[zero; 3]; 3];
    for p in 0..3 {
        for q in 0..3 {
            let mut s = zero;
            for r in 0..2 {
                for u in 0..2 {
                    s = s + j[r][p] * g2[r][u] * j[u][q];
                }
            }
            g_covc[p][q] = s;
        }
    }
    (g_j, g_covc)
}

/// The backward of `M = R diag(s)` through `Σ = M Mᵀ`: `(d/dR, d/ds)` from `g_m = d/dΣ M`
/// (`d/dM = 2 g_m`), for scalars or lanes (same order, same bits).
#[inline(always)]
pub(crate) fn scaled_rotation_backward<
    S: Copy + std::ops::Add<Output = S> + std::ops::Mul<Output = S>,
>(
    g_m: &[[S; 3]; 3],
    rot: &[[S; 3]; 3],
    scale: &[S; 3],
    two: S,
    zero: S,
) -> ([[S; 3]; 3], [S; 3]) {
    let mut g_rot = [[zero; 3]; 3];
    let mut g_s = [zero; 3];
    for a in 0..3 {
        for b in 0..3 {
            let gmab = two * g_m[a][b];
            g_rot[a][b] = gmab * scale[b];
            g_s[b] = g_s[b] + gmab * rot[a][b];
        }
    }
    (g_rot, g_s)
}

/// `a b` for 2x2 matrices of scalars or lanes (`lanes::backward_group` shares it).
#[inline(always)]
pub(crate) fn mat22_mul<S: Copy + std::ops::Add<Output = S> + std::ops::Mul<Output = S>>(
    a: &[[S; 2]; 2],
    b: &[[S; 2]; 2],
) -> [[S; 2]; 2] {
    [
        [
            a[0][0] * b[0][0] + a[0][1] * b[1][0],
            a[0][0] * b[0][1] + a[0][1] * b[1][1],
        ],
        [
            a[1][0] * b[0][0] + a[1][1] * b[1][0],
            a[1][0] * b[0][1] + a[1][1] * b[1][1],
        ],
    ]
}

/// Assembles `d loss / d cam_from_world` (all 16 entries independent, campos = inverse(V)[:3,3])
/// from the summed per-Gaussian camera gradients.
pub(crate) fn viewmat_grad<T: Real>(cc: &CamCtx<T>, cg: &CamGrad<T>) -> Mat4<T> {
    let mut g = [[T::zero(); 4]; 4];
    for a in 0..3 {
        for b in 0..3 {
            g[a][b] = cg.rot[a][b];
        }
        g[a][3] = cg.trans[a];
    }
    // campos_k = Vinv[k][3]; dVinv = -Vinv dV Vinv.
    for a in 0..4 {
        let mut s = T::zero();
        for k in 0..3 {
            s = s + cg.campos[k] * cc.inv[k][a];
        }
        for b in 0..4 {
            g[a][b] = g[a][b] - s * cc.inv[b][3];
        }
    }
    g
}

/// `d loss / d xi` at xi = 0 for `V(xi) = (I + xi^) V`, xi = (t, omega): the tracking Jacobian.
pub fn xi_left_from_viewmat_grad<T: Real>(view: &Mat4<T>, g: &Mat4<T>) -> [T; 6] {
    let mut m = [[T::zero(); 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            let mut s = T::zero();
            for k in 0..4 {
                s = s + g[i][k] * view[j][k];
            }
            m[i][j] = s;
        }
    }
    [
        m[0][3],
        m[1][3],
        m[2][3],
        m[2][1] - m[1][2],
        m[0][2] - m[2][0],
        m[1][0] - m[0][1],
    ]
}
