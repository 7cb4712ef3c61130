//! `nemosplat reconstruct INPUT --out DIR [--oracle GT_DIR]`: frames to the 4D scene and every
//! output of the paper, laid out as the dataset format (`nemosplat_pipeline::outputs`).
//! Oracle mode takes poses, depth, masks and medium from a synthetic ground-truth folder.

use anyhow::{bail, Context, Result};
use clap::Args;
use nemosplat_data::{Overwrite, Sequence};
use nemosplat_pipeline::network;
use nemosplat_pipeline::oracle::{self, OracleConfig};
use nemosplat_pipeline::outputs;
use nemosplat_pipeline::refine::MaskRefine;
use nemosplat_pipeline::refinement::{
    self, CameraRefine, Holdout, MediumInit, MediumRefine, PoseTracking, RefineConfig, SplitUpdate,
};
use std::path::PathBuf;

/// Arguments of `nemosplat reconstruct`.
#[derive(Debug, Args)]
pub struct ReconstructArgs {
    /// A folder of images, a video file, or a sequence folder.
    pub input: PathBuf,
    /// Output folder (dataset layout).
    #[arg(long)]
    pub out: PathBuf,
    /// Take poses, depth, masks and medium from this ground-truth sequence instead of the network.
    #[arg(long)]
    pub oracle: Option<PathBuf>,
    /// The network: a safetensors checkpoint, or a configuration name (tiny, small, full) to run
    /// with seeded random weights (for testing the pipeline; nothing is learned).
    #[arg(long)]
    pub model: Option<String>,
    /// Configuration of a checkpoint given to --model.
    #[arg(long, default_value = "small")]
    pub config: String,
    /// Text prompt for the dynamic mask (e.g. "fish").
    #[arg(long)]
    pub prompt: Option<String>,
    /// Embed the prompt with CLIP's text tower from this Hugging Face folder (model.safetensors,
    /// config.json, vocab.json, merges.txt) instead of the default MiniLM; the disentangler's
    /// embedding width follows the encoder.
    #[arg(long)]
    pub clip: Option<PathBuf>,
    /// Recent frames kept in the streaming cache (besides frame 0).
    #[arg(long, default_value_t = 16)]
    pub window: usize,
    /// Keep one frame in N.
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Timestamps `i / FPS` for the frames of an image folder or a video (default: a sequence's
    /// own, the sequence's when the folder is its `images/`, a video's frame rate, else one
    /// second a frame).
    #[arg(long)]
    pub fps: Option<f64>,
    /// Also render novel views at the held-out timestamps of this sequence (its `heldout/`),
    /// posed by interpolating the predicted poses of the frames around each: views between
    /// input frames, scored by `eval --split heldout`. Only timestamps are read.
    #[arg(long)]
    pub novel_stamps_from: Option<PathBuf>,
    /// Ablation: `all-static` puts every Gaussian in the static scene (no disentangler).
    #[arg(long, value_enum, default_value_t = network::Partition::Disentangler)]
    pub partition: network::Partition,
    /// Dynamic-mask threshold on the fused probability (default: the model's `fusion.tau`,
    /// 0.5 unless calibrated).
    #[arg(long)]
    pub tau: Option<f32>,
    /// Stop after this many frames.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Static fusion voxel size (depth units) in oracle mode.
    #[arg(long, default_value_t = 0.01)]
    pub voxel_size: f32,
    /// Static fusion voxel edge as a fraction of the first frame's median depth, with the
    /// network [default: 0.004, about a pixel at the median depth of a 320-pixel frame]. Larger
    /// voxels fuse more of the frames' per-pixel Gaussians: a smaller scene, faster renders.
    #[arg(long)]
    pub voxel_rel: Option<f32>,
    /// Static Gaussians' minimum size as a fraction of the voxel, in oracle mode.
    #[arg(long, default_value_t = 0.25)]
    pub voxel_sigma: f32,
    /// Oracle mode: which silhouette pixels (those with the depth of one side) join the static
    /// scene: the far side is the background strip that parallax uncovers in novel views; the
    /// near side is the foreground's rim, whose blended colour other views show as a fringe.
    #[arg(long, value_enum, default_value_t = oracle::EdgeFill::FarSide)]
    pub edge_fill: oracle::EdgeFill,
    /// Gaussian size in pixels of footprint, in oracle mode.
    #[arg(long, default_value_t = 0.2)]
    pub footprint_px: f32,
    /// Oracle mode: fraction of its depth by which a frame's own Gaussians move towards the
    /// camera (they win the depth order in their frame against fused static ones).
    #[arg(long, default_value_t = OracleConfig::default().frame_pull)]
    pub frame_pull: f32,
    /// Oracle mode: confidence (log-weight) taken off silhouette pixels in the static fusion.
    #[arg(long, default_value_t = OracleConfig::default().edge_conf_penalty)]
    pub edge_conf_penalty: f32,
    /// Oracle mode: steps of the colour fit (the colours that minimise the rendering loss for
    /// the oracle's geometry); 0 keeps each Gaussian's own pixel colour.
    #[arg(long, default_value_t = nemosplat_scene::fit::FitConfig::default().iterations)]
    pub colour_fit_steps: usize,
    /// Oracle mode: what the colour fit fits first.
    #[arg(long, value_enum, default_value_t = nemosplat_scene::fit::FitOrder::Combined)]
    pub colour_fit_order: nemosplat_scene::fit::FitOrder,
    /// Oracle mode, `--colour-fit-order combined`: weight of the static set alone against the
    /// frames' static pixels, relative to the frames as recorded.
    #[arg(long, default_value_t = nemosplat_scene::fit::FitConfig::default().static_weight)]
    pub colour_fit_static_weight: f32,
    /// Network mode: refine the dynamic probability on the frame's colour edges (guided filter)
    /// before the threshold, or use the network's, resized.
    #[arg(long, value_enum, default_value_t = MaskRefine::Guided)]
    pub mask_refine: MaskRefine,
    /// The refinement's window radius, as a fraction of the frame width.
    #[arg(long, default_value_t = nemosplat_pipeline::network::NetworkConfig::default().mask_refine_radius)]
    pub mask_refine_radius: f32,
    /// The refinement's ridge (a colour variance; colours in [0, 1]).
    #[arg(long, default_value_t = nemosplat_pipeline::network::NetworkConfig::default().mask_refine_eps)]
    pub mask_refine_eps: f32,
    /// Test-time refinement: optimise the scene, its medium and the cameras against the
    /// recorded frames through the rasterizer and the formation model (network mode).
    #[arg(long)]
    pub refine: bool,
    #[command(flatten)]
    pub refinement: RefineFlags,
    /// Also write the static scene as Niantic's `.spz` (version 3), `scene/static.spz`.
    #[arg(long)]
    pub spz: bool,
    /// Also write every Gaussian in one PLY with Spacetime-Gaussians temporal properties,
    /// `scene/scene4d.ply` (a second copy of `static.ply` and `dynamic/`).
    #[arg(long)]
    pub scene4d: bool,
    /// Replace OUT if it exists (only once the new reconstruction is complete).
    #[arg(long)]
    pub force: bool,
}

/// Runs `nemosplat reconstruct`.
pub fn run(a: &ReconstructArgs) -> Result<()> {
    let overwrite = if a.force {
        Overwrite::Replace
    } else {
        Overwrite::Refuse
    };
    if a.out.exists() && !a.force {
        bail!(
            "{} already exists (pass --force to replace it)",
            a.out.display()
        );
    }
    let Some(gt_dir) = &a.oracle else {
        return run_network(a, overwrite);
    };
    let gt = Sequence::open(gt_dir)
        .with_context(|| format!("opening the oracle {}", gt_dir.display()))?;
    let input = open_input(a)?;
    if input.path() != gt.root.as_path() && !matches!(input, nemosplat_data::Input::Sequence(_)) {
        tracing::warn!(
            "oracle mode reads the recorded frames of the ground truth; INPUT is only checked"
        );
    }
    let cfg = OracleConfig {
        voxel_size: a.voxel_size,
        voxel_sigma: a.voxel_sigma,
        footprint_px: a.footprint_px,
        frame_pull: a.frame_pull,
        edge_conf_penalty: a.edge_conf_penalty,
        edge_fill: a.edge_fill,
        colour_fit: (a.colour_fit_steps > 0).then(|| nemosplat_scene::fit::FitConfig {
            iterations: a.colour_fit_steps,
            order: a.colour_fit_order,
            static_weight: a.colour_fit_static_weight,
            ..Default::default()
        }),
        ..OracleConfig::default()
    };
    let t0 = std::time::Instant::now();
    let steal = nemosplat_splat::simd::StealMeter::start();
    let mut rec = oracle::reconstruct(&gt, &cfg)?;
    rec.started = t0;
    if a.spz {
        rec.spz = outputs::SpzOutput::On;
    }
    if a.scene4d {
        rec.scene4d = outputs::Scene4dOutput::On;
    }
    let summary = write_with_progress(&rec, &a.out, overwrite)?;
    let pred = Sequence::open(&a.out)?;
    let scores = oracle::score(&pred, &gt)?;
    let total = t0.elapsed().as_secs_f64();
    println!(
        "{}: {} frames, {} static Gaussians; {:.2} s ({:.3} s/frame), peak heap {:.0} MiB, {}",
        a.out.display(),
        summary.frames,
        summary.static_gaussians,
        total,
        total / summary.frames.max(1) as f64,
        crate::alloc::peak() as f64 / (1024.0 * 1024.0),
        steal.short()
    );
    println!(
        "oracle: re-rendered I_obs {:.2} dB, J {:.2} dB (on {:.1} % of pixels), static novel views {}",
        scores.observed_psnr,
        scores.clean_psnr,
        100.0 * scores.clean_coverage,
        scores.static_novel_psnr.map_or("-".into(), |p| format!("{p:.2} dB"))
    );
    let sj = serde_json::to_vec_pretty(
        &serde_json::json!({ "oracle_scores": scores, "seconds": total }),
    )?;
    nemosplat_data::io::write_atomic(&a.out.join("oracle_scores.json"), &sj)?;
    Ok(())
}

fn run_network(a: &ReconstructArgs, overwrite: Overwrite) -> Result<()> {
    use nemosplat_pipeline::network::NetworkConfig;
    let model = match &a.model {
        Some(m) => m.clone(),
        None => {
            let p = default_model_path();
            if !p.is_file() {
                bail!(
                    "the shipped model {} is missing (scripts/train_default.sh trains it): pass --model PATH (a checkpoint), --model small (random weights, to test the pipeline) or --oracle GT_DIR",
                    p.display()
                );
            }
            p.display().to_string()
        }
    };
    let model = &model;
    // Check the inputs before any output is touched.
    let input = open_input(a)?;
    let novel_stamps = match &a.novel_stamps_from {
        None => None,
        Some(dir) => {
            let seq = nemosplat_data::Sequence::open(dir)
                .with_context(|| format!("reading {}", dir.display()))?;
            let held = seq
                .heldout()?
                .with_context(|| format!("{} has no heldout/ views", dir.display()))?;
            Some(
                held.meta
                    .frames
                    .iter()
                    .map(|f| f.stamp)
                    .collect::<Vec<f64>>(),
            )
        }
    };
    let t0 = std::time::Instant::now();
    let steal = nemosplat_splat::simd::StealMeter::start();
    let resolved = nemosplat_model::resolve::resolve(&nemosplat_model::resolve::ModelRequest {
        model,
        config: &a.config,
        prompt: a.prompt.as_deref(),
        clip: a.clip.as_deref(),
    })?;
    if resolved.random_weights {
        tracing::warn!(config = %model, "random weights: the outputs exercise the pipeline, they mean nothing");
        eprintln!(
            "warning: --model {model}: seeded random weights (pipeline test; nothing is learned)"
        );
    }
    let (net, cfg, beside, text) = (
        resolved.net,
        resolved.config,
        resolved.config_file,
        resolved.text,
    );
    let load_s = t0.elapsed().as_secs_f64();
    let ncfg = NetworkConfig {
        cache: nemosplat_model::CachePolicy::Window { recent: a.window },
        stride: a.stride,
        max_frames: a.max_frames,
        partition: a.partition,
        tau: a.tau.unwrap_or(cfg.fusion.tau),
        mask_refine: a.mask_refine,
        mask_refine_radius: a.mask_refine_radius,
        mask_refine_eps: a.mask_refine_eps,
        holdout_every: a.refinement.holdout_every,
        voxel_rel: a.voxel_rel.unwrap_or(NetworkConfig::default().voxel_rel),
        ..NetworkConfig::default()
    };
    ncfg.check()
        .context("--voxel-rel / --mask-refine-radius / --mask-refine-eps / --holdout-every")?;
    let rcfg = refine_config(&a.refinement)?;
    rcfg.check()?;
    nemosplat_scene::partition::check_tau(ncfg.tau).with_context(|| match a.tau {
        Some(_) => "--tau".to_string(),
        None => format!(
            "fusion.tau of {}",
            beside
                .as_ref()
                .map_or("the configuration".into(), |p| p.display().to_string())
        ),
    })?;
    let bar = crate::progress::bar("frames");
    let mut rec = network::reconstruct(&input, &net, text.as_ref(), &ncfg, |n| {
        bar.set_position(n as u64)
    })?;
    if let Some(p) = &a.prompt {
        rec.provenance["prompt_text"] = serde_json::json!(p);
    }
    bar.finish_and_clear();
    refine_and_hold_out(a, &input, &ncfg, &rcfg, &mut rec)?;
    if let Some(st) = &novel_stamps {
        rec.novel_views = outputs::novel_views_at(&rec, st);
    }
    if a.spz {
        rec.spz = outputs::SpzOutput::On;
    }
    if a.scene4d {
        rec.scene4d = outputs::Scene4dOutput::On;
    }
    rec.timings.insert(0, ("load model".into(), load_s));
    rec.started = t0;
    let n = rec.frames.len();
    let net_s = rec
        .timings
        .iter()
        .find(|(k, _)| k == "network")
        .map_or(0.0, |t| t.1);
    let summary = write_with_progress(&rec, &a.out, overwrite)?;
    let total = t0.elapsed().as_secs_f64();
    println!(
        "{}: {} frames, {} static Gaussians; network {:.3} s/frame, total {:.2} s ({:.3} s/frame), peak heap {:.0} MiB, {}",
        a.out.display(),
        n,
        summary.static_gaussians,
        net_s / n.max(1) as f64,
        total,
        total / n.max(1) as f64,
        crate::alloc::peak() as f64 / (1024.0 * 1024.0),
        steal.short()
    );
    Ok(())
}

/// The input, with `--fps` applied.
fn open_input(a: &ReconstructArgs) -> Result<nemosplat_data::Input> {
    let input = nemosplat_data::Input::open(&a.input)
        .with_context(|| format!("reading {}", a.input.display()))?;
    Ok(match a.fps {
        Some(fps) => input.with_fps(fps)?,
        None => input,
    })
}

/// The refinement's options, shared by `reconstruct --refine` and `refine`.
#[derive(Debug, Clone, Args)]
pub struct RefineFlags {
    /// Hold out frames i with i % K == K / 2 (K >= 2): never fitted, only their pose; rendered
    /// and scored against their recording in `holdout/`.
    #[arg(long)]
    pub holdout_every: Option<usize>,
    /// The refinement's settings as TOML (the fields of `RefineConfig`; missing ones keep
    /// their defaults); the flags below override it.
    #[arg(long)]
    pub refine_config: Option<PathBuf>,
    /// Refinement steps (one frame each) [default: 1400, half of them at half size: ~124 s end
    /// to end for 48 frames at 320x240 on the 2-core Zen 4 of docs/BENCHMARKS.md in an
    /// ordinary hour, over 180 s in its slow ones; 1050 takes 70 % of the refinement's time].
    #[arg(long)]
    pub refine_steps: Option<usize>,
    /// Stop the refinement after this many seconds.
    #[arg(long)]
    pub refine_time: Option<f64>,
    /// Seed of the refinement's frame order and densification.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Ablations of the refinement: camera refinement, the medium, the split update.
    /// [default: on]
    #[arg(long, value_enum)]
    pub refine_camera: Option<ToggleArg>,
    /// [default: on]
    #[arg(long, value_enum)]
    pub refine_medium: Option<ToggleArg>,
    /// The multi-view split update: `to-static` (dynamic Gaussians the neighbouring frames
    /// agree with join the static set; `on` is its old name), `to-dynamic` (pixels they
    /// contradict get dynamic Gaussians), `both`, `off` [default: to-dynamic].
    #[arg(long, value_enum)]
    pub refine_split: Option<SplitUpdate>,
    /// Frame-to-frame pose tracking before the refinement, with the static set rebuilt in the
    /// tracked poses: `direct` (image alignment, follows fast motion), `photometric` (the
    /// rasterizer's pose gradient alone, slow paths), `off` (the network's poses and static set
    /// are the start) [default: direct; never with --refine-camera off].
    #[arg(long, value_enum)]
    pub refine_track: Option<PoseTracking>,
    /// Where the refined medium starts: `veiling-light` (B_inf from the recorded open water,
    /// the betas the network's), `estimated` (also backscatter from the darkest pixels and
    /// attenuation from the signal's fall with depth) or the `network`'s maps [default:
    /// veiling-light].
    #[arg(long, value_enum)]
    pub refine_medium_init: Option<MediumInit>,
}

/// An ablation switch.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ToggleArg {
    On,
    Off,
}

