//! Reconstruction from the network: frames stream through `NemoSplatNet` one at a time (bounded
//! key/value cache), each frame's per-pixel Gaussians are unprojected from the predicted depth
//! and pose (AnySplat's integer pixel convention, which its head was trained with), split by the
//! fused dynamic probability and the water mask, and the static ones are voxel-fused in passes
//! (log-sum-exp confidences carry over, so memory follows the scene, not the video length).
//! Outputs are resampled to the original frame size.

use crate::outputs::{FrameMaps, FramePrediction, MapsStore, Reconstruction, SpillDir};
use crate::refine::{guided_filter, MaskRefine};
use crate::{PipelineError, Result};
use candle_core::{Device, Tensor};
use nemosplat_data::format::Intrinsics;
use nemosplat_data::{FrameSelect, Input};
use nemosplat_medium::Medium;
use nemosplat_model::aggregator::CachePolicy;
use nemosplat_model::interp::bilinear_resize;
use nemosplat_model::nemosplat::{NemoSplatNet, WaterModel};
use nemosplat_model::pose::decode;
use nemosplat_model::preprocess::preprocess;
use nemosplat_scene::gaussian::GaussianSet;
use nemosplat_scene::partition::{roles, select, PixelRole};
use nemosplat_scene::scene4d::{Scene4D, SceneFrame};
use nemosplat_scene::unproject::{unproject, PixelCentre};
use nemosplat_scene::voxel::voxelize;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Settings of a network reconstruction.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NetworkConfig {
    pub cache: CachePolicy,
    pub tau: f32,
    /// Static voxel edge as a fraction of the first frame's median depth (depth has no metric
    /// scale; AnySplat's 0.002 is for its normalised scenes).
    pub voxel_rel: f32,
    /// Fuse the accumulated static points every this many frames.
    pub fuse_every: usize,
    pub stride: usize,
    pub max_frames: Option<usize>,
    /// Depth given to open water in the formation model, in multiples of the median depth.
    pub water_depth_rel: f32,
    /// How Gaussians are split into the static scene and the per-frame dynamic sets.
    #[serde(default)]
    pub partition: Partition,
    /// Edge-aware refinement of the dynamic probability before the threshold ([`crate::refine`]).
    #[serde(default)]
    pub mask_refine: MaskRefine,
    /// The refinement's window radius as a fraction of the frame width (0.1: 32 px at 320).
    #[serde(default = "default_refine_radius")]
    pub mask_refine_radius: f32,
    /// The refinement's ridge `eps` (colour variance, colours in [0, 1]).
    #[serde(default = "default_refine_eps")]
    pub mask_refine_eps: f32,
}

fn default_refine_radius() -> f32 {
    0.1
}

fn default_refine_eps() -> f32 {
    1e-5
}

/// The static / dynamic split (paper, Problem Formulation), or its ablation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Partition {
    /// By the disentangler's (fused) dynamic probability and threshold `tau`.
    #[default]
    Disentangler,
    /// Ablation "without the disentangler": every non-water Gaussian is static.
    AllStatic,
}

impl NetworkConfig {
    /// Checks the constants a run cannot recover from once frames are flowing.
    pub fn check(&self) -> Result<()> {
        let r = self.mask_refine_radius;
        if !(r.is_finite() && r > 0.0 && r <= 1.0) {
            return Err(PipelineError::Invalid(format!(
                "mask_refine_radius = {r} must be in (0, 1] (a fraction of the frame width)"
            )));
        }
        let eps = self.mask_refine_eps;
        if !(eps.is_finite() && eps > 0.0) {
            return Err(PipelineError::Invalid(format!(
                "mask_refine_eps = {eps} must be positive and finite"
            )));
        }
        Ok(())
    }
}

impl Default for NetworkConfig {
    fn default() -> Self {
        NetworkConfig {
            cache: CachePolicy::Window { recent: 16 },
            tau: nemosplat_scene::partition::DEFAULT_TAU,
            voxel_rel: 0.004,
            fuse_every: 8,
            stride: 1,
            max_frames: None,
            water_depth_rel: 30.0,
            partition: Partition::Disentangler,
            mask_refine: MaskRefine::Guided,
            mask_refine_radius: default_refine_radius(),
            mask_refine_eps: default_refine_eps(),
        }
    }
}

