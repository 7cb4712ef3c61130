//! Oracle mode: poses, intrinsics, depth, dynamic and water masks and the medium come from a
//! ground-truth sequence instead of the network; everything after the network runs as usual.
//! Per pixel, the Gaussian's colour is the *restored* radiance
//! `J = (I - B_inf (1 - e^{-beta_B D})) / max(e^{-beta_D D}, t_min)` of the recorded frame, its
//! position the unprojected depth (pixel centres), its size the pixel footprint, so the raw
//! channels go through the same voxel fusion and activation as the network's. Then, by default,
//! the colours are refitted to the recorded frames for that geometry (`nemosplat_scene::fit`,
//! the optimum of the rendering loss a trained Gaussian head approaches): own-pixel colours
//! re-render blurred, since every splat covers its neighbours' pixels too. The static set is
//! also fitted alone against each frame's static pixels, so that it stands on its own in
//! novel views (`FitOrder::Combined`).

use crate::assemble::{FusePolicy, SceneAssembler};
use crate::{PipelineError, Result};
use nemosplat_data::{Layer, MaskKind, Sequence};
use nemosplat_medium::{restore, DEFAULT_T_MIN};
use nemosplat_scene::fit::{fit_colours, FitConfig, FitReport, FitTarget};
use nemosplat_scene::gaussian::{raw_channels, GaussianSet};
use nemosplat_scene::partition::{roles, select, PixelRole, DEFAULT_TAU};
use nemosplat_scene::scene4d::{Scene4D, SceneFrame};
use nemosplat_scene::unproject::{unproject, PixelCentre};
use nemosplat_splat::sh::SH_C0;
use serde::{Deserialize, Serialize};

/// Settings of the oracle scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OracleConfig {
    /// Voxel edge of the static fusion, in depth units (m).
    pub voxel_size: f32,
    /// Gaussian standard deviation in pixels of footprint at its depth...
    pub footprint_px: f32,
    /// ...and at least this fraction of the voxel edge (a fused voxel stands for its whole
    /// extent: a smaller Gaussian would alias when seen from farther away).
    pub voxel_sigma: f32,
    pub opacity: f32,
    pub tau: f32,
    /// Pixels whose depth differs from a 4-neighbour's by more than this fraction mix two
    /// surfaces (silhouettes): their Gaussian moves to the nearest surface around them (3x3
    /// minimum) — a thin rim on the foreground object — instead of floating between the two.
    pub edge_rel_depth: f32,
    /// Which silhouette pixels whose depth is that of one side join the static scene (at a
    /// lower confidence); see [`EdgeFill`].
    pub edge_fill: EdgeFill,
    /// Confidence (log-weight) taken off those silhouette pixels in the static fusion.
    pub edge_conf_penalty: f32,
    /// Frames on each side whose view of a surface point is averaged into its colour (0: each
    /// pixel keeps its own restored colour).
    pub consensus_window: usize,
    /// Pixels within this many pixels of a dynamic one go to the frame's dynamic set, not the
    /// static scene (they mix the moving object into the background).
    pub guard_px: usize,
    /// The colours that minimise the rendering loss over the recorded frames for the oracle's
    /// geometry (`nemosplat_scene::fit`), the appearance a trained head converges to; `None`
    /// keeps each Gaussian's own pixel colour (a blurred re-rendering).
    #[serde(default)]
    pub colour_fit: Option<FitConfig>,
    /// Fraction of its depth by which a frame's own (dynamic-set) Gaussian moves towards the
    /// camera (see `build`).
    #[serde(default)]
    pub frame_pull: f32,
}