/// The refinement's configuration: the TOML file if given, then the flags.
pub fn refine_config(a: &RefineFlags) -> Result<RefineConfig> {
    let mut c = match &a.refine_config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str::<RefineConfig>(&text)
                .with_context(|| format!("{}: not a refinement configuration", p.display()))?
        }
        None => RefineConfig::default(),
    };
    if let Some(n) = a.refine_steps {
        c.steps = n;
    }
    if a.refine_time.is_some() {
        c.time_limit_s = a.refine_time;
    }
    c.seed = a.seed;
    let on = |t: ToggleArg| t == ToggleArg::On;
    if let Some(t) = a.refine_camera {
        c.camera = if on(t) {
            CameraRefine::PosesAndFocal
        } else {
            CameraRefine::Off
        };
    }
    if let Some(t) = a.refine_medium {
        c.medium = if on(t) {
            MediumRefine::Physical
        } else {
            MediumRefine::Off
        };
    }
    if let Some(t) = a.refine_track {
        c.track = t;
    }
    if let Some(m) = a.refine_medium_init {
        c.medium_init = m;
    }
    if let Some(s) = a.refine_split {
        c.split = s;
    }
    Ok(c)
}

/// The refinement and the held-out frames' poses and scores, on the recorded frames read again.
fn refine_and_hold_out(
    a: &ReconstructArgs,
    input: &nemosplat_data::Input,
    ncfg: &nemosplat_pipeline::network::NetworkConfig,
    rcfg: &RefineConfig,
    rec: &mut outputs::Reconstruction,
) -> Result<()> {
    let holdout = a.refinement.holdout_every.map(Holdout::new).transpose()?;
    if !a.refine && holdout.is_none() {
        return Ok(());
    }
    let select = nemosplat_data::FrameSelect {
        stride: ncfg.stride,
        max_frames: ncfg.max_frames,
    };
    let recorded = read_recorded(input, select)?;
    refine_and_score(a.refine, holdout, rcfg, &recorded, rec)
}

