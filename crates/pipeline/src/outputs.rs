//! Writing a reconstruction in the dataset layout (docs/DATASET.md), so `nemosplat eval --pred
//! OUT --gt GT` scores it directly: `images/` the re-rendered `I_obs`, `clean/` the restored
//! `J_GS`, `static/` the static scene alone, `depth/` and `confidence/`, `masks/`, per-pixel
//! `medium/`, poses (TUM, COLMAP), `heldout/` novel views when poses for them are given, plus
//! `scene/static.ply`, `scene/dynamic/NNNN.ply`, `scene/scene4d.ply` (every Gaussian with a
//! temporal centre and scale: Spacetime-Gaussians style, static ones timeless), `media.json`,
//! `summary.json` and `report.md` with a contact sheet. All staged and renamed at the end.

use crate::Result;
use nemosplat_data::format::{frame_name, DepthMeta, FrameMeta, Intrinsics, HELDOUT_DIR};
use nemosplat_data::io::{write_f32_safetensors, write_rgb_png};
use nemosplat_data::poses::Mat4;
use nemosplat_data::{Layer, MaskKind, Overwrite, SequenceMeta, SequenceWriter};
use nemosplat_medium::Medium;
use nemosplat_scene::scene4d::{Scene4D, Water};
use nemosplat_splat::ply::{write_ply_with, PlyFormat};
use nemosplat_splat::Camera;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The per-pixel maps predicted for one frame, at the output size.
#[derive(Clone, Debug)]
pub struct FrameMaps {
    /// `[H, W]`.
    pub depth: Vec<f32>,
    pub confidence: Option<Vec<f32>>,
    /// `[H, W]` in [0, 1].
    pub dynamic_prob: Vec<f32>,
    /// With a prompt, the fusion's inputs `(P_dyn, P_sem)`, each `[H, W]` in [0, 1].
    pub prompt_maps: Option<(Vec<f32>, Vec<f32>)>,
    /// `[H, W]` true on open water.
    pub water: Vec<bool>,
    pub medium: Medium,
    /// `[H, W, 3]`: the recorded frame with the water removed (formation model inverted with
    /// `medium` and `depth`; black on open water), when the input frame was at hand.
    pub restored: Option<Vec<f32>>,
}

/// Where a frame's maps are kept until the frames are rendered at the end: in memory (oracle
/// mode, small inputs), or spilled to a temporary file so that memory does not grow with the
/// length of the video.
#[derive(Clone, Debug)]
pub enum MapsStore {
    Memory(Box<FrameMaps>),
    Spilled(PathBuf),
}

impl MapsStore {
    /// Writes `maps` to `path` (float32 safetensors) and returns the handle.
    pub fn spill(maps: &FrameMaps, path: &Path) -> Result<MapsStore> {
        let (w, h) = (maps.medium.width, maps.medium.height);
        let water: Vec<f32> = maps
            .water
            .iter()
            .map(|&b| if b { 1.0 } else { 0.0 })
            .collect();
        let conf = maps.confidence.clone().unwrap_or_default();
        // Optional maps are stored as empty tensors beside a 0 / 1 flag.
        let flag = |b: bool| [if b { 1.0f32 } else { 0.0 }];
        let has = flag(maps.confidence.is_some());
        let has_prompt = flag(maps.prompt_maps.is_some());
        let has_restored = flag(maps.restored.is_some());
        let (base, sem) = maps.prompt_maps.clone().unwrap_or_default();
        let restored = maps.restored.clone().unwrap_or_default();
        write_f32_safetensors(
            path,
            &[
                ("depth", vec![h, w], &maps.depth),
                ("confidence", vec![conf.len()], &conf),
                ("has_confidence", vec![1], &has),
                ("dynamic_prob", vec![h, w], &maps.dynamic_prob),
                ("has_prompt", vec![1], &has_prompt),
                ("dynamic_base_prob", vec![base.len()], &base),
                ("semantic_prob", vec![sem.len()], &sem),
                ("water", vec![h, w], &water),
                ("has_restored", vec![1], &has_restored),
                ("restored", vec![restored.len()], &restored),
                ("beta_d", vec![h, w, 3], &maps.medium.beta_d),
                ("beta_b", vec![h, w, 3], &maps.medium.beta_b),
                ("b_inf", vec![3], &maps.medium.b_inf),
            ],
        )?;
        Ok(MapsStore::Spilled(path.to_path_buf()))
    }