/// Silhouette pixels in the static scene. With median ground-truth depth every silhouette pixel
/// has the depth of one side but a colour blended from both. A pixel on the near side is the
/// foreground's rim, a blend other views show as a fringe; one on the far side is the
/// background next to the silhouette, the strip that parallax uncovers in other views, which
/// no interior pixel may have seen. Static novel views of the seed-7 `nemosplat synth` presets
/// (coral / boulder / deepsea, dB, with the default combined colour fit): off 30.22 / 30.24 /
/// 39.77, far side 30.10 / 32.46 / 40.86, both sides 29.33 / 33.52 / 41.34.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum EdgeFill {
    /// Silhouette pixels stay with their frame.
    Off,
    /// Far-side pixels join the static scene.
    FarSide,
    /// Both sides join it.
    BothSides,
}

impl Default for OracleConfig {
    fn default() -> Self {
        OracleConfig {
            voxel_size: 0.01,
            footprint_px: 0.2,
            voxel_sigma: 0.25,
            opacity: 0.995,
            tau: DEFAULT_TAU,
            edge_rel_depth: 0.03,
            guard_px: 2,
            edge_fill: EdgeFill::FarSide,
            edge_conf_penalty: 5.0,
            consensus_window: 12,
            colour_fit: Some(FitConfig::default()),
            frame_pull: 0.02,
        }
    }
}

/// The raw (pre-activation) channels of a degree-0 Gaussian with the given activated values,
/// the inverse of `GaussianSet::activate` (opacity exponent 0).
pub fn raw_degree0(opacity: f32, sigma: f32, rgb: [f32; 3]) -> [f32; 11] {
    let o = opacity.clamp(1e-6, 1.0 - 1e-6);
    // min(0.001 softplus(x), 0.3) = sigma  =>  x = ln(exp(sigma / 0.001) - 1).
    let y = (sigma.min(0.3) / 0.001).max(1e-6);
    let x = if y > 20.0 { y } else { y.exp_m1().ln() };
    let mut r = [0f32; 11];
    r[0] = (o / (1.0 - o)).ln();
    r[1..4].fill(x);
    r[7] = 1.0; // rotation (x, y, z, w) = identity
    for c in 0..3 {
        r[8 + c] = ((rgb[c] - 0.5) as f64 / SH_C0) as f32;
    }
    r
}

/// Pixels that mix surfaces: a 4-neighbour's depth differs by more than `rel` of its own.
pub fn depth_edges(depth: &[f32], w: usize, h: usize, rel: f32) -> Vec<bool> {
    let mut e = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let d = depth[y * w + x];
            let far = |q: usize| (depth[q] - d).abs() > rel * d.min(depth[q]);
            e[y * w + x] = (x > 0 && far(y * w + x - 1))
                || (x + 1 < w && far(y * w + x + 1))
                || (y > 0 && far((y - 1) * w + x))
                || (y + 1 < h && far((y + 1) * w + x));
        }
    }
    e
}

/// Which side of a silhouette a pixel's depth is on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EdgeSide {
    /// The nearest surface of its 3x3 neighbourhood (the foreground's rim).
    Near,
    /// The farthest (the background beside the silhouette).
    Far,
}

/// Edge pixels whose depth is within `rel` of the nearest or the farthest surface of their 3x3
/// neighbourhood (open water left out): samples of one surface rather than blends.
pub fn pure_edges(
    depth: &[f32],
    water: &[bool],
    edges: &[bool],
    w: usize,
    h: usize,
    rel: f32,
) -> Vec<Option<EdgeSide>> {
    let mut out = vec![None; w * h];
    for y in 0..h {
        for x in 0..w {
            let p = y * w + x;
            if !edges[p] || water[p] {
                continue;
            }
            let d = depth[p];
            let (mut mn, mut mx) = (d, d);
            for yy in y.saturating_sub(1)..(y + 2).min(h) {
                for xx in x.saturating_sub(1)..(x + 2).min(w) {
                    if !water[yy * w + xx] {
                        mn = mn.min(depth[yy * w + xx]);
                        mx = mx.max(depth[yy * w + xx]);
                    }
                }
            }
            out[p] = if (d - mn) <= rel * d * 0.5 {
                Some(EdgeSide::Near)
            } else if (mx - d) <= rel * d * 0.5 {
                Some(EdgeSide::Far)
            } else {
                None
            };
        }
    }
    out
}

