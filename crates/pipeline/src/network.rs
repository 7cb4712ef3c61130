//! Reconstruction from the network: frames stream through `NemoSplatNet` one at a time (bounded
//! key/value cache), each frame's per-pixel Gaussians are unprojected from the predicted depth
//! and pose (AnySplat's integer pixel convention, which its head was trained with), split by the
//! fused dynamic probability and the water mask, and the static ones are voxel-fused in passes
//! (log-sum-exp confidences carry over, so memory follows the scene, not the video length).
//! Outputs are resampled to the original frame size.

use crate::assemble::{FusePolicy, SceneAssembler};
use crate::outputs::{FrameMaps, FramePrediction, MapsStore, Reconstruction, SpillDir};
use crate::refine::{guided_filter, MaskRefine};
use crate::{PipelineError, Result};
use candle_core::{Device, Tensor};
use nemosplat_data::format::Intrinsics;
use nemosplat_data::input::Frame;
use nemosplat_data::poses::Mat4;
use nemosplat_data::{FrameSelect, Input};
use nemosplat_medium::Medium;
use nemosplat_model::net::{FrameOutput, NemoSplatNet, WaterModel};
use nemosplat_model::nn::interp::bilinear_resize;
use nemosplat_model::streamvggt::aggregator::CachePolicy;
use nemosplat_model::streamvggt::geometry::GeometryStream;
use nemosplat_model::streamvggt::pose::decode;
use nemosplat_model::streamvggt::preprocess::{preprocess, Preprocessed};
use nemosplat_scene::gaussian::GaussianSet;
use nemosplat_scene::partition::{roles, select, PixelRole};
use nemosplat_scene::scene4d::SceneFrame;
use nemosplat_scene::unproject::{unproject, PixelCentre};
use nemosplat_splat::Camera;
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
    /// Frames `i % K == K / 2` are held out: they add no Gaussians to the scene (their pose
    /// and maps are still predicted), so that they can score novel views of real video.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub holdout_every: Option<usize>,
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
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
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
        let v = self.voxel_rel;
        if !(v.is_finite() && v > 0.0 && v <= 1.0) {
            return Err(PipelineError::Invalid(format!(
                "voxel_rel = {v} must be in (0, 1] (a fraction of the median depth)"
            )));
        }
        let r = self.mask_refine_radius;
        if !(r.is_finite() && r > 0.0 && r <= 1.0) {
            return Err(PipelineError::Invalid(format!(
                "mask_refine_radius = {r} must be in (0, 1] (a fraction of the frame width)"
            )));
        }
        if let Some(k) = self.holdout_every {
            crate::refinement::Holdout::new(k)?;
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
            holdout_every: None,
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

/// A fresh folder in the temp dir for the frames' maps (removed with the reconstruction).
fn spill_dir() -> Result<std::sync::Arc<SpillDir>> {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let d = std::env::temp_dir().join(format!("nemosplat-spill-{}-{nanos}", std::process::id()));
    std::fs::create_dir_all(&d)
        .map_err(|e| PipelineError::Invalid(format!("{}: {e}", d.display())))?;
    Ok(std::sync::Arc::new(SpillDir(d)))
}

/// The camera the network predicted for a frame, at the network's and at the frame's size.
struct FrameCamera {
    /// The camera of the network's input (its size and intrinsics, the frame's pose).
    net: Camera<f64>,
    /// Intrinsics at the original frame size.
    k_frame: Intrinsics,
}

impl FrameCamera {
    /// Decodes the pose encoding `[9]` of a `w x h` prediction; `info` maps to the frame's size.
    fn decode(pose_enc: &[f32; 9], w: usize, h: usize, info: &Preprocessed, name: &str) -> Self {
        // A field of view the ReLU clipped to 0 (or beyond pi) has no pinhole camera; keep
        // it in a usable range (the reference would divide by zero).
        let mut enc = *pose_enc;
        for v in &mut enc[7..9] {
            if !(v.is_finite() && *v >= 0.05 && *v <= 3.0) {
                tracing::warn!(fov = *v, frame = %name, "field of view clamped to [0.05, 3.0] rad");
                *v = if v.is_finite() {
                    v.clamp(0.05, 3.0)
                } else {
                    1.0
                };
            }
        }
        let cam = decode(&enc, h, w);
        let k0 = info.intrinsics_in_original(cam.k());
        FrameCamera {
            net: cam,
            k_frame: Intrinsics {
                fx: k0[0],
                fy: k0[1],
                cx: k0[2],
                cy: k0[3],
            },
        }
    }

    /// Intrinsics at the network's size, as unprojection takes them.
    fn k_net(&self) -> [f32; 4] {
        self.net.k().map(|v| v as f32)
    }

    /// `cam_from_world` (rigid, last row 0 0 0 1).
    fn cam_from_world(&self) -> Mat4 {
        self.net.cam_from_world
    }

    /// `cam_from_world` as the `[3, 4]` f32 rows unprojection takes.
    fn pose3(&self) -> [[f32; 4]; 3] {
        self.net.cast::<f32>().cam_from_world_3x4()
    }

    /// The rasterizer's camera at the frame's size (gsplat's near and far).
    fn camera(&self, width: usize, height: usize) -> Camera<f32> {
        let k = &self.k_frame;
        Camera::from_parts(width, height, k.to_array(), self.net.cam_from_world)
    }
}

/// `P_final` at the frame's size, refined on the frame's edges, and the probability the
/// partition uses at the network's size.
fn dynamic_probability(
    out: &FrameOutput,
    frame: &[f32],
    (hh, ww): (usize, usize),
    cfg: &NetworkConfig,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let (h, w) = (out.height, out.width);
    let up = resample(&out.dynamic_prob, h, w, 1, hh, ww)?;
    match cfg.mask_refine {
        MaskRefine::Off => Ok((up, out.dynamic_prob.clone())),
        MaskRefine::Guided => {
            let r = ((cfg.mask_refine_radius * ww as f32).round() as usize).max(1);
            let refined = guided_filter(frame, &up, ww, hh, r, cfg.mask_refine_eps)?;
            let at_net = resample(&refined, hh, ww, 1, h, w)?;
            Ok((refined, at_net))
        }
    }
}

/// Median depth of the pixels that are not open water (1 when there are none).
fn median_surface_depth(depth: &[f32], water: &[bool]) -> f32 {
    let mut d: Vec<f32> = depth
        .iter()
        .zip(water)
        .filter(|(_, &wt)| !wt)
        .map(|(&d, _)| d)
        .collect();
    d.sort_by(|a, b| a.total_cmp(b));
    d.get(d.len() / 2).copied().unwrap_or(1.0).max(1e-6)
}

/// Splits a frame's per-pixel Gaussians: static ones into the assembler's pool, dynamic ones
/// into the frame's set (activated). `roles`: per pixel at the network's size.
fn split_gaussians(
    out: &FrameOutput,
    means: &[f32],
    r: &[PixelRole],
    sh: usize,
    ch: usize,
    asm: &mut SceneAssembler,
) -> Result<GaussianSet> {
    let np = out.height * out.width;
    let pixel = |p: usize| (0..ch - 1).map(move |c| out.raw_gaussians[c * np + p]);
    for p in select(r, PixelRole::Static) {
        asm.push_static(
            &means[3 * p..3 * p + 3],
            pixel(p),
            out.raw_gaussians[(ch - 1) * np + p],
        );
    }
    let dp = select(r, PixelRole::Dynamic);
    let (mut dm, mut draw) = (Vec::new(), Vec::new());
    for &p in &dp {
        dm.extend_from_slice(&means[3 * p..3 * p + 3]);
        draw.extend(pixel(p));
    }
    Ok(GaussianSet::activate(&dm, &draw, sh, 0.0)?)
}

/// The frame's maps at its original size: depth, confidence, the prompt maps, the water mask,
/// the medium and the recorded frame restored pixel by pixel.
fn frame_maps(
    out: &FrameOutput,
    frame: &[f32],
    (hh, ww): (usize, usize),
    dyn_prob: Vec<f32>,
) -> Result<FrameMaps> {
    let (h, w) = (out.height, out.width);
    let depth = resample(&out.depth, h, w, 1, hh, ww)?;
    let conf = resample(&out.depth_conf, h, w, 1, hh, ww)?;
    let prompt_maps = match &out.prompt_maps {
        Some((b, s)) => Some((resample(b, h, w, 1, hh, ww)?, resample(s, h, w, 1, hh, ww)?)),
        None => None,
    };
    let water: Vec<bool> = resample(&out.water_prob, h, w, 1, hh, ww)?
        .iter()
        .map(|&p| p >= 0.5)
        .collect();
    let medium = Medium {
        width: ww,
        height: hh,
        beta_d: resample(&out.beta_d, h, w, 3, hh, ww)?,
        beta_b: resample(&out.beta_b, h, w, 3, hh, ww)?,
        b_inf: out.b_inf,
    };
    let restored = restored_frame(frame, &depth, &medium, &water)?;
    Ok(FrameMaps {
        depth,
        confidence: Some(conf),
        dynamic_prob: dyn_prob,
        prompt_maps,
        water,
        medium,
        restored: Some(restored),
    })
}

/// The recorded frame restored pixel by pixel (paper, Eq. underwater_formation inverted): sharp
/// where `clean/`, rendered from per-pixel Gaussians, is as blurred as they are. Black on open
/// water, clamped to [0, 1] elsewhere.
pub(crate) fn restored_frame(
    frame: &[f32],
    depth: &[f32],
    medium: &Medium,
    water: &[bool],
) -> Result<Vec<f32>> {
    let mut restored =
        nemosplat_medium::restore(frame, depth, medium, nemosplat_medium::DEFAULT_T_MIN)?;
    for (p, &wt) in water.iter().enumerate() {
        let px = &mut restored[3 * p..3 * p + 3];
        if wt {
            px.fill(0.0);
        } else {
            px.iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0));
        }
    }
    Ok(restored)
}