    /// The maps of a `w x h` frame.
    pub fn load(&self, w: usize, h: usize) -> Result<FrameMaps> {
        match self {
            MapsStore::Memory(m) => Ok((**m).clone()),
            MapsStore::Spilled(p) => {
                let r = |k: &str, s: &[usize]| nemosplat_data::io::read_f32_tensor(p, k, s);
                let has = r("has_confidence", &[1])?[0] > 0.5;
                let b = r("b_inf", &[3])?;
                Ok(FrameMaps {
                    depth: r("depth", &[h, w])?,
                    confidence: if has {
                        Some(r("confidence", &[h * w])?)
                    } else {
                        None
                    },
                    dynamic_prob: r("dynamic_prob", &[h, w])?,
                    prompt_maps: if r("has_prompt", &[1])?[0] > 0.5 {
                        Some((
                            r("dynamic_base_prob", &[h * w])?,
                            r("semantic_prob", &[h * w])?,
                        ))
                    } else {
                        None
                    },
                    water: r("water", &[h, w])?.iter().map(|&v| v > 0.5).collect(),
                    medium: Medium {
                        width: w,
                        height: h,
                        beta_d: r("beta_d", &[h, w, 3])?,
                        beta_b: r("beta_b", &[h, w, 3])?,
                        b_inf: [b[0], b[1], b[2]],
                    },
                    restored: if r("has_restored", &[1])?[0] > 0.5 {
                        Some(r("restored", &[h * w * 3])?)
                    } else {
                        None
                    },
                })
            }
        }
    }
}

/// A temporary folder removed when the last handle is dropped.
#[derive(Debug)]
pub struct SpillDir(pub PathBuf);

impl Drop for SpillDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// What was predicted for one frame.
#[derive(Clone, Debug)]
pub struct FramePrediction {
    pub name: String,
    pub stamp: f64,
    pub cam_from_world: Mat4,
    pub intrinsics: Intrinsics,
    pub b_inf: [f32; 3],
    pub maps: MapsStore,
}

/// A novel view to render (e.g. the held-out poses of a synthetic sequence).
#[derive(Clone, Debug)]
pub struct NovelView {
    pub name: String,
    pub stamp: f64,
    pub camera: Camera<f32>,
}

/// Everything `reconstruct` writes.
#[derive(Clone, Debug)]
pub struct Reconstruction {
    pub name: String,
    pub width: usize,
    pub height: usize,
    pub fps: f64,
    pub depth_units: String,
    pub tau: f32,
    pub frames: Vec<FramePrediction>,
    pub scene: Scene4D,
    pub novel_views: Vec<NovelView>,
    pub provenance: serde_json::Value,
    /// Seconds spent before writing, by phase.
    pub timings: Vec<(String, f64)>,
    /// When the work began (the command sets its own start): `summary.json`'s `total`.
    pub started: Instant,
    /// Where spilled frame maps live (removed with the reconstruction).
    pub spill: Option<std::sync::Arc<SpillDir>>,
    /// The test-time refinement's report, when it ran.
    pub refinement: Option<crate::refinement::RefineReport>,
    /// Held-out frames' renders and scores, when frames were held out.
    pub holdout: Option<crate::holdout::HoldoutScores>,
    /// The feed-forward `I_obs` and `J_GS` of the contact sheet's frames, kept before the
    /// refinement replaced the scene (the sheet shows both).
    pub feed_forward_thumbs: Vec<(usize, [Vec<f32>; 2])>,
    /// Whether `scene/static.spz` is written beside `scene/static.ply`.
    pub spz: SpzOutput,
    /// Whether `scene/scene4d.ply` is written.
    pub scene4d: Scene4dOutput,
}

/// `reconstruct --scene4d`: also every Gaussian in one PLY with Spacetime-Gaussians temporal
/// properties (`scene/scene4d.ply`). Off by default: it repeats `static.ply` and `dynamic/`
/// byte for byte (423 MB more for the demo's 1.1 M-Gaussian Coral scene, 5 s of writing).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Scene4dOutput {
    #[default]
    Off,
    On,
}

/// `reconstruct --spz`: the static scene also as Niantic's `.spz` (version 3; the viewer loads
/// it, about a tenth of the PLY).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SpzOutput {
    #[default]
    Off,
    On,
}

/// The frames the contact sheet shows: first, middle, last.
pub fn contact_frames(n: usize) -> Vec<usize> {
    let mut v = vec![0, n / 2, n.saturating_sub(1)];
    v.dedup();
    v
}