/// Depth with edge pixels moved to the nearest surface of their 3x3 neighbourhood (open water
/// left out of the minimum).
pub fn snap_edges(depth: &[f32], water: &[bool], edges: &[bool], w: usize, h: usize) -> Vec<f32> {
    let mut out = depth.to_vec();
    for y in 0..h {
        for x in 0..w {
            if !edges[y * w + x] {
                continue;
            }
            let mut m = depth[y * w + x];
            for yy in y.saturating_sub(1)..(y + 2).min(h) {
                for xx in x.saturating_sub(1)..(x + 2).min(w) {
                    if !water[yy * w + xx] {
                        m = m.min(depth[yy * w + xx]);
                    }
                }
            }
            out[y * w + x] = m;
        }
    }
    out
}

/// `mask` grown by `r` pixels (square neighbourhood).
pub fn dilate(mask: &[bool], w: usize, h: usize, r: usize) -> Vec<bool> {
    let mut out = mask.to_vec();
    for y in 0..h {
        for x in 0..w {
            if !mask[y * w + x] {
                continue;
            }
            for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
                for xx in x.saturating_sub(r)..(x + r + 1).min(w) {
                    out[yy * w + xx] = true;
                }
            }
        }
    }
    out
}

/// One ground-truth frame as the oracle uses it, loaded once.
struct OracleFrame {
    /// The recorded frame `[H, W, 3]`.
    obs: Vec<f32>,
    /// Restored colours `[H, W, 3]` (replaced by the consensus when enabled).
    j: Vec<f32>,
    depth: Vec<f32>,
    dyn_mask: Vec<bool>,
    water: Vec<bool>,
    soft: Option<Vec<f32>>,
    medium: nemosplat_medium::Medium,
    /// Static surface pixels (no water, no trace of a moving object), trusted or not.
    surface: Vec<bool>,
    /// Per channel `[H, W, 3]`: the inverse variance of the restored colour, `t^2` (8-bit noise
    /// in `I` is divided by the transmission `t`), or 0 where `t` is below the clamp and the
    /// restored channel is biased.
    weight: Vec<f32>,
    camera: nemosplat_splat::Camera<f32>,
}

fn load_frame(gt: &Sequence, i: usize) -> Result<OracleFrame> {
    let missing = |what: &str| {
        PipelineError::Invalid(format!(
            "{}: oracle needs {what} for frame {i}",
            gt.root.display()
        ))
    };
    let obs = gt.rgb(Layer::Images, i)?;
    let depth = gt.depth(i)?.ok_or_else(|| missing("depth"))?;
    let medium = gt.medium(i)?.ok_or_else(|| missing("the medium"))?;
    let dyn_mask = gt
        .mask(MaskKind::Dynamic, i)?
        .ok_or_else(|| missing("masks/dynamic"))?;
    let water = gt
        .mask(MaskKind::Water, i)?
        .ok_or_else(|| missing("masks/water"))?;
    let soft = gt.dynamic_alpha(i)?;
    let surface: Vec<bool> = (0..depth.len())
        .map(|p| !water[p] && !dyn_mask[p] && soft.as_ref().is_none_or(|a| a[p] <= 0.01))
        .collect();
    let weight = (0..3 * depth.len())
        .map(|k| {
            let t = (-medium.beta_d[k] * depth[k / 3]).exp();
            if t >= DEFAULT_T_MIN {
                t * t
            } else {
                0.0
            }
        })
        .collect();
    let camera = gt.camera(i)?;
    Ok(OracleFrame {
        j: restore(&obs.data, &depth, &medium, DEFAULT_T_MIN)?,
        obs: obs.data,
        depth,
        dyn_mask,
        water,
        soft,
        medium,
        surface,
        weight,
        camera,
    })
}