/// The network's half of a streaming reconstruction: a frame in, its prediction out.
struct NetworkSide<'a> {
    net: &'a NemoSplatNet,
    text: Option<&'a Tensor>,
    st: GeometryStream,
    t_net: f64,
}

impl NetworkSide<'_> {
    /// One frame through the network.
    fn step(&mut self, f: &Frame) -> Result<(FrameOutput, Preprocessed)> {
        let gcfg = &self.net.config.geometry;
        let t0 = Instant::now();
        let (x, info) = preprocess(
            &[&f.rgb.data],
            f.rgb.height,
            f.rgb.width,
            gcfg.input_width,
            gcfg.patch_size,
            &Device::Cpu,
        )
        .map_err(model_err)?;
        let out = self
            .net
            .step(&x, &mut self.st, self.text)
            .map_err(model_err)?;
        self.t_net += t0.elapsed().as_secs_f64();
        Ok((out, info))
    }
}

/// The scene's half: a frame's prediction into the scene, its maps spilled to disk. It runs on
/// its own thread a frame behind the network ([`reconstruct`]), in frame order, so its results
/// are those of running both halves one after the other.
struct SceneSide<'a> {
    cfg: &'a NetworkConfig,
    water_model: WaterModel,
    sh: usize,
    ch: usize,
    spill: std::sync::Arc<SpillDir>,
    asm: SceneAssembler,
    frames: Vec<FramePrediction>,
    size: (usize, usize),
    median_depth: f32,
    t_scene: f64,
}

