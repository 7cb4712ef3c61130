//! The appearance that minimises the L2 part of the paper's `L_phys-render` for fixed geometry:
//! the degree-0 colours of every Gaussian (static and dynamic) such that the frames rendered
//! through the rasterizer and the formation model match the recorded ones,
//! `min_c sum_i || t_i ⊙ (R_i c) + B_i - I_i ||^2` with `t_i = exp(-beta_D D_i)` and
//! `B_i = B_inf (1 - exp(-beta_B D_i))` at the frame's own depth `D_i`.
//!
//! Why: a Gaussian coloured with its own pixel's restored value renders a *blend* of that value
//! and its neighbours' (every splat covers more than its pixel, and fused Gaussians sit off the
//! pixel grid), so the re-rendering is a blurred copy. A trained Gaussian head learns to
//! pre-compensate (it is trained on this very loss); this module computes that ideal for the
//! oracle, to check the geometry, partition, fusion, rasterizer and water exactly.
//!
//! For fixed geometry the rendered colour is linear in the colours, `rgb_p = sum_g w_pg c_g`
//! (`w_pg = alpha_g T_g`, clamped colours aside), so the problem is a box-constrained linear
//! least squares. Each frame is rendered once and its compositing weights read out; then
//! majorise-minimise steps with the Hessian's row sums as the diagonal,
//! `D_g = sum_p t_p^2 w_pg a_p` (`a_p = sum_g w_pg`, the rendered alpha): `D - H` is diagonally
//! dominant, so the step `c -= grad / D`, projected on `[0, 1]`, never raises the loss (de
//! Pierro's / SART's argument); Nesterov's momentum (FISTA) speeds it up.
//!
//! The static set must also stand on its own: novel views and the static scene render it
//! without any frame's dynamic set, and where a frame's own Gaussians cover static ones (the
//! oracle's silhouettes and the rims of moving objects) the recorded frames say nothing of
//! those static colours. [`FitOrder::Combined`] (the default) adds, per frame, the static set
//! alone against the frame's static pixels to the objective. What it does not do: move, resize
//! or re-weight any Gaussian, or touch higher SH bands (degree-0 sets only).

use crate::gaussian::GaussianSet;
use crate::scene4d::Scene4D;
use crate::{Result, SceneError};
use nemosplat_medium::{Medium, DEFAULT_T_MIN};
use nemosplat_splat::sh::SH_C0;
use nemosplat_splat::{render, RenderSettings};

/// What a frame's fit compares with.
#[derive(Clone, Debug)]
pub struct FitTarget<'a> {
    /// `[H, W, 3]` the recorded frame in [0, 1].
    pub observed: &'a [f32],
    /// `[H, W]` the depth at which the water acts (the frame's own, not the rendered one, which
    /// keeps the problem linear).
    pub depth: &'a [f32],
    pub medium: &'a Medium,
    /// `[H, W]`: the pixels where the static scene itself is seen (no moving object in front of
    /// it or blended into it), which [`FitOrder::StaticFirst`] and [`FitOrder::Combined`] fit
    /// the static set alone to; `None`: the frame has no static-only term.
    pub static_pixels: Option<&'a [bool]>,
}

/// Where the fit measures its residuals.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FitSpace {
    /// In the recorded frames `I` (the L2 term of `L_phys-render`; the 8-bit noise is there), so
    /// a channel counts with `t^2`: murky views barely constrain a colour.
    Observed,
    /// In the restored radiance `J = (I - B) / max(t, t_min)` (`t_min` of `nemosplat_medium`):
    /// every channel whose transmission passes the clamp counts alike, as the clean image is
    /// judged; below the clamp the residual is the observed one over `t_min` (continuous there).
    Restored,
}

/// Which colours are fitted to what, in which order.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum FitOrder {
    /// Every colour at once against the frames rendered as recorded (static set and the frame's
    /// dynamic set). Where a frame's own Gaussians cover static ones (silhouettes, the rims of
    /// moving objects), those static colours are seen by no frame and keep their start value.
    Joint,
    /// First the static set alone against every frame's static pixels (so that it stands on its
    /// own, as the static scene and novel views render it), then the dynamic sets with the
    /// static colours fixed.
    StaticFirst,
    /// Both objectives at once, every colour free: the frames as recorded plus the static set
    /// alone against the frames' static pixels.
    #[default]
    Combined,
}

/// Settings of [`fit_colours`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FitConfig {
    /// Majorise-minimise steps (each a sparse product with the frames' compositing weights).
    pub iterations: usize,
    /// Step length in units of the majoriser's: 1 is the step the momentum schedule's
    /// convergence proof assumes (without momentum it never raises the loss); must lie in
    /// (0, 2).
    pub relaxation: f32,
    pub space: FitSpace,
    #[serde(default)]
    pub order: FitOrder,
    /// Weight of the static-only term against the recorded frames in [`FitOrder::Combined`]
    /// (> 0): above 1 the static set leans towards standing alone (novel views), below towards
    /// the frames as recorded.
    #[serde(default = "one")]
    pub static_weight: f32,
}