fn model_err(e: nemosplat_model::ModelError) -> PipelineError {
    PipelineError::Invalid(format!("network: {e}"))
}

/// Resamples `[h, w, c]` maps to `[H, W, c]` (bilinear, align_corners).
fn resample(v: &[f32], h: usize, w: usize, c: usize, oh: usize, ow: usize) -> Result<Vec<f32>> {
    if (h, w) == (oh, ow) {
        return Ok(v.to_vec());
    }
    let t = Tensor::from_slice(v, (1, h, w, c), &Device::Cpu)
        .map_err(|e| PipelineError::Invalid(e.to_string()))?;
    let t = t
        .permute((0, 3, 1, 2))
        .and_then(|t| t.contiguous())
        .map_err(|e| PipelineError::Invalid(e.to_string()))?;
    let r = bilinear_resize(&t, oh, ow).map_err(model_err)?;
    r.permute((0, 2, 3, 1))
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1())
        .map_err(|e| PipelineError::Invalid(e.to_string()))
}

struct StaticPool {
    pts: Vec<f32>,
    feats: Vec<f32>,
    conf: Vec<f32>,
}

impl StaticPool {
    fn fuse(&mut self, voxel: f32) -> Result<()> {
        if self.conf.is_empty() {
            return Ok(());
        }
        let v = voxelize(&self.pts, &self.feats, &self.conf, voxel)?;
        self.pts = v.means;
        self.feats = v.feats;
        self.conf = v.conf_lse;
        Ok(())
    }
}