/// The contact sheet's frames at most this wide.
const SHEET_FRAME_WIDTH: usize = 480;

/// The size a `w x h` frame has in the contact sheet.
fn thumb_size(w: usize, h: usize) -> (usize, usize) {
    if w <= SHEET_FRAME_WIDTH {
        (w, h)
    } else {
        let th = ((h * SHEET_FRAME_WIDTH) as f64 / w as f64).round() as usize;
        (SHEET_FRAME_WIDTH, th.max(1))
    }
}

/// `summary.json`.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub name: String,
    pub frames: usize,
    pub width: usize,
    pub height: usize,
    pub static_gaussians: usize,
    pub dynamic_gaussians_mean: f64,
    pub novel_views: usize,
    pub timings_s: Vec<(String, f64)>,
    pub outputs: Vec<String>,
    /// The refinement's loss curve and counts (only when it ran).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub refinement: Option<crate::refinement::RefineReport>,
    /// Held-out frames' scores (only when frames were held out).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub holdout: Option<crate::holdout::HoldoutMean>,
}

fn gray(v: &[f32], lo: f32, hi: f32) -> Vec<f32> {
    v.iter()
        .flat_map(|&x| {
            let t = if hi > lo {
                ((x - lo) / (hi - lo)).clamp(0.0, 1.0)
            } else {
                0.0
            };
            [t, t, t]
        })
        .collect()
}

/// A contact sheet: rows of frames, columns of images `[H, W, 3]` of one size.
fn contact_sheet(rows: &[Vec<Vec<f32>>], w: usize, h: usize) -> (Vec<f32>, usize, usize) {
    let cols = rows.first().map_or(0, |r| r.len());
    let (sw, sh) = (cols * w, rows.len() * h);
    let mut out = vec![1.0f32; 3 * sw * sh];
    for (ri, row) in rows.iter().enumerate() {
        for (ci, img) in row.iter().enumerate() {
            for y in 0..h {
                let dst = 3 * ((ri * h + y) * sw + ci * w);
                out[dst..dst + 3 * w].copy_from_slice(&img[3 * y * w..3 * (y + 1) * w]);
            }
        }
    }
    (out, sw, sh)
}

fn nearest_frame(frames: &[FramePrediction], stamp: f64) -> usize {
    let mut best = 0;
    for (i, f) in frames.iter().enumerate() {
        if (f.stamp - stamp).abs() < (frames[best].stamp - stamp).abs() {
            best = i;
        }
    }
    best
}

/// What one written frame leaves for the files written after all frames.
struct FrameWritten {
    /// The frame's `media.json` entry.
    media: serde_json::Value,
    /// The frame's contact-sheet row, for the first, middle and last frame.
    thumbs: Option<Vec<Vec<f32>>>,
    /// Its `sequence.json` entry and pose, pushed in frame order once written.
    meta: FrameMeta,
    cam_from_world: Mat4,
}

/// Mean of `[N, 3]` values per channel.
fn mean3(v: &[f32]) -> [f32; 3] {
    let n = (v.len() / 3).max(1) as f32;
    let mut m = [0f32; 3];
    for p in v.chunks_exact(3) {
        for c in 0..3 {
            m[c] += p[c] / n;
        }
    }
    m
}