impl SceneSide<'_> {
    /// One frame's prediction `out` (input geometry `info`) into the scene.
    fn push(&mut self, out: &FrameOutput, info: &Preprocessed, f: &Frame) -> Result<()> {
        let (sh, ch) = (self.sh, self.ch);
        let (hh, ww) = (f.rgb.height, f.rgb.width);
        self.size = (hh, ww);
        let t1 = Instant::now();
        let (h, w) = (out.height, out.width);
        let cam = FrameCamera::decode(&out.pose_enc, w, h, info, &f.name);
        let means = unproject(
            &out.depth,
            w,
            h,
            cam.k_net(),
            &cam.pose3(),
            PixelCentre::Integer,
        )?;
        let water: Vec<bool> = out.water_prob.iter().map(|&p| p >= 0.5).collect();
        // Baked water (the "w/o media head" ablation): open water is Gaussians too, since
        // no formation model paints it.
        let carries = match self.water_model {
            WaterModel::Physical => water.clone(),
            WaterModel::Baked => vec![false; water.len()],
        };
        let (dyn_prob, p_partition) = dynamic_probability(out, &f.rgb.data, (hh, ww), self.cfg)?;
        let r = match self.cfg.partition {
            Partition::Disentangler => roles(&p_partition, &carries, self.cfg.tau)?,
            Partition::AllStatic => {
                roles(&vec![0.0; out.dynamic_prob.len()], &carries, self.cfg.tau)?
            }
        };
        if self.asm.voxel().is_none() {
            self.median_depth = median_surface_depth(&out.depth, &water);
            self.asm.set_voxel(self.cfg.voxel_rel * self.median_depth);
        }
        let held_out = self
            .cfg
            .holdout_every
            .is_some_and(|k| self.frames.len() % k == k / 2);
        let dynamic = if held_out {
            GaussianSet {
                sh_degree: sh,
                ..GaussianSet::default()
            }
        } else {
            split_gaussians(out, &means, &r, sh, ch, &mut self.asm)?
        };
        let camera = cam.camera(ww, hh);
        self.asm.push_frame(
            SceneFrame {
                camera,
                stamp: f.stamp,
                medium: None,
            },
            dynamic,
        )?;
        let maps = frame_maps(out, &f.rgb.data, (hh, ww), dyn_prob)?;
        // The maps wait on disk for the rendering at the end: memory does not grow with
        // the video.
        let b_inf = maps.medium.b_inf;
        let path = self
            .spill
            .0
            .join(format!("{:06}.safetensors", self.frames.len()));
        let store = MapsStore::spill(&maps, &path)?;
        self.frames.push(FramePrediction {
            name: f.name.clone(),
            stamp: f.stamp,
            cam_from_world: cam.cam_from_world(),
            intrinsics: cam.k_frame,
            b_inf,
            maps: store,
        });
        self.t_scene += t1.elapsed().as_secs_f64();
        Ok(())
    }
}