/// Each static surface pixel's colour averaged with the colours the same surface point has in
/// the frames within `window` where it is visible (reprojection, depth test at 1.5 %): the
/// recorded appearance of a surface differs slightly from view to view, and samples of different
/// frames interleave on the surface; with one consensus colour they agree. The average weighs
/// each channel by its inverse variance `t^2`, so a close, clear view of a point outweighs a far,
/// murky one, and a channel restored below the clamp (biased) counts only when no view has it
/// above; such pixels then take the colour their point has in the clearer frames.
fn consensus(frames: &[OracleFrame], w: usize, h: usize, window: usize) -> Result<Vec<Vec<f32>>> {
    let n = frames.len();
    let mut out = Vec::with_capacity(n);
    for (i, fi) in frames.iter().enumerate() {
        let mut acc: Vec<f64> = (0..3 * w * h)
            .map(|k| f64::from(fi.weight[k]) * f64::from(fi.j[k]))
            .collect();
        let mut wsum: Vec<f64> = fi.weight.iter().map(|&x| f64::from(x)).collect();
        let pts = unproject(
            &fi.depth,
            w,
            h,
            fi.camera.k(),
            &fi.camera.cam_from_world_3x4(),
            PixelCentre::Centre,
        )?;
        for (jdx, fj) in frames
            .iter()
            .enumerate()
            .take((i + window + 1).min(n))
            .skip(i.saturating_sub(window))
        {
            if jdx == i {
                continue;
            }
            let (r, k) = (fj.camera.cam_from_world_3x4(), fj.camera.k());
            for p in 0..w * h {
                if !fi.surface[p] {
                    continue;
                }
                let x = &pts[3 * p..3 * p + 3];
                let c =
                    [0, 1, 2].map(|a| r[a][0] * x[0] + r[a][1] * x[1] + r[a][2] * x[2] + r[a][3]);
                if c[2] <= 1e-3 {
                    continue;
                }
                let u = k[0] * c[0] / c[2] + k[2];
                let v = k[1] * c[1] / c[2] + k[3];
                if !(u >= 0.0 && v >= 0.0 && u < w as f32 && v < h as f32) {
                    continue;
                }
                let q = v as usize * w + u as usize;
                if !fj.surface[q] || (fj.depth[q] - c[2]).abs() > 0.015 * c[2] {
                    continue;
                }
                for ch in 0..3 {
                    let wt = f64::from(fj.weight[3 * q + ch]);
                    acc[3 * p + ch] += wt * f64::from(fj.j[3 * q + ch]);
                    wsum[3 * p + ch] += wt;
                }
            }
        }
        let agreed = (0..3 * w * h)
            .map(|k| {
                if fi.surface[k / 3] && wsum[k] > 0.0 {
                    (acc[k] / wsum[k]) as f32
                } else {
                    fi.j[k]
                }
            })
            .collect();
        out.push(agreed);
    }
    Ok(out)
}