/// Frame `i`: its renders (`images/`, `clean/`, `static/`), the recorded frame restored, depth,
/// confidence, masks, probabilities and medium, and its pose.
fn write_frame(
    writer: &SequenceWriter,
    rec: &Reconstruction,
    i: usize,
    k0: Intrinsics,
) -> Result<FrameWritten> {
    let (w, h) = (rec.width, rec.height);
    let f = &rec.frames[i];
    let dir = writer.staging_dir().to_path_buf();
    let name = frame_name(i);
    let m = f.maps.load(w, h)?;
    let camera = &rec.scene.frames[i].camera;
    let (r, st) = rec
        .scene
        .render_with_static(camera, i, Water::With, Some(&m.medium))?;
    let observed = r.observed.clone().unwrap_or_default();
    writer.write_rgb(Layer::Images, &name, &observed)?;
    writer.write_rgb(Layer::Clean, &name, &r.clean)?;
    writer.write_rgb(Layer::Static, &name, &st.clean)?;
    if let Some(j) = &m.restored {
        writer.write_rgb(Layer::Restored, &name, j)?;
    }
    writer.write_depth(&name, &m.depth, Some(&m.water))?;
    if let Some(c) = &m.confidence {
        write_f32_safetensors(
            &dir.join("confidence").join(format!("{name}.safetensors")),
            &[("confidence", vec![h, w], c)],
        )?;
    }
    let dm: Vec<bool> = m.dynamic_prob.iter().map(|&p| p >= rec.tau).collect();
    writer.write_mask(MaskKind::Dynamic, &name, &dm)?;
    writer.write_dynamic_prob(&name, &m.dynamic_prob)?;
    if let Some((base, sem)) = &m.prompt_maps {
        writer.write_prompt_maps(&name, base, sem)?;
    }
    writer.write_mask(MaskKind::Water, &name, &m.water)?;
    writer.write_medium(&name, &m.medium)?;
    let media = serde_json::json!({
        "name": name, "stamp": f.stamp, "b_inf": m.medium.b_inf,
        "beta_d_mean": mean3(&m.medium.beta_d), "beta_b_mean": mean3(&m.medium.beta_b),
    });
    let n = rec.frames.len();
    let (tw, th) = thumb_size(w, h);
    let small = |v: &[f32]| crate::refinement::resize_area(v, w, h, 3, tw, th);
    let ff = rec.feed_forward_thumbs.iter().find(|t| t.0 == i);
    let thumbs = (i == 0 || i == n / 2 || i + 1 == n).then(|| {
        let dmax = m
            .depth
            .iter()
            .zip(&m.water)
            .filter(|(_, &wt)| !wt)
            .map(|(&d, _)| d)
            .fold(0.0f32, f32::max);
        let water: Vec<f32> = m.water.iter().map(|&x| if x { 1.0 } else { 0.0 }).collect();
        let mut row = Vec::new();
        if let Some((_, [obs, clean])) = ff {
            row.push(small(obs));
            row.push(small(clean));
        }
        row.extend([
            small(&observed),
            small(&r.clean),
            small(&st.clean),
            small(&gray(&m.depth, 0.0, dmax)),
            small(&gray(&m.dynamic_prob, 0.0, 1.0)),
            small(&gray(&water, 0.0, 1.0)),
        ]);
        row
    });
    Ok(FrameWritten {
        media,
        thumbs,
        meta: FrameMeta {
            name,
            stamp: f.stamp,
            b_inf: Some(f.b_inf),
            intrinsics: (f.intrinsics != k0).then_some(f.intrinsics),
        },
        cam_from_world: f.cam_from_world,
    })
}

/// Runs `job(i)` for `i` in `0..n`, as many at once as there are rayon threads (each job's
/// renders are parallel too; running frames side by side also overlaps one frame's PNG
/// encoding, which is serial, with another's rendering), and returns the results in order.
/// At most that many frames' buffers are alive at once. The first error stops it.
fn in_parallel_chunks<T: Send>(
    n: usize,
    job: impl Fn(usize) -> Result<T> + Sync,
    mut done: impl FnMut(usize, T) -> Result<()>,
) -> Result<()> {
    use rayon::prelude::*;
    let width = rayon::current_num_threads().max(1);
    let mut start = 0;
    while start < n {
        let end = (start + width).min(n);
        let results: Vec<Result<T>> = (start..end).into_par_iter().map(&job).collect();
        for (i, r) in (start..end).zip(results) {
            done(i, r?)?;
        }
        start = end;
    }
    Ok(())
}

/// The novel views as a nested sequence `heldout/`: each rendered with the dynamic set and the
/// medium of the frame nearest in time.
fn write_novel_views(
    writer: &mut SequenceWriter,
    rec: &Reconstruction,
    meta: SequenceMeta,
    k0: Intrinsics,
    mut progress: impl FnMut(usize),
) -> Result<()> {
    let (w, h) = (rec.width, rec.height);
    let mut held = writer.nested(HELDOUT_DIR, meta)?;
    let write_view = |i: usize| -> Result<(FrameMeta, Mat4)> {
        let v = &rec.novel_views[i];
        let name = frame_name(i);
        let near = nearest_frame(&rec.frames, v.stamp);
        let medium = rec.frames[near].maps.load(w, h)?.medium;
        let (full, st) =
            rec.scene
                .render_with_static(&v.camera, near, Water::With, Some(&medium))?;
        held.write_rgb(
            Layer::Images,
            &name,
            &full.observed.clone().unwrap_or_default(),
        )?;
        held.write_rgb(Layer::Clean, &name, &full.clean)?;
        held.write_rgb(Layer::Static, &name, &st.clean)?;
        let k = Intrinsics {
            fx: v.camera.fx as f64,
            fy: v.camera.fy as f64,
            cx: v.camera.cx as f64,
            cy: v.camera.cy as f64,
        };
        let m = v.camera.cam_from_world.map(|r| r.map(|x| x as f64));
        let meta = FrameMeta {
            name,
            stamp: v.stamp,
            b_inf: Some(medium.b_inf),
            intrinsics: (k != k0).then_some(k),
        };
        Ok((meta, m))
    };
    let mut metas = Vec::with_capacity(rec.novel_views.len());
    in_parallel_chunks(rec.novel_views.len(), write_view, |i, fm| {
        metas.push(fm);
        progress(i + 1);
        Ok(())
    })?;
    for (meta, m) in metas {
        held.push_frame(meta, m);
    }
    held.finish()?;
    Ok(())
}