/// The recorded frames of `input`, `[H, W, 3]` each.
pub fn read_recorded(
    input: &nemosplat_data::Input,
    select: nemosplat_data::FrameSelect,
) -> Result<Vec<Vec<f32>>> {
    let mut recorded = Vec::new();
    input.for_each_frame(select, |f| -> nemosplat_data::Result<()> {
        recorded.push(f.rgb.data);
        Ok(())
    })?;
    Ok(recorded)
}

/// Refines `rec` (when `refine`) and fits and scores the held-out frames (when `holdout`).
pub fn refine_and_score(
    refine: bool,
    holdout: Option<Holdout>,
    rcfg: &RefineConfig,
    recorded: &[Vec<f32>],
    rec: &mut outputs::Reconstruction,
) -> Result<()> {
    if refine {
        let bar = crate::progress::refine_bar(rcfg.steps);
        let t0 = std::time::Instant::now();
        let report = refinement::refine(rec, recorded, holdout, rcfg, |s, _, loss| {
            bar.set_position(s as u64);
            bar.set_message(format!("loss {loss:.4}"));
        })?;
        bar.finish_and_clear();
        rec.timings
            .push(("refinement".into(), t0.elapsed().as_secs_f64()));
        rec.provenance["refinement"] = serde_json::to_value(rcfg)?;
        rec.refinement = Some(report);
    } else if let Some(h) = holdout {
        let t0 = std::time::Instant::now();
        refinement::fit_holdout_only(rec, recorded, h, rcfg)?;
        rec.timings
            .push(("held-out poses".into(), t0.elapsed().as_secs_f64()));
    }
    if let Some(h) = holdout {
        use nemosplat_eval::lpips::{default_weights_dir, Lpips, LpipsNet};
        let lp = Lpips::load(LpipsNet::Alex, &default_weights_dir()).ok();
        if lp.is_none() {
            eprintln!(
                "warning: no LPIPS weights (scripts/fetch_lpips.sh): held-out LPIPS not scored"
            );
        }
        rec.holdout = Some(nemosplat_pipeline::holdout::score(
            rec,
            recorded,
            h,
            lp.as_ref(),
        )?);
    }
    Ok(())
}

/// The shipped default model: `$NEMOSPLAT_MODEL`, else `models/small/model.safetensors.gz` of the
/// source tree the binary was built from.
pub fn default_model_path() -> PathBuf {
    match std::env::var_os("NEMOSPLAT_MODEL") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../models/small/model.safetensors.gz"
        )),
    }
}

/// Writes the reconstruction with a progress bar.
pub fn write_with_progress(
    rec: &outputs::Reconstruction,
    out: &std::path::Path,
    overwrite: Overwrite,
) -> Result<outputs::Summary> {
    let bar = crate::progress::bar("write");
    let summary = outputs::write(rec, out, overwrite, |d, t| {
        bar.set_length(t as u64);
        bar.set_position(d as u64);
    })?;
    bar.finish_and_clear();
    Ok(summary)
}
