//! The public rendering API: [`render`] (forward) and [`render_backward`] (vector-Jacobian product),
//! gsplat 1.5.3 `rasterization(..., render_mode="RGB+D")` semantics.

use crate::camera::Camera;
use crate::error::{Result, SplatError};
use crate::gaussians::Gaussians;
use crate::project::{
    params_chunk, project_all, viewmat_grad, xi_left_from_viewmat_grad, CamCtx, CamGrad, ChunkOut,
    ParamKernel, Projected, RasterizeMode, ScreenGrad,
};
use crate::raster::{
    backward_rows, bin_tiles, meeting_tiles, merge_rows, rasterize_forward, rasterize_tiles,
    touched_tiles, RasterOut, TileBins,
};
use crate::scalar::{Mat4, Real};
use rayon::prelude::*;
use std::time::Instant;

/// gsplat's default tile size.
pub const DEFAULT_TILE_SIZE: usize = 16;

/// Rasterization settings.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderSettings<T> {
    pub mode: RasterizeMode,
    /// RGB added with weight T_final (differentiable).
    pub background: [T; 3],
    /// Low-pass added to the 2D covariance diagonal (gsplat: 0.3).
    pub eps2d: T,
    /// Gaussians with both radii <= this are culled (gsplat: 0).
    pub radius_clip: T,
    /// Square tile size in pixels; it changes no pixel value, only speed.
    pub tile_size: usize,
}

impl<T: Real> Default for RenderSettings<T> {
    fn default() -> Self {
        RenderSettings {
            mode: RasterizeMode::Classic,
            background: [T::zero(); 3],
            eps2d: T::c(0.3),
            radius_clip: T::zero(),
            tile_size: DEFAULT_TILE_SIZE,
        }
    }
}

impl<T: Real> RenderSettings<T> {
    fn validate(&self) -> Result<()> {
        if self.tile_size == 0 || self.tile_size > 256 {
            return Err(SplatError::Camera(format!(
                "tile size {} is outside 1..=256",
                self.tile_size
            )));
        }
        if self.background.iter().any(|v| !v.is_finite()) || !self.eps2d.is_finite() {
            return Err(SplatError::NonFinite {
                what: "background or eps2d".into(),
                index: 0,
            });
        }
        Ok(())
    }
}

/// Wall-clock milliseconds of the phases of one [`render`] call.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RenderTimings {
    pub validate_ms: f64,
    pub project_ms: f64,
    pub bin_ms: f64,
    pub raster_ms: f64,
    pub compose_ms: f64,
}

/// Result of [`render`]: its [`Images`] (read through `Deref`: `r.rgb`) plus what the backward
/// pass needs.
#[derive(Clone, Debug)]
pub struct Render<T: Real> {
    pub images: Images<T>,
    /// `[N]`: per-Gaussian projection results.
    pub projected: Vec<Projected<T>>,
    /// Wall time of each phase.
    pub timings: RenderTimings,
    pub(crate) bins: TileBins<T>,
    pub(crate) raster: RasterOut<T>,
}

impl<T: Real> std::ops::Deref for Render<T> {
    type Target = Images<T>;
    fn deref(&self) -> &Images<T> {
        &self.images
    }
}

impl<T: Real> Render<T> {
    /// Number of Gaussians that passed culling.
    pub fn num_visible(&self) -> usize {
        self.bins.splats.len()
    }
    /// Number of (tile, Gaussian) intersections.
    pub fn num_intersections(&self) -> usize {
        self.bins.num_intersections()
    }
    /// `[H, W]` final transmittance.
    pub fn transmittance(&self) -> &[T] {
        &self.raster.t_final
    }
}

/// Renders RGB, alpha, accumulated and expected depth of `gaussians` seen by `camera`.
pub fn render<T: Real>(
    gaussians: &Gaussians<T>,
    camera: &Camera<T>,
    settings: &RenderSettings<T>,
) -> Result<Render<T>> {
    render_layers(&[gaussians], camera, settings)
}