/// `scene/static.ply`, `scene/dynamic/NNNNNN.ply` and `scene/scene4d.ply` (every Gaussian with a
/// temporal centre and scale, static ones timeless).
fn write_scene_plys(
    sd: &Path,
    scene: &Scene4D,
    spz: SpzOutput,
    scene4d: Scene4dOutput,
) -> Result<()> {
    let ply = |path: &Path, g: &nemosplat_splat::Gaussians<f32>| ply_file(path, g, &[]);
    ply(&sd.join("static.ply"), scene.static_splat())?;
    if spz == SpzOutput::On {
        nemosplat_splat::spz::write_spz(&sd.join("static.spz"), scene.static_splat())
            .map_err(nemosplat_scene::SceneError::from)?;
    }
    for (i, d) in scene.dynamic.iter().enumerate() {
        ply(
            &sd.join("dynamic").join(format!("{}.ply", frame_name(i))),
            &d.to_splat(),
        )?;
    }
    if scene4d == Scene4dOutput::On {
        write_scene4d_ply(&sd.join("scene4d.ply"), scene)?;
    }
    Ok(())
}

/// Every Gaussian in one PLY with `trbf_center` (the normalised time of a dynamic Gaussian's
/// frame) and `trbf_scale` (half a frame); static ones at 0.5 with scale 1e6 (always visible).
fn write_scene4d_ply(path: &Path, scene: &Scene4D) -> Result<()> {
    let mut all = scene.static_set().clone();
    let n_frames = scene.dynamic.len().max(1) as f32;
    let mut t_center = vec![0.5f32; scene.static_set().len()];
    let mut t_scale = vec![1e6f32; scene.static_set().len()];
    for (i, d) in scene.dynamic.iter().enumerate() {
        all.extend(d)?;
        t_center.extend(std::iter::repeat_n((i as f32 + 0.5) / n_frames, d.len()));
        t_scale.extend(std::iter::repeat_n(0.5 / n_frames, d.len()));
    }
    ply_file(
        path,
        &all.to_splat(),
        &[("trbf_center", &t_center), ("trbf_scale", &t_scale)],
    )
}

/// A binary little-endian PLY of `g` (and `extra` properties) at `path`, its folder created,
/// written atomically a chunk of rows at a time.
fn ply_file(
    path: &Path,
    g: &nemosplat_splat::Gaussians<f32>,
    extra: &[(&str, &[f32])],
) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|source| nemosplat_data::DataError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
    }
    write_ply_with(path, g, PlyFormat::BinaryLittleEndian, extra)
        .map_err(nemosplat_scene::SceneError::from)?;
    Ok(())
}

/// Pretty JSON of `value`, written atomically.
fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    let bytes = serde_json::to_vec_pretty(value)
        .map_err(|e| crate::PipelineError::Invalid(e.to_string()))?;
    Ok(nemosplat_data::io::write_atomic(path, &bytes)?)
}