fn one() -> f32 {
    1.0
}

impl Default for FitConfig {
    fn default() -> Self {
        FitConfig {
            iterations: 30,
            relaxation: 1.0,
            space: FitSpace::Restored,
            order: FitOrder::default(),
            static_weight: 1.0,
        }
    }
}

/// The RMS residual per step.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct FitReport {
    /// The RMS residual (in the fit's [`FitSpace`]) over every pixel and channel, at each step's
    /// extrapolated point and, last, at the result; with [`FitOrder::Combined`] over both terms
    /// (the static-only one weighted).
    pub rms: Vec<f64>,
    /// The same for the static-only stage of [`FitOrder::StaticFirst`] (over the static
    /// pixels; empty otherwise).
    pub static_rms: Vec<f64>,
}

/// Colours of a degree-0 set, `[N, 3]` (the activated SH DC term).
fn colours_of(set: &GaussianSet) -> Result<Vec<f32>> {
    if set.sh_degree != 0 {
        return Err(SceneError::Invalid(format!(
            "the colour fit takes degree-0 Gaussians, got SH degree {}",
            set.sh_degree
        )));
    }
    Ok(set
        .harmonics
        .iter()
        .map(|&h| (SH_C0 * f64::from(h) + 0.5) as f32)
        .collect())
}

fn set_colours(set: &mut GaussianSet, c: &[f32]) {
    for (h, &v) in set.harmonics.iter_mut().zip(c) {
        *h = ((f64::from(v) - 0.5) / SH_C0) as f32;
    }
}

/// Per frame: transmission `t` and additive backscatter `B`, `[H, W, 3]`.
fn water_terms(tg: &FitTarget<'_>, n: usize) -> Result<(Vec<f32>, Vec<f32>)> {
    tg.medium.validate()?;
    crate::check_len("fit target observed [H,W,3]", tg.observed.len(), 3 * n)?;
    crate::check_len("fit target depth [H,W]", tg.depth.len(), n)?;
    crate::check_len("fit target medium [H,W,3]", tg.medium.beta_d.len(), 3 * n)?;
    if let Some(k) = tg.observed.iter().position(|v| !v.is_finite()) {
        return Err(SceneError::Invalid(format!(
            "colour fit: the observed frame holds {} at value {k}",
            tg.observed[k]
        )));
    }
    if let Some(p) = tg.depth.iter().position(|v| !v.is_finite()) {
        return Err(SceneError::Invalid(format!(
            "colour fit: the depth holds {} at pixel {p}",
            tg.depth[p]
        )));
    }
    let mut t = vec![0f32; 3 * n];
    let mut b = vec![0f32; 3 * n];
    for p in 0..n {
        let d = tg.depth[p];
        for c in 0..3 {
            let k = 3 * p + c;
            t[k] = (-tg.medium.beta_d[k] * d).exp();
            b[k] = tg.medium.b_inf[c] * (1.0 - (-tg.medium.beta_b[k] * d).exp());
        }
    }
    Ok((t, b))
}

/// One frame's linear system: `I_p ≈ t_p ⊙ sum_k w_k x[col_k] + B_p` over its pixels.
struct FrameSystem {
    /// CSR over pixels, `[H * W + 1]`.
    offsets: Vec<usize>,
    /// Index into the global colour vector (static set first, then each frame's dynamic set).
    cols: Vec<u32>,
    weights: Vec<f32>,
    /// `[H, W, 3]`: the residual is `scale ⊙ rgb - target` (`t` and `I - B` in observed space).
    scale: Vec<f32>,
    target: Vec<f32>,
}

impl FrameSystem {
    /// Adds `t ⊙ residual` pushed back through the weights to `grad`; returns the squared
    /// residual summed over the frame.
    fn gradient(&self, x: &[f32], grad: &mut [f32]) -> f64 {
        let mut se = 0f64;
        for p in 0..self.offsets.len() - 1 {
            let (a, b) = (self.offsets[p], self.offsets[p + 1]);
            let mut rgb = [0f32; 3];
            for k in a..b {
                let col = 3 * self.cols[k] as usize;
                for c in 0..3 {
                    rgb[c] += self.weights[k] * x[col + c];
                }
            }
            let mut g = [0f32; 3];
            for c in 0..3 {
                let t = self.scale[3 * p + c];
                let res = t * rgb[c] - self.target[3 * p + c];
                se += f64::from(res) * f64::from(res);
                g[c] = t * res;
            }
            for k in a..b {
                let col = 3 * self.cols[k] as usize;
                for c in 0..3 {
                    grad[col + c] += self.weights[k] * g[c];
                }
            }
        }
        se
    }