/// `gaussians` projected for `camera` (`[N]`, culled ones included), to render once or more
/// with [`render_projected`]: a scene's static set projected once serves both the render of the
/// static set and that of the static set with a frame's dynamic set.
pub fn project<T: Real>(
    gaussians: &Gaussians<T>,
    camera: &Camera<T>,
    settings: &RenderSettings<T>,
) -> Result<Vec<Projected<T>>> {
    gaussians.validate()?;
    settings.validate()?;
    let cc = CamCtx::new(camera, settings.eps2d, settings.radius_clip, settings.mode)?;
    Ok(project_all(gaussians, &cc))
}

/// Renders the union of `layers`, the Gaussians of layer 0 first, then those of layer 1, ...:
/// the same bits as [`render`] of one set holding them in that order (depth ties break by that
/// index), without building that set (a 1.1 M-Gaussian static set is ~380 MB to copy). The
/// layers may differ in SH degree.
pub fn render_layers<T: Real>(
    layers: &[&Gaussians<T>],
    camera: &Camera<T>,
    settings: &RenderSettings<T>,
) -> Result<Render<T>> {
    let t_start = std::time::Instant::now();
    let mut projected = Vec::with_capacity(layers.iter().map(|g| g.len()).sum());
    for g in layers {
        projected.extend(project(g, camera, settings)?);
    }
    let project_ms = t_start.elapsed().as_secs_f64() * 1e3;
    let mut r = render_projected(projected, camera, settings)?;
    // Validation happened inside `project`, counted with it.
    r.timings.project_ms = project_ms;
    Ok(r)
}

/// Renders Gaussians already projected for `camera` by [`project`] with the same `settings`
/// (concatenated layers render as one set in that order).
pub fn render_projected<T: Real>(
    projected: Vec<Projected<T>>,
    camera: &Camera<T>,
    settings: &RenderSettings<T>,
) -> Result<Render<T>> {
    let t_start = std::time::Instant::now();
    settings.validate()?;
    camera.validate()?;
    let t0 = std::time::Instant::now();
    let t1 = t0;
    let (w, h) = (camera.width, camera.height);
    let bins = bin_tiles(&projected, w, h, settings.tile_size);
    let t2 = std::time::Instant::now();
    let raster = rasterize_forward(&bins, w, h);
    let t3 = std::time::Instant::now();
    let images = Images::compose(&raster, settings.background, w, h);
    let ms = |a: std::time::Instant, b: std::time::Instant| (b - a).as_secs_f64() * 1e3;
    let timings = RenderTimings {
        validate_ms: ms(t_start, t0),
        project_ms: ms(t0, t1),
        bin_ms: ms(t1, t2),
        raster_ms: ms(t2, t3),
        compose_ms: ms(t3, std::time::Instant::now()),
    };
    Ok(Render {
        images,
        projected,
        timings,
        bins,
        raster,
    })
}

/// The images of a render, `[H, W]` row-major ([`render_with_overlay`] returns them alone).
#[derive(Clone, Debug)]
pub struct Images<T> {
    pub width: usize,
    pub height: usize,
    /// `[H, W, 3]`: sum_i c_i alpha_i T_i + T_final * background.
    pub rgb: Vec<T>,
    /// `[H, W]`: 1 - T_final.
    pub alpha: Vec<T>,
    /// `[H, W]`: sum_i z_i alpha_i T_i (accumulated camera z, background 0).
    pub depth: Vec<T>,
    /// `[H, W]`: depth / max(alpha, 1e-10).
    pub depth_expected: Vec<T>,
    /// `[H, W]`: median depth, the camera z of the Gaussian at which the transmittance first
    /// reaches 0.5 (0 where the alpha stays below one half). Unlike the expected depth it never
    /// lies between two surfaces at a silhouette. Forward only: no gradient flows through it.
    pub depth_median: Vec<T>,
    /// `[H, W]`: number of Gaussians composited at each pixel.
    pub n_contrib: Vec<u32>,
}