/// The oracle scene of the frames of `gt` (recorded frames from `gt/images`).
/// Also returns each frame's ground-truth maps (depth, dynamic mask, water, medium), the
/// oracle's "predictions", and the colour fit's residuals when it ran.
pub fn build(
    gt: &Sequence,
    cfg: &OracleConfig,
) -> Result<(Scene4D, Vec<crate::outputs::FrameMaps>, Option<FitReport>)> {
    let (w, h) = (gt.meta.width, gt.meta.height);
    let water_depth = gt.water_depth();
    let c = raw_channels(0);
    let mut asm = SceneAssembler::new(0, FusePolicy::AtEnd, Some(cfg.voxel_size));
    let mut truth = Vec::with_capacity(gt.len());
    let mut observed = Vec::with_capacity(gt.len());
    // Per frame, the pixels no moving object touches (guard ring included): what the static
    // set alone must reproduce.
    let mut static_px = Vec::with_capacity(gt.len());
    let mut loaded = (0..gt.len())
        .map(|i| load_frame(gt, i))
        .collect::<Result<Vec<_>>>()?;
    if cfg.consensus_window > 0 {
        let agreed = consensus(&loaded, w, h, cfg.consensus_window)?;
        for (f, j) in loaded.iter_mut().zip(agreed) {
            f.j = j;
        }
    }
    for (i, fr) in loaded.into_iter().enumerate() {
        let OracleFrame {
            obs,
            j,
            depth,
            dyn_mask,
            water,
            soft,
            medium,
            camera,
            ..
        } = fr;
        let (pose3, kf) = (camera.cam_from_world_3x4(), camera.k());
        // Restoration above used the true depth; the Gaussians of silhouette pixels move to
        // the foreground surface.
        observed.push(obs);
        let edges = depth_edges(&depth, w, h, cfg.edge_rel_depth);
        // Edge pixels whose depth is that of one side (not a blend between the two) are pure
        // samples of a surface: they may join the static scene at their own depth.
        let pure = pure_edges(&depth, &water, &edges, w, h, cfg.edge_rel_depth);
        let means_true = unproject(&depth, w, h, kf, &pose3, PixelCentre::Centre)?;
        let depth_true = depth;
        let depth = snap_edges(&depth_true, &water, &edges, w, h);
        let means = unproject(&depth, w, h, kf, &pose3, PixelCentre::Centre)?;
        // The rim around moving objects blends them with the background: it goes with the
        // frame's dynamic set, never into the static scene (where it would ghost).
        // Any visible trace of a moving object (the soft mask when the ground truth has one:
        // tiny or translucent animals never reach one half) keeps the pixel out of the static
        // scene, with a guard ring around it.
        let touched: Vec<bool> = match &soft {
            Some(a) => a
                .iter()
                .zip(&dyn_mask)
                .map(|(&x, &m)| m || x > 0.01)
                .collect(),
            None => dyn_mask.clone(),
        };
        let guard = dilate(&touched, w, h, cfg.guard_px);
        static_px.push(guard.iter().map(|&g| !g).collect::<Vec<bool>>());
        // Silhouette pixels are view-specific blends as well: they stay with their frame.
        let local: Vec<bool> = guard.iter().zip(&edges).map(|(&g, &e)| g || e).collect();
        let prob: Vec<f32> = local.iter().map(|&m| if m { 1.0 } else { 0.0 }).collect();
        let r = roles(&prob, &water, cfg.tau)?;
        let raw_of = |p: usize| {
            let sigma = (cfg.footprint_px * depth[p] / kf[0]).max(cfg.voxel_sigma * cfg.voxel_size);
            let rgb = [
                j[3 * p].clamp(0.0, 1.0),
                j[3 * p + 1].clamp(0.0, 1.0),
                j[3 * p + 2].clamp(0.0, 1.0),
            ];
            raw_degree0(cfg.opacity, sigma, rgb)
        };
        for p in select(&r, PixelRole::Static) {
            // Closer observations are sharper: they dominate a voxel's average.
            asm.push_static(&means[3 * p..3 * p + 3], raw_of(p), -depth[p]);
        }
        // Pure silhouette pixels also join the static scene (else no view ever fills the rim a
        // silhouette leaves), at a low confidence so that clean observations win a voxel.
        let pure_ok = |p: usize| {
            !guard[p]
                && !water[p]
                && matches!(
                    (cfg.edge_fill, pure[p]),
                    (EdgeFill::BothSides, Some(_)) | (EdgeFill::FarSide, Some(EdgeSide::Far))
                )
        };
        for p in (0..w * h).filter(|&p| pure_ok(p)) {
            asm.push_static(
                &means_true[3 * p..3 * p + 3],
                raw_of(p),
                -depth_true[p] - cfg.edge_conf_penalty,
            );
        }
        let dp = select(&r, PixelRole::Dynamic);
        // The frame's own Gaussians move along their rays towards the camera by a fraction of
        // their depth: they keep their pixel in this frame (the only one that renders them)
        // and win the depth order against static Gaussians of other frames on the same surface,
        // so the frame's own observation of a silhouette is what it shows.
        let pulled: Vec<f32> = depth.iter().map(|&d| d * (1.0 - cfg.frame_pull)).collect();
        let means = unproject(&pulled, w, h, kf, &pose3, PixelCentre::Centre)?;
        let mut dm = Vec::with_capacity(3 * dp.len());
        let mut draw = Vec::with_capacity(c * dp.len());
        for &p in &dp {
            dm.extend_from_slice(&means[3 * p..3 * p + 3]);
            draw.extend_from_slice(&raw_of(p));
        }
        asm.push_frame(
            SceneFrame {
                camera,
                stamp: gt.meta.frames[i].stamp,
                medium: Some(medium.clone()),
            },
            GaussianSet::activate(&dm, &draw, 0, 0.0)?,
        )?;
        truth.push(crate::outputs::FrameMaps {
            depth: depth_true,
            confidence: None,
            dynamic_prob: dyn_mask
                .iter()
                .map(|&m| if m { 1.0 } else { 0.0 })
                .collect(),
            prompt_maps: None,
            water,
            medium,
            restored: None,
        });
    }
    let mut scene = asm.finish(water_depth)?;
    let fit = match &cfg.colour_fit {
        Some(fc) => {
            let targets: Vec<FitTarget<'_>> = observed
                .iter()
                .zip(&truth)
                .zip(&static_px)
                .map(|((obs, t), sp)| FitTarget {
                    observed: obs,
                    depth: &t.depth,
                    medium: &t.medium,
                    static_pixels: Some(sp),
                })
                .collect();
            Some(fit_colours(&mut scene, &targets, fc)?)
        }
        None => None,
    };
    Ok((scene, truth, fit))
}