    /// Adds the Hessian's row sums `sum_p t^2 w a_p` (`a_p = sum_k w_k`, the pixel's alpha).
    fn majoriser(&self, d: &mut [f32]) {
        for p in 0..self.offsets.len() - 1 {
            let (a, b) = (self.offsets[p], self.offsets[p + 1]);
            let alpha: f32 = self.weights[a..b].iter().sum();
            for k in a..b {
                let col = 3 * self.cols[k] as usize;
                for c in 0..3 {
                    let t = self.scale[3 * p + c];
                    d[col + c] += self.weights[k] * t * t * alpha;
                }
            }
        }
    }
}

/// Sums `f(frame, buffer)` over frames into one buffer of `len` values, frames in parallel.
fn sum_over_frames<F>(systems: &[FrameSystem], len: usize, f: F) -> (Vec<f32>, f64)
where
    F: Fn(&FrameSystem, &mut [f32]) -> f64 + Sync,
{
    use rayon::prelude::*;
    systems
        .par_iter()
        .fold(
            || (vec![0f32; len], 0f64),
            |(mut buf, acc), sys| {
                let v = f(sys, &mut buf);
                (buf, acc + v)
            },
        )
        .reduce(
            || (vec![0f32; len], 0f64),
            |(mut a, x), (b, y)| {
                for (a, b) in a.iter_mut().zip(&b) {
                    *a += b;
                }
                (a, x + y)
            },
        )
}