impl<T: Real> Images<T> {
    /// The background added with weight `T_final`, alpha, and the depths, from the kernels'
    /// per-pixel sums.
    fn compose(raster: &RasterOut<T>, bg: [T; 3], w: usize, h: usize) -> Images<T> {
        let n = w * h;
        let mut rgb = vec![T::zero(); 3 * n];
        let mut alpha = vec![T::zero(); n];
        let mut depth = vec![T::zero(); n];
        let mut depth_expected = vec![T::zero(); n];
        rgb.par_chunks_mut(3)
            .zip(alpha.par_iter_mut())
            .zip(depth.par_iter_mut())
            .zip(depth_expected.par_iter_mut())
            .enumerate()
            .with_min_len(4096)
            .for_each(|(p, (((c, a), d), e))| {
                let acc = raster.color[p];
                let tf = raster.t_final[p];
                for k in 0..3 {
                    c[k] = acc[k] + tf * bg[k];
                }
                *a = T::one() - tf;
                *d = acc[3];
                *e = acc[3] / (*a).max(T::c(1e-10));
            });
        Images {
            width: w,
            height: h,
            rgb,
            alpha,
            depth,
            depth_expected,
            depth_median: raster.median.clone(),
            n_contrib: raster.n_contrib.clone(),
        }
    }
}

/// Renders `base` (projected by [`project`]) and the images of `base` followed by `extra` (the
/// union in that index order), the same bits as [`render_projected`] of the concatenation: a
/// tile that no visible splat of `extra` touches has the same list in both, so only the tiles
/// `extra` touches are binned and composited again, with the splats that meet them. A scene's
/// static set and one frame's small dynamic set re-rasterize a fraction of the frame.
pub fn render_with_overlay<T: Real>(
    base: Vec<Projected<T>>,
    extra: &[Projected<T>],
    camera: &Camera<T>,
    settings: &RenderSettings<T>,
) -> Result<(Render<T>, Images<T>)> {
    settings.validate()?;
    camera.validate()?;
    let (w, h, ts) = (camera.width, camera.height, settings.tile_size);
    let dirty = touched_tiles(extra, w, h, ts);
    let mut subset = meeting_tiles(&base, &dirty, w, h, ts);
    subset.extend(extra.iter().filter(|p| p.visible()));
    let base = render_projected(base, camera, settings)?;
    let bins = bin_tiles(&subset, w, h, ts);
    let raster = rasterize_tiles(&bins, w, h, base.raster.clone(), Some(&dirty));
    let union = Images::compose(&raster, settings.background, w, h);
    Ok((base, union))
}

impl<T: Real> Render<T> {
    /// Per pixel, the Gaussians this rendering composited and their weights `alpha_i T_i`
    /// (see [`crate::raster::CompositeWeights`]): for fixed geometry the rendered colour is
    /// linear in the Gaussians' colours through these.
    pub fn composite_weights(&self) -> crate::raster::CompositeWeights<T> {
        crate::raster::composite_weights(&self.bins, self.width, self.height)
    }
}

/// Cotangents (d loss / d output) of the rendered images; `None` means zero.
#[derive(Clone, Debug, Default)]
pub struct Cotangents<'a, T> {
    /// `[H, W, 3]`
    pub rgb: Option<&'a [T]>,
    /// `[H, W]`
    pub alpha: Option<&'a [T]>,
    /// `[H, W]` (accumulated depth)
    pub depth: Option<&'a [T]>,
    /// `[H, W]` (expected depth)
    pub depth_expected: Option<&'a [T]>,
}