/// Runs the network over `input` and builds the reconstruction. `text`: the unit prompt
/// embedding. `progress(frames_done)`.
pub fn reconstruct(
    input: &Input,
    net: &NemoSplatNet,
    text: Option<&Tensor>,
    cfg: &NetworkConfig,
    mut progress: impl FnMut(usize),
) -> Result<Reconstruction> {
    cfg.check()?;
    let gcfg = &net.config.geometry;
    let sh = net.config.gaussian_head.sh_degree;
    let ch = net.config.gaussian_head.output_dim();
    let mut st = net.stream(cfg.cache);
    let spill = {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let d =
            std::env::temp_dir().join(format!("nemosplat-spill-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&d)
            .map_err(|e| PipelineError::Invalid(format!("{}: {e}", d.display())))?;
        std::sync::Arc::new(SpillDir(d))
    };
    let mut pool = StaticPool {
        pts: Vec::new(),
        feats: Vec::new(),
        conf: Vec::new(),
    };
    let (mut frames, mut dynamic, mut scene_frames) = (Vec::new(), Vec::new(), Vec::new());
    let mut voxel = None;
    let mut size = (0usize, 0usize);
    let mut failure: Option<PipelineError> = None;
    let (mut t_net, mut t_scene) = (0.0f64, 0.0f64);
    let select_frames = FrameSelect {
        stride: cfg.stride,
        max_frames: cfg.max_frames,
    };
    let mut median_depth = 1.0f32;
    let n = input.for_each_frame(select_frames, |f| {
        let mut run = || -> Result<()> {
            let (hh, ww) = (f.rgb.height, f.rgb.width);
            size = (hh, ww);
            let t0 = Instant::now();
            let (x, info) = preprocess(&[&f.rgb.data], hh, ww, gcfg.input_width, gcfg.patch_size, &Device::Cpu).map_err(model_err)?;
            let out = net.step(&x, &mut st, text).map_err(model_err)?;
            t_net += t0.elapsed().as_secs_f64();
            let t1 = Instant::now();
            let (h, w) = (out.height, out.width);
            // A field of view the ReLU clipped to 0 (or beyond pi) has no pinhole camera; keep
            // it in a usable range (the reference would divide by zero).
            let mut enc = out.pose_enc;
            for v in &mut enc[7..9] {
                if !(v.is_finite() && *v >= 0.05 && *v <= 3.0) {
                    tracing::warn!(fov = *v, frame = %f.name, "field of view clamped to [0.05, 3.0] rad");
                    *v = if v.is_finite() { v.clamp(0.05, 3.0) } else { 1.0 };
                }
            }
            let cam = decode(&enc, h, w);
            let k_in = cam.intrinsics;
            let k0 = info.intrinsics_in_original(k_in);
            let pose3 = cam.cam_from_world.map(|r| r.map(|v| v as f32));
            let kf = k_in.map(|v| v as f32);
            let means = unproject(&out.depth, w, h, kf, &pose3, PixelCentre::Integer)?;
            let water: Vec<bool> = out.water_prob.iter().map(|&p| p >= 0.5).collect();
            // Baked water (the "w/o media head" ablation): open water is Gaussians too, since
            // no formation model paints it.
            let carries = match net.config.water {
                WaterModel::Physical => water.clone(),
                WaterModel::Baked => vec![false; water.len()],
            };
            // P_final at the frame's size, refined on the frame's edges; the partition uses the
            // same probability at the network's size.
            let dyn_prob = {
                let up = resample(&out.dynamic_prob, h, w, 1, hh, ww)?;
                match cfg.mask_refine {
                    MaskRefine::Off => up,
                    MaskRefine::Guided => {
                        let r = ((cfg.mask_refine_radius * ww as f32).round() as usize).max(1);
                        guided_filter(&f.rgb.data, &up, ww, hh, r, cfg.mask_refine_eps)?
                    }
                }
            };
            let p_partition = match cfg.mask_refine {
                MaskRefine::Off => out.dynamic_prob.clone(),
                MaskRefine::Guided => resample(&dyn_prob, hh, ww, 1, h, w)?,
            };
            let r = match cfg.partition {
                Partition::Disentangler => roles(&p_partition, &carries, cfg.tau)?,
                Partition::AllStatic => roles(&vec![0.0; out.dynamic_prob.len()], &carries, cfg.tau)?,
            };
            if voxel.is_none() {
                let mut d: Vec<f32> = out.depth.iter().zip(&water).filter(|(_, &wt)| !wt).map(|(&d, _)| d).collect();
                d.sort_by(|a, b| a.total_cmp(b));
                median_depth = d.get(d.len() / 2).copied().unwrap_or(1.0).max(1e-6);
                voxel = Some(cfg.voxel_rel * median_depth);
            }
            let np = h * w;
            let pixel = |p: usize| -> Vec<f32> { (0..ch - 1).map(|c| out.raw_gaussians[c * np + p]).collect() };
            for p in select(&r, PixelRole::Static) {
                pool.pts.extend_from_slice(&means[3 * p..3 * p + 3]);
                pool.feats.extend(pixel(p));
                pool.conf.push(out.raw_gaussians[(ch - 1) * np + p]);
            }
            let dp = select(&r, PixelRole::Dynamic);
            let (mut dm, mut draw) = (Vec::new(), Vec::new());
            for &p in &dp {
                dm.extend_from_slice(&means[3 * p..3 * p + 3]);
                draw.extend(pixel(p));
            }
            dynamic.push(GaussianSet::activate(&dm, &draw, sh, 0.0)?);
            if frames.len() % cfg.fuse_every.max(1) == cfg.fuse_every.max(1) - 1 {
                pool.fuse(voxel.unwrap_or(0.01))?;
            }
            // Per-frame maps at the original size.
            let depth = resample(&out.depth, h, w, 1, hh, ww)?;
            let conf = resample(&out.depth_conf, h, w, 1, hh, ww)?;
            let prompt_maps = match &out.prompt_maps {
                Some((b, s)) => Some((resample(b, h, w, 1, hh, ww)?, resample(s, h, w, 1, hh, ww)?)),
                None => None,
            };
            let water_o: Vec<bool> = resample(&out.water_prob, h, w, 1, hh, ww)?.iter().map(|&p| p >= 0.5).collect();
            let medium = Medium {
                width: ww,
                height: hh,
                beta_d: resample(&out.beta_d, h, w, 3, hh, ww)?,
                beta_b: resample(&out.beta_b, h, w, 3, hh, ww)?,
                b_inf: out.b_inf,
            };
            let mut m4 = [[0.0f64; 4]; 4];
            m4[..3].copy_from_slice(&cam.cam_from_world);
            m4[3][3] = 1.0;
            let intr = Intrinsics { fx: k0[0], fy: k0[1], cx: k0[2], cy: k0[3] };
            let camera = nemosplat_splat::CameraFile {
                width: ww,
                height: hh,
                fx: k0[0],
                fy: k0[1],
                cx: k0[2],
                cy: k0[3],
                cam_from_world: m4,
                near: 0.01,
                far: 1e10,
            }
            .to_camera();
            // The recorded frame restored pixel by pixel (paper, Eq. underwater_formation inverted):
            // sharp where `clean/`, rendered from per-pixel Gaussians, is as blurred as they are.
            let mut restored = nemosplat_medium::restore(&f.rgb.data, &depth, &medium, nemosplat_medium::DEFAULT_T_MIN)?;
            for (p, &wt) in water_o.iter().enumerate() {
                let px = &mut restored[3 * p..3 * p + 3];
                if wt {
                    px.fill(0.0);
                } else {
                    px.iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0));
                }
            }
            // The maps wait on disk for the rendering at the end: memory does not grow with
            // the video.
            let b_inf = medium.b_inf;
            let maps = FrameMaps {
                depth,
                confidence: Some(conf),
                dynamic_prob: dyn_prob,
                prompt_maps,
                water: water_o,
                medium,
                restored: Some(restored),
            };
            let store = MapsStore::spill(&maps, &spill.0.join(format!("{:06}.safetensors", frames.len())))?;
            scene_frames.push(SceneFrame { camera, stamp: f.stamp, medium: None });
            frames.push(FramePrediction {
                name: f.name.clone(),
                stamp: f.stamp,
                cam_from_world: m4,
                intrinsics: intr,
                b_inf,
                maps: store,
            });
            t_scene += t1.elapsed().as_secs_f64();
            progress(frames.len());
            Ok(())
        };
        run().map_err(|e| {
            let msg = e.to_string();
            failure = Some(e);
            nemosplat_data::DataError::Invalid(msg)
        })
    });
    if let Some(e) = failure {
        return Err(e);
    }
    n?;
    let t2 = Instant::now();
    pool.fuse(voxel.unwrap_or(0.01))?;
    let static_set = if pool.conf.is_empty() {
        GaussianSet::default()
    } else {
        // Fused raw channels activate as in AnySplat.
        GaussianSet::activate(&pool.pts, &pool.feats, sh, 0.0)?
    };
    t_scene += t2.elapsed().as_secs_f64();
    let name = input
        .path()
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "reconstruction".into());
    let fps = if frames.len() > 1 {
        (frames.len() - 1) as f64 / (frames[frames.len() - 1].stamp - frames[0].stamp).max(1e-9)
    } else {
        1.0
    };
    Ok(Reconstruction {
        name,
        width: size.1,
        height: size.0,
        fps,
        depth_units: "relative".into(),
        tau: cfg.tau,
        frames,
        scene: Scene4D {
            static_set,
            dynamic,
            frames: scene_frames,
            water_depth: cfg.water_depth_rel * median_depth,
        },
        novel_views: Vec::new(),
        provenance: serde_json::json!({
            "mode": "network",
            "model": net.config.name,
            "water": net.config.water,
            "input": input.path().display().to_string(),
            "config": cfg,
            "prompt": text.is_some(),
            "version": env!("CARGO_PKG_VERSION"),
        }),
        timings: vec![
            ("network".into(), t_net),
            ("scene (unproject, partition, fusion)".into(), t_scene),
        ],
        spill: Some(spill),
    })
}