/// Fits the colours of `scene` (static set and every dynamic set) to `targets` (one per frame,
/// in frame order) for the rasterizer's default settings; returns the residual history.
///
/// Each frame is rendered once for its compositing weights (`Render::composite_weights`); the
/// steps then run on those sparse maps (for fixed geometry they are exactly the renderer's
/// linear map from colours to pixels), so a step costs a fraction of a rendering.
pub fn fit_colours(
    scene: &mut Scene4D,
    targets: &[FitTarget<'_>],
    cfg: &FitConfig,
) -> Result<FitReport> {
    let nf = scene.frames.len();
    if targets.len() != nf || scene.dynamic.len() != nf {
        return Err(SceneError::Invalid(format!(
            "colour fit: {} targets and {} dynamic sets for {nf} frames",
            targets.len(),
            scene.dynamic.len()
        )));
    }
    if !(cfg.relaxation > 0.0 && cfg.relaxation < 2.0) {
        return Err(SceneError::Invalid(format!(
            "colour fit relaxation {} is outside (0, 2)",
            cfg.relaxation
        )));
    }
    if !(cfg.static_weight > 0.0 && cfg.static_weight.is_finite()) {
        return Err(SceneError::Invalid(format!(
            "colour fit static weight {} is not a positive number",
            cfg.static_weight
        )));
    }
    let settings = RenderSettings::<f32>::default();
    let ns = scene.static_set().len();
    // The global colour vector: static set, then each frame's dynamic set.
    let mut x = colours_of(scene.static_set())?;
    let mut dyn_start = Vec::with_capacity(nf);
    for d in &scene.dynamic {
        dyn_start.push(x.len() / 3);
        x.extend(colours_of(d)?);
    }
    let mut water = Vec::with_capacity(nf);
    for (i, frame) in scene.frames.iter().enumerate() {
        let n = frame.camera.width * frame.camera.height;
        water.push(water_terms(&targets[i], n)?);
        if let Some(m) = targets[i].static_pixels {
            crate::check_len("fit target static pixels [H,W]", m.len(), n)?;
        }
    }
    let system = |set: &GaussianSet, i: usize, cols: &dyn Fn(u32) -> u32, keep: Option<&[bool]>| {
        let frame = &scene.frames[i];
        let (t, b) = &water[i];
        let r = render(&set.to_splat(), &frame.camera, &settings)?;
        let cw = r.composite_weights();
        let mut target: Vec<f32> = targets[i]
            .observed
            .iter()
            .zip(b)
            .map(|(&o, &b)| o - b)
            .collect();
        let mut scale = t.clone();
        if cfg.space == FitSpace::Restored {
            for (a, y) in scale.iter_mut().zip(target.iter_mut()) {
                let d = a.max(DEFAULT_T_MIN);
                *a /= d;
                *y /= d;
            }
        }
        // A pixel left out weighs nothing: no residual, gradient or majoriser term; a kept one
        // of the static-only term weighs `static_weight` (its residual scaled by the root).
        if let Some(keep) = keep {
            let r = cfg.static_weight.sqrt();
            for (p, &k) in keep.iter().enumerate() {
                let f = if k { r } else { 0.0 };
                for v in scale[3 * p..3 * p + 3]
                    .iter_mut()
                    .chain(&mut target[3 * p..3 * p + 3])
                {
                    *v *= f;
                }
            }
        }
        Ok::<_, SceneError>(FrameSystem {
            offsets: cw.offsets,
            cols: cw.ids.iter().map(|&g| cols(g)).collect(),
            weights: cw.weights,
            scale,
            target,
        })
    };
    let mut report = FitReport::default();
    let mut frozen = 0;
    if cfg.order == FitOrder::StaticFirst && ns > 0 {
        let systems = (0..nf)
            .filter_map(|i| {
                targets[i]
                    .static_pixels
                    .map(|m| system(scene.static_set(), i, &|g| g, Some(m)))
            })
            .collect::<Result<Vec<_>>>()?;
        // Without any static pixels there is nothing to fit first (and nothing to freeze).
        if !systems.is_empty() {
            let mut xs = x[..3 * ns].to_vec();
            report.static_rms = solve(&systems, &mut xs, 0, cfg);
            x[..3 * ns].copy_from_slice(&xs);
            frozen = 3 * ns;
        }
    }
    let mut systems = Vec::with_capacity(2 * nf);
    if cfg.order == FitOrder::Combined && ns > 0 {
        for (i, tg) in targets.iter().enumerate() {
            if let Some(m) = tg.static_pixels {
                systems.push(system(scene.static_set(), i, &|g| g, Some(m))?);
            }
        }
    }
    for i in 0..nf {
        let mut set = scene.static_set().clone();
        set.extend(&scene.dynamic[i])?;
        let start = dyn_start[i] as u32;
        let n_static = ns as u32;
        let cols = move |g: u32| {
            if g < n_static {
                g
            } else {
                start + g - n_static
            }
        };
        systems.push(system(&set, i, &cols, None)?);
    }
    report.rms = solve(&systems, &mut x, frozen, cfg);
    tracing::info!(
        steps = cfg.iterations,
        rms_before = report.rms.first().copied().unwrap_or(f64::NAN),
        rms_after = report.rms.last().copied().unwrap_or(f64::NAN),
        "colour fit: residual over the frames"
    );
    scene.update_static(|set| set_colours(set, &x[..3 * ns]));
    for (i, set) in scene.dynamic.iter_mut().enumerate() {
        let a = 3 * dyn_start[i];
        set_colours(set, &x[a..a + set.harmonics.len()]);
    }
    Ok(report)
}

/// Majorise-minimise steps with FISTA momentum on `x` (values before `frozen` stay fixed);
/// returns the RMS residual at each step's extrapolated point and, last, at the result.
fn solve(systems: &[FrameSystem], x: &mut Vec<f32>, frozen: usize, cfg: &FitConfig) -> Vec<f64> {
    let len = x.len();
    let (d, _) = sum_over_frames(systems, len, |s, buf| {
        s.majoriser(buf);
        0.0
    });
    let n_values: usize = systems
        .iter()
        .map(|s| s.scale.iter().filter(|&&v| v != 0.0).count())
        .sum();
    let rms = |se: f64| (se / n_values.max(1) as f64).sqrt();
    // Nesterov's momentum on the majorise-minimise step (FISTA's schedule): the plain step
    // crawls where many Gaussians overlap.
    let mut out = Vec::with_capacity(cfg.iterations + 1);
    let mut prev = x.clone();
    let mut momentum_t = 1f64;
    for it in 0..cfg.iterations {
        let t_next = 0.5 * (1.0 + (1.0 + 4.0 * momentum_t * momentum_t).sqrt());
        let beta = ((momentum_t - 1.0) / t_next) as f32;
        momentum_t = t_next;
        let y: Vec<f32> = x
            .iter()
            .zip(&prev)
            .enumerate()
            .map(|(k, (&c, &p))| {
                if k < frozen {
                    c
                } else {
                    (c + beta * (c - p)).clamp(1e-4, 1.0)
                }
            })
            .collect();
        let (g, se) = sum_over_frames(systems, len, |s, buf| s.gradient(&y, buf));
        out.push(rms(se));
        tracing::debug!(step = it, rms = rms(se), "colour fit");
        std::mem::swap(x, &mut prev);
        for k in 0..len {
            // A colour no pixel sees (d = 0) stays; colours stay strictly positive so that the
            // rasterizer's clamp at 0 never cuts the gradient.
            x[k] = if k >= frozen && d[k] > 1e-12 {
                (y[k] - cfg.relaxation * g[k] / d[k]).clamp(1e-4, 1.0)
            } else {
                y[k]
            };
        }
    }
    let (_, se) = sum_over_frames(systems, len, |s, buf| s.gradient(x, buf));
    out.push(rms(se));
    out
}