/// The outputs `summary.json` lists: the fixed ones, then the optional ones present in `dir`.
fn output_list(dir: &Path, rec: &Reconstruction) -> Vec<String> {
    const FIXED: [&str; 15] = [
        "images/",
        "clean/",
        "static/",
        "depth/",
        "masks/dynamic/",
        "masks/dynamic_prob/",
        "masks/water/",
        "medium/",
        "poses/tum.txt",
        "poses/colmap/",
        "scene/static.ply",
        "scene/dynamic/",
        "media.json",
        "summary.json",
        "report.md",
    ];
    let mut out: Vec<String> = FIXED.iter().map(|s| s.to_string()).collect();
    for opt in [
        "confidence/",
        "restored/",
        "scene/static.spz",
        "scene/scene4d.ply",
    ] {
        if dir.join(opt).exists() {
            out.push(opt.into());
        }
    }
    if dir.join("masks/semantic_prob").is_dir() {
        out.push("masks/dynamic_base_prob/".into());
        out.push("masks/semantic_prob/".into());
    }
    if !rec.novel_views.is_empty() {
        out.push("heldout/".into());
    }
    if rec.holdout.is_some() {
        out.push("holdout/".into());
    }
    out
}

/// `report/refinement_loss.png`: the refinement's loss, L1 and 1 - SSIM against the step.
fn write_refinement_curve(dir: &Path, rec: &Reconstruction) -> Result<()> {
    let Some(r) = &rec.refinement else {
        return Ok(());
    };
    let pick = |f: fn(&(usize, f64, f64, f64)) -> f64| -> Vec<(f64, f64)> {
        r.curve.iter().map(|c| (c.0 as f64, f(c))).collect()
    };
    let series: Vec<nemosplat_eval::plot::Series> = vec![
        ("total".into(), pick(|c| c.1), [200, 40, 40]),
        ("L1".into(), pick(|c| c.2), [40, 90, 200]),
        ("1 - SSIM".into(), pick(|c| 1.0 - c.3), [40, 150, 60]),
    ];
    let cv = nemosplat_eval::plot::plot_curves(&series, "REFINEMENT LOSS", "STEP", 50.0, 900, 520);
    Ok(write_rgb_png(
        &dir.join("report").join("refinement_loss.png"),
        &cv.rgb
            .iter()
            .map(|&v| f32::from(v) / 255.0)
            .collect::<Vec<_>>(),
        cv.width,
        cv.height,
    )?)
}

/// `holdout/NNNNNN.png` (named by frame index) and `holdout/metrics.json`.
fn write_holdout(dir: &Path, rec: &Reconstruction) -> Result<()> {
    let Some(h) = &rec.holdout else {
        return Ok(());
    };
    for (i, img) in &h.renders {
        write_rgb_png(
            &dir.join("holdout").join(format!("{i:06}.png")),
            img,
            rec.width,
            rec.height,
        )?;
    }
    let v = serde_json::to_value(h).map_err(|e| crate::PipelineError::Invalid(e.to_string()))?;
    write_json(&dir.join("holdout").join("metrics.json"), &v)
}

/// `report.md`: counts, the contact sheet and the phase times.
fn write_report(dir: &Path, rec: &Reconstruction, summary: &Summary) -> Result<()> {
    let mut md = format!(
        "# Reconstruction `{}`\n\n{} frames at {}x{}; {} static Gaussians, {:.0} dynamic per frame on average; {} novel views.\n\n",
        rec.name,
        summary.frames,
        summary.width,
        summary.height,
        summary.static_gaussians,
        summary.dynamic_gaussians_mean,
        summary.novel_views
    );
    let columns = if rec.feed_forward_thumbs.is_empty() {
        ""
    } else {
        "feed-forward I_obs, feed-forward J_GS, then refined: "
    };
    md.push_str(&format!("![first, middle and last frame](report/contact.png)\n\nColumns: {columns}re-rendered I_obs, rendered J_GS, static scene, depth, dynamic probability, water mask.\n\n| phase | seconds |\n|---|---:|\n"));
    for (p, s) in &summary.timings_s {
        md.push_str(&format!("| {p} | {s:.2} |\n"));
    }
    if let Some(r) = &rec.refinement {
        md.push_str(&format!(
            "\n## Refinement\n\n{} steps at {}x{}; static Gaussians {} -> {} ({} moved from the dynamic sets, {} dynamic ones made for pixels the static scene cannot explain); focal length {:.1} -> {:.1} px.\n\n![loss](report/refinement_loss.png)\n\n| refinement phase | seconds |\n|---|---:|\n",
            r.steps_done, r.working_size.0, r.working_size.1, r.static_before, r.static_after,
            r.moved_to_static, r.made_dynamic, r.focal_before, r.focal_after
        ));
        for (p, s) in &r.timings_s {
            md.push_str(&format!("| {p} | {s:.2} |\n"));
        }
    }
    if let Some(h) = &rec.holdout {
        md.push_str(&format!(
            "\n## Held-out frames (every {}th, `holdout/`)\n\n| frame | PSNR | SSIM | LPIPS | copy PSNR | copy SSIM | copy LPIPS |\n|---:|---:|---:|---:|---:|---:|---:|\n",
            h.k
        ));
        let o = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.3}"));
        let row = |label: String, m: &crate::holdout::HoldoutMean| {
            format!(
                "| {label} | {:.2} | {:.3} | {} | {:.2} | {:.3} | {} |\n",
                m.psnr,
                m.ssim,
                o(m.lpips),
                m.copy_psnr,
                m.copy_ssim,
                o(m.copy_lpips)
            )
        };
        for f in &h.frames {
            md.push_str(&row(f.index.to_string(), &f.scores));
        }
        md.push_str(&row("mean".into(), &h.mean));
    }
    md.push_str(&format!("\nProvenance: `{}`\n", rec.provenance));
    Ok(nemosplat_data::io::write_atomic(
        &dir.join("report.md"),
        md.as_bytes(),
    )?)
}