/// Gradients of the loss with respect to every input, plus the screen-space intermediates.
#[derive(Clone, Debug, Default)]
pub struct Gradients<T> {
    /// `[N, 3]`
    pub means: Vec<T>,
    /// `[N, 4]`, with respect to the unnormalised quaternion.
    pub quats_wxyz: Vec<T>,
    /// `[N, 3]`
    pub log_scales: Vec<T>,
    /// `[N]`
    pub opacity_logits: Vec<T>,
    /// `[N, K, 3]`
    pub sh: Vec<T>,
    /// `[3]`
    pub background: [T; 3],
    /// `[4, 4]`, every entry independent, campos = inverse(V)[:3,3].
    pub cam_from_world: Mat4<T>,
    /// d loss / d xi for V(xi) = (I + xi^) V, xi = (t, omega): the tracking Jacobian.
    pub xi_left: [T; 6],
    /// `[N]` per-Gaussian screen-space gradients (zero for culled Gaussians).
    pub screen: Vec<ScreenGrad<T>>,
    /// Wall time of each phase of [`render_backward`].
    pub timings: BackwardTimings,
}

/// Wall-clock milliseconds of the phases of one [`render_backward`] call: the tiles' reverse
/// sweeps, adding their per-tile gradients up per splat, and the chain rule back to the
/// Gaussians' parameters and the camera.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BackwardTimings {
    pub raster_ms: f64,
    pub merge_ms: f64,
    pub params_ms: f64,
}

fn check_len<T>(what: &str, v: Option<&[T]>, n: usize) -> Result<()> {
    match v {
        Some(v) if v.len() != n => Err(SplatError::shape(what, n, v.len())),
        _ => Ok(()),
    }
}

/// Folds the four image cotangents into (rgb, depth) and alpha per pixel; the expected depth
/// `D / max(A, 1e-10)` is chained through D and A here.
pub(crate) fn fold_cotangents<T: Real>(
    fwd: &Render<T>,
    cot: &Cotangents<'_, T>,
) -> Result<(Vec<[T; 4]>, Vec<T>)> {
    let n = fwd.width * fwd.height;
    check_len("cotangent rgb [H,W,3]", cot.rgb, 3 * n)?;
    check_len("cotangent alpha [H,W]", cot.alpha, n)?;
    check_len("cotangent depth [H,W]", cot.depth, n)?;
    check_len("cotangent depth_expected [H,W]", cot.depth_expected, n)?;
    let mut vc = vec![[T::zero(); 4]; n];
    let mut va = vec![T::zero(); n];
    // Per pixel and independent: parallel without changing any value.
    vc.par_iter_mut()
        .zip(va.par_iter_mut())
        .enumerate()
        .with_min_len(4096)
        .for_each(|(p, (vc, va))| {
            if let Some(r) = cot.rgb {
                vc[0] = r[3 * p];
                vc[1] = r[3 * p + 1];
                vc[2] = r[3 * p + 2];
            }
            if let Some(d) = cot.depth {
                vc[3] = d[p];
            }
            if let Some(a) = cot.alpha {
                *va = a[p];
            }
            if let Some(e) = cot.depth_expected {
                let a = fwd.alpha[p];
                if a >= T::c(1e-10) {
                    vc[3] = vc[3] + e[p] / a;
                    *va = *va - e[p] * fwd.depth[p] / (a * a);
                }
            }
        });
    Ok((vc, va))
}

/// Gaussians per chunk of the parameter backward; fixed so that the camera-gradient sum has the
/// same order for any number of threads.
const PARAM_CHUNK: usize = 512;