/// The whole oracle reconstruction of `gt`: the scene, the per-frame "predictions" (the ground
/// truth itself) and the held-out poses as novel views.
pub fn reconstruct(gt: &Sequence, cfg: &OracleConfig) -> Result<crate::outputs::Reconstruction> {
    use crate::outputs::{FramePrediction, MapsStore, NovelView, Reconstruction};
    let t0 = std::time::Instant::now();
    let (scene, truth, fit) = build(gt, cfg)?;
    let build_s = t0.elapsed().as_secs_f64();
    let poses = gt
        .poses
        .as_ref()
        .ok_or_else(|| PipelineError::Invalid(format!("{}: no poses", gt.root.display())))?;
    let frames = truth
        .into_iter()
        .enumerate()
        .map(|(i, maps)| FramePrediction {
            name: gt.meta.frames[i].name.clone(),
            stamp: gt.meta.frames[i].stamp,
            cam_from_world: poses[i],
            intrinsics: gt.intrinsics(i),
            b_inf: maps.medium.b_inf,
            maps: MapsStore::Memory(Box::new(maps)),
        })
        .collect();
    let mut novel_views = Vec::new();
    if let Some(h) = gt.heldout()? {
        for i in 0..h.len() {
            novel_views.push(NovelView {
                name: h.meta.frames[i].name.clone(),
                stamp: h.meta.frames[i].stamp,
                camera: h.camera(i)?,
            });
        }
    }
    Ok(Reconstruction {
        started: std::time::Instant::now(),
        name: format!("{}-oracle", gt.meta.name),
        width: gt.meta.width,
        height: gt.meta.height,
        fps: gt.meta.fps,
        depth_units: "metres".into(),
        tau: cfg.tau,
        frames,
        scene,
        novel_views,
        provenance: serde_json::json!({
            "mode": "oracle",
            "ground_truth": gt.root.display().to_string(),
            "config": cfg,
            "colour_fit_rms": fit.map(|f| f.rms),
            "version": env!("CARGO_PKG_VERSION"),
        }),
        timings: vec![(
            "scene (unproject, partition, fusion, colour fit)".into(),
            build_s,
        )],
        spill: None,
        refinement: None,
        holdout: None,
        feed_forward_thumbs: Vec::new(),
        spz: Default::default(),
        scene4d: Default::default(),
    })
}