/// The dataset metadata of the reconstruction and of its novel views.
fn sequence_metas(rec: &Reconstruction, k0: Intrinsics) -> (SequenceMeta, SequenceMeta) {
    let mut meta = SequenceMeta::new(&rec.name, rec.width, rec.height, rec.fps, k0);
    meta.depth = Some(DepthMeta {
        png_metres_per_unit: 0.001,
        water_depth: Some(rec.scene.water_depth as f64),
        units: rec.depth_units.clone(),
    });
    meta.provenance = rec.provenance.clone();
    let mut held = meta.clone();
    held.name = format!("{}-heldout", rec.name);
    (meta, held)
}

/// Writes the reconstruction to `out` (all-or-nothing).
pub fn write(
    rec: &Reconstruction,
    out: &Path,
    overwrite: Overwrite,
    mut progress: impl FnMut(usize, usize),
) -> Result<Summary> {
    let t0 = Instant::now();
    let (w, h) = (rec.width, rec.height);
    let k0 = rec
        .frames
        .first()
        .map(|f| f.intrinsics)
        .ok_or_else(|| crate::PipelineError::Invalid("no frames".into()))?;
    let (meta, held_meta) = sequence_metas(rec, k0);
    let mut writer = SequenceWriter::create(out, meta, overwrite)?;
    let dir = writer.staging_dir().to_path_buf();
    let total = rec.frames.len() + rec.novel_views.len();
    let mut thumbs = Vec::new();
    let mut media = Vec::new();
    let mut metas = Vec::with_capacity(rec.frames.len());
    // The scene's PLYs (~400 MB for a 1.1 M-Gaussian static set; the disk writes are serial)
    // are written on a thread of their own while the frames render.
    let scene_dir = dir.join("scene");
    // On an early return below the scope still joins the PLY thread (its error is then not the
    // one reported: the first failure is).
    std::thread::scope(|sc| -> Result<()> {
        let plys = sc.spawn(|| write_scene_plys(&scene_dir, &rec.scene, rec.spz, rec.scene4d));
        in_parallel_chunks(
            rec.frames.len(),
            |i| write_frame(&writer, rec, i, k0),
            |i, fw| {
                metas.push((fw.meta, fw.cam_from_world));
                media.push(fw.media);
                thumbs.extend(fw.thumbs);
                progress(i + 1, total);
                Ok(())
            },
        )?;
        for (meta, pose) in metas.drain(..) {
            writer.push_frame(meta, pose);
        }
        if !rec.novel_views.is_empty() {
            let done = rec.frames.len();
            write_novel_views(&mut writer, rec, held_meta, k0, |i| {
                progress(done + i, total)
            })?;
        }
        plys.join()
            .map_err(|_| crate::PipelineError::Invalid("the PLY writer panicked".into()))?
    })?;
    write_holdout(&dir, rec)?;
    write_refinement_curve(&dir, rec)?;
    write_json(
        &dir.join("media.json"),
        &serde_json::json!({ "frames": media, "units": format!("1/{}", rec.depth_units) }),
    )?;
    let (tw, th) = thumb_size(w, h);
    let (sheet, sw, sh) = contact_sheet(&thumbs, tw, th);
    if sw > 0 {
        write_rgb_png(&dir.join("report").join("contact.png"), &sheet, sw, sh)?;
    }
    let (ns, nd) = rec.scene.counts();
    let mut timings = rec.timings.clone();
    timings.push(("write".into(), t0.elapsed().as_secs_f64()));
    timings.push(("total".into(), rec.started.elapsed().as_secs_f64()));
    let summary = Summary {
        name: rec.name.clone(),
        frames: rec.frames.len(),
        width: w,
        height: h,
        static_gaussians: ns,
        dynamic_gaussians_mean: nd.iter().sum::<usize>() as f64 / nd.len().max(1) as f64,
        novel_views: rec.novel_views.len(),
        timings_s: timings,
        outputs: output_list(&dir, rec),
        refinement: rec.refinement.clone(),
        holdout: rec.holdout.as_ref().map(|h| h.mean.clone()),
    };
    write_json(
        &dir.join("summary.json"),
        &serde_json::json!({ "summary": summary, "provenance": rec.provenance }),
    )?;
    write_report(&dir, rec, &summary)?;
    let _: PathBuf = writer.finish()?;
    Ok(summary)
}