/// Frames the network may run ahead of the scene (each holds one prediction, ~8 MB at 518 px).
const SCENE_QUEUE: usize = 2;

/// Runs the network over the frames of `input` on this thread and `scene` over its
/// predictions on a second one, in order, a frame apart: the scene's work (unprojection, the
/// split, the fusion, the maps) fills the cores while the network waits on its own barriers.
/// Returns the scene half and the seconds the scene was still busy after the network's last
/// frame.
fn run_streaming<'s>(
    input: &Input,
    select_frames: FrameSelect,
    network: &mut NetworkSide<'_>,
    mut scene: SceneSide<'s>,
    mut progress: impl FnMut(usize),
) -> Result<(SceneSide<'s>, f64)> {
    let (tx, rx) = std::sync::mpsc::sync_channel::<(FrameOutput, Preprocessed, Frame)>(SCENE_QUEUE);
    std::thread::scope(|sc| {
        let worker = sc.spawn(move || -> Result<SceneSide<'s>> {
            for (out, info, f) in rx {
                scene.push(&out, &info, &f)?;
            }
            Ok(scene)
        });
        let mut sent = 0;
        let fed = input.for_each_frame(select_frames, |f| -> Result<()> {
            let (out, info) = network.step(&f)?;
            // A closed channel means the scene failed: its error is the one to report.
            tx.send((out, info, f))
                .map_err(|_| PipelineError::Invalid("the scene stage stopped".into()))?;
            sent += 1;
            progress(sent);
            Ok(())
        });
        drop(tx);
        let t_wait = Instant::now();
        let scene = worker
            .join()
            .map_err(|_| PipelineError::Invalid("the scene stage panicked".into()))?;
        let waited = t_wait.elapsed().as_secs_f64();
        let scene = scene?;
        fed?;
        Ok((scene, waited))
    })
}

/// Runs the network over `input` and builds the reconstruction. `text`: the unit prompt
/// embedding. `progress(frames_done)`.
pub fn reconstruct(
    input: &Input,
    net: &NemoSplatNet,
    text: Option<&Tensor>,
    cfg: &NetworkConfig,
    progress: impl FnMut(usize),
) -> Result<Reconstruction> {
    cfg.check()?;
    let sh = net.config.gaussian_head.sh_degree;
    let mut network = NetworkSide {
        net,
        text,
        st: net.stream(cfg.cache),
        t_net: 0.0,
    };
    let scene = SceneSide {
        cfg,
        water_model: net.config.water,
        sh,
        ch: net.config.gaussian_head.output_dim(),
        spill: spill_dir()?,
        asm: SceneAssembler::new(sh, FusePolicy::Every(cfg.fuse_every.max(1)), None),
        frames: Vec::new(),
        size: (0, 0),
        median_depth: 1.0,
        t_scene: 0.0,
    };
    let select_frames = FrameSelect {
        stride: cfg.stride,
        max_frames: cfg.max_frames,
    };
    let (scene, scene_after) = run_streaming(input, select_frames, &mut network, scene, progress)?;
    let t2 = Instant::now();
    let SceneSide {
        asm,
        frames,
        size,
        median_depth,
        spill,
        mut t_scene,
        ..
    } = scene;
    let t_net = network.t_net;
    let scene = asm.finish(cfg.water_depth_rel * median_depth)?;
    let t_finish = t2.elapsed().as_secs_f64();
    t_scene += t_finish;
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
        started: std::time::Instant::now(),
        name,
        width: size.1,
        height: size.0,
        fps,
        depth_units: "relative".into(),
        tau: cfg.tau,
        frames,
        scene,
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
            ("scene after the network".into(), scene_after + t_finish),
        ],
        spill: Some(spill),
        refinement: None,
        holdout: None,
        feed_forward_thumbs: Vec::new(),
        spz: Default::default(),
        scene4d: Default::default(),
    })
}