/// PSNRs of an oracle reconstruction against its ground truth.
#[derive(Clone, Debug, Serialize)]
pub struct OracleScores {
    /// Re-rendered `I_obs` against the recorded frames, every pixel.
    pub observed_psnr: f64,
    /// Rendered `J` against the clean ground truth, on pixels whose true transmission is above
    /// the clamp in every channel (elsewhere the recording holds too little of the scene).
    pub clean_psnr: f64,
    pub clean_coverage: f64,
    /// Static-only novel views against the held-out static ground truth, same pixels rule.
    pub static_novel_psnr: Option<f64>,
}

fn psnr_of(se: f64, n: usize) -> f64 {
    nemosplat_eval::image::psnr_of_se((se, n))
}

fn accumulate(a: &[f32], b: &[f32], mask: Option<&[bool]>, se: &mut f64, n: &mut usize) {
    let mut acc = (*se, *n);
    nemosplat_eval::image::accumulate_se(a, b, mask, &mut acc);
    (*se, *n) = acc;
}

/// Scores the reconstruction written at `pred` against `gt`.
pub fn score(pred: &Sequence, gt: &Sequence) -> Result<OracleScores> {
    use nemosplat_medium::transmission_ok;
    let (mut se_o, mut n_o, mut se_j, mut n_j, mut tot) = (0.0, 0, 0.0, 0, 0usize);
    for i in 0..gt.len() {
        let g_obs = gt.rgb(Layer::Images, i)?;
        let p_obs = pred.rgb(Layer::Images, i)?;
        accumulate(&p_obs.data, &g_obs.data, None, &mut se_o, &mut n_o);
        let depth = gt.depth(i)?.unwrap_or_default();
        let m = gt
            .medium(i)?
            .ok_or_else(|| PipelineError::Invalid("ground truth without medium".into()))?;
        let ok = transmission_ok(&depth, &m, DEFAULT_T_MIN)?;
        tot += ok.len();
        accumulate(
            &pred.rgb(Layer::Clean, i)?.data,
            &gt.rgb(Layer::Clean, i)?.data,
            Some(&ok),
            &mut se_j,
            &mut n_j,
        );
    }
    let static_novel_psnr = match (pred.heldout()?, gt.heldout()?) {
        (Some(ph), Some(gh)) => {
            let (mut se, mut n) = (0.0, 0);
            for i in 0..gh.len() {
                let depth = gh.depth(i)?.unwrap_or_default();
                let m = gh.medium(i)?.ok_or_else(|| {
                    PipelineError::Invalid("held-out views without medium".into())
                })?;
                // The recorded depth is that of whatever is in front: where a moving object
                // covers the static scene, it says nothing of the transmission to the static
                // surface behind, so those pixels are not scored.
                let covered = gh.mask(MaskKind::Dynamic, i)?;
                let soft = gh.dynamic_alpha(i)?;
                let ok: Vec<bool> = transmission_ok(&depth, &m, DEFAULT_T_MIN)?
                    .into_iter()
                    .enumerate()
                    .map(|(p, ok)| {
                        ok && covered.as_ref().is_none_or(|c| !c[p])
                            && soft.as_ref().is_none_or(|a| a[p] <= 0.01)
                    })
                    .collect();
                accumulate(
                    &ph.rgb(Layer::Static, i)?.data,
                    &gh.rgb(Layer::Static, i)?.data,
                    Some(&ok),
                    &mut se,
                    &mut n,
                );
            }
            Some(psnr_of(se, n))
        }
        _ => None,
    };
    Ok(OracleScores {
        observed_psnr: psnr_of(se_o, n_o),
        clean_psnr: psnr_of(se_j, n_j),
        clean_coverage: n_j as f64 / (3 * tot.max(1)) as f64,
        static_novel_psnr,
    })
}