/// The camera pose between `a` and `b` at fraction `t`: rotation by slerp, camera centre by
/// linear interpolation (both `cam_from_world`).
pub fn interpolate_pose(a: &Mat4, b: &Mat4, t: f64) -> Mat4 {
    use nemosplat_data::poses::{invert_rigid, quat_wxyz_of, rigid_from_quat};
    let q = nemosplat_splat::quat::slerp(quat_wxyz_of(a), quat_wxyz_of(b), t);
    // Camera centres (the translation of world_from_cam), interpolated linearly.
    let (ca, cb) = (invert_rigid(a), invert_rigid(b));
    let c = [0, 1, 2].map(|i| ca[i][3] + t * (cb[i][3] - ca[i][3]));
    // `rigid_from_quat` normalises q; the rotation is cam_from_world's, the translation -R c.
    match rigid_from_quat(q, [0.0; 3]) {
        Ok(mut m) => {
            for i in 0..3 {
                m[i][3] = -(0..3).map(|k| m[i][k] * c[k]).sum::<f64>();
            }
            m
        }
        // Unreachable for two rotations (q has unit-order norm); keep the earlier pose.
        Err(_) => *a,
    }
}

/// Novel views at `stamps` (seconds) between the reconstructed frames, posed by interpolating
/// the two frames around each stamp (clamped to the first and last), with the earlier frame's
/// intrinsics: views "between input frames" in the reconstruction's own coordinates.
pub fn novel_views_at(rec: &Reconstruction, stamps: &[f64]) -> Vec<NovelView> {
    let f = &rec.frames;
    stamps
        .iter()
        .enumerate()
        .filter(|_| !f.is_empty())
        .map(|(i, &s)| {
            let k = f.iter().rposition(|p| p.stamp <= s).unwrap_or(0);
            let (a, b) = (&f[k], &f[(k + 1).min(f.len() - 1)]);
            let t = if b.stamp > a.stamp {
                ((s - a.stamp) / (b.stamp - a.stamp)).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let m = interpolate_pose(&a.cam_from_world, &b.cam_from_world, t);
            NovelView {
                name: frame_name(i),
                stamp: s,
                camera: nemosplat_splat::Camera::from_parts(
                    rec.width,
                    rec.height,
                    a.intrinsics.to_array(),
                    m,
                ),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::interpolate_pose;
    use nemosplat_data::poses::rigid_from_quat;

    #[test]
    fn interpolation_ends_at_both_poses_and_halves_the_turn(
    ) -> std::result::Result<(), Box<dyn std::error::Error>> {
        let a = rigid_from_quat([1.0, 0.0, 0.0, 0.0], [0.3, -0.2, 1.0])?;
        let h = std::f64::consts::FRAC_PI_4; // a turn of pi/2 about y
        let b = rigid_from_quat([h.cos(), 0.0, h.sin(), 0.0], [1.0, 0.5, -2.0])?;
        for (t, want) in [(0.0, a), (1.0, b)] {
            let m = interpolate_pose(&a, &b, t);
            for i in 0..4 {
                for j in 0..4 {
                    assert!(
                        (m[i][j] - want[i][j]).abs() < 1e-9,
                        "t = {t}: {m:?} vs {want:?}"
                    );
                }
            }
        }
        // Halfway: a quarter of pi about y.
        let m = interpolate_pose(&a, &b, 0.5);
        let angle = m[0][2].atan2(m[0][0]);
        assert!(
            (angle - std::f64::consts::FRAC_PI_4).abs() < 1e-9,
            "half turn {angle}"
        );
        Ok(())
    }
}