/// Maps screen-space gradients to parameter and camera gradients with `kernel` (the tile
/// rasterizer uses the lanes, the reference implementation the scalar reference; same bits).
pub(crate) fn params_backward<T: Real>(
    gaussians: &Gaussians<T>,
    cc: &CamCtx<T>,
    screen: Vec<ScreenGrad<T>>,
    background: [T; 3],
    kernel: ParamKernel,
) -> Gradients<T> {
    let n = gaussians.len();
    let k3 = gaussians.num_coeffs() * 3;
    let mut g = Gradients {
        means: vec![T::zero(); 3 * n],
        quats_wxyz: vec![T::zero(); 4 * n],
        log_scales: vec![T::zero(); 3 * n],
        opacity_logits: vec![T::zero(); n],
        sh: vec![T::zero(); k3 * n],
        background,
        cam_from_world: [[T::zero(); 4]; 4],
        xi_left: [T::zero(); 6],
        screen: Vec::new(),
        timings: BackwardTimings::default(),
    };
    let partials: Vec<CamGrad<T>> = g
        .means
        .par_chunks_mut(3 * PARAM_CHUNK)
        .zip(g.quats_wxyz.par_chunks_mut(4 * PARAM_CHUNK))
        .zip(g.log_scales.par_chunks_mut(3 * PARAM_CHUNK))
        .zip(g.opacity_logits.par_chunks_mut(PARAM_CHUNK))
        .zip(g.sh.par_chunks_mut(k3.max(1) * PARAM_CHUNK))
        .enumerate()
        .map(
            |(ci, ((((means, quats), log_scales), opacity_logits), sh))| {
                let out = ChunkOut {
                    means,
                    quats,
                    log_scales,
                    opacity_logits,
                    sh: if k3 == 0 { &mut [] } else { sh },
                };
                params_chunk(gaussians, cc, &screen, ci * PARAM_CHUNK, out, kernel)
            },
        )
        .collect();
    let mut cam = CamGrad::default();
    for p in &partials {
        cam.add(p);
    }
    g.cam_from_world = viewmat_grad(cc, &cam);
    g.xi_left = xi_left_from_viewmat_grad(&cc.view, &g.cam_from_world);
    g.screen = screen;
    g
}

/// Backward of [`render`]: gradients of `sum(rgb*cot.rgb) + sum(alpha*cot.alpha) + ...`.
pub fn render_backward<T: Real>(
    gaussians: &Gaussians<T>,
    camera: &Camera<T>,
    settings: &RenderSettings<T>,
    fwd: &Render<T>,
    cot: &Cotangents<'_, T>,
) -> Result<Gradients<T>> {
    gaussians.validate()?;
    settings.validate()?;
    if fwd.projected.len() != gaussians.len()
        || fwd.width != camera.width
        || fwd.height != camera.height
    {
        return Err(SplatError::shape(
            "forward pass",
            format!(
                "{} Gaussians at {}x{}",
                gaussians.len(),
                camera.width,
                camera.height
            ),
            format!(
                "{} Gaussians at {}x{}",
                fwd.projected.len(),
                fwd.width,
                fwd.height
            ),
        ));
    }
    let cc = CamCtx::new(camera, settings.eps2d, settings.radius_clip, settings.mode)?;
    let (vc, va) = fold_cotangents(fwd, cot)?;
    let (w, h) = (camera.width, camera.height);
    let t0 = Instant::now();
    let rows = backward_rows(&fwd.bins, &fwd.raster, settings.background, &vc, &va, w, h);
    let t1 = Instant::now();
    let splat_grads = merge_rows(&rows, fwd.bins.splats.len());
    drop(rows);
    let t2 = Instant::now();
    let mut screen = vec![ScreenGrad::default(); gaussians.len()];
    for (vi, sg) in splat_grads.iter().enumerate() {
        let gi = fwd.bins.gauss_of[vi] as usize;
        screen[gi] = ScreenGrad {
            mean2d: sg.mean2d,
            conic: sg.conic,
            depth: sg.z,
            color: sg.col,
            opacity_eff: sg.opac,
        };
    }
    let mut bg = [T::zero(); 3];
    for (p, v) in vc.iter().enumerate() {
        let tf = fwd.raster.t_final[p];
        for k in 0..3 {
            bg[k] = bg[k] + tf * v[k];
        }
    }
    let mut g = params_backward(gaussians, &cc, screen, bg, ParamKernel::Lanes);
    let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
    g.timings = BackwardTimings {
        raster_ms: ms(t0, t1),
        merge_ms: ms(t1, t2),
        params_ms: ms(t2, Instant::now()),
    };
    Ok(g)
}
