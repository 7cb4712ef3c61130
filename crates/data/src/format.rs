//! The NemoSplat sequence folder (docs/DATASET.md): one folder per sequence, read by [`Sequence`]
//! and written by [`SequenceWriter`]. `images/` holds the frames a camera records, so a sequence
//! can be given to `reconstruct` like real footage; `nemosplat eval` reads predictions laid out the
//! same way.
//!
//! Writing is all-or-nothing: a sequence is assembled in a hidden temporary folder beside its
//! destination and renamed into place by [`SequenceWriter::finish`]; an error (or a crash) leaves
//! any previous sequence at the destination untouched.

use crate::error::{DataError, Result};
use crate::io::{self, RgbImage};
use crate::poses::{self, Mat4};
use nemosplat_medium::Medium;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// `sequence.json`'s `format` value.
pub const FORMAT_NAME: &str = "nemosplat-sequence";
/// The version of the layout this crate writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// Name of the metadata file.
pub const META_FILE: &str = "sequence.json";
/// TUM trajectory (`world_from_cam`).
pub const TUM_FILE: &str = "poses/tum.txt";
/// COLMAP text model folder.
pub const COLMAP_DIR: &str = "poses/colmap";
/// The nested held-out sequence of a synthetic sequence.
pub const HELDOUT_DIR: &str = "heldout";

/// The RGB layers of a sequence, each a folder of `NAME.png`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Layer {
    /// `images/`: what the camera records (the degraded `I_obs`); the only layer real footage has.
    Images,
    /// `clean/`: the water-free radiance `J` (static and dynamic).
    Clean,
    /// `static/`: `J` of the static scene alone (dynamic objects removed), for novel views.
    Static,
    /// `restored/` (reconstructions only): each recorded frame with the water removed by
    /// inverting the formation model with the predicted medium and depth, pixel by pixel; where
    /// `clean/` is `J` rendered from the Gaussians, this keeps the camera's sharpness.
    Restored,
}

impl Layer {
    /// Folder name.
    pub fn dir(self) -> &'static str {
        match self {
            Layer::Images => "images",
            Layer::Clean => "clean",
            Layer::Static => "static",
            Layer::Restored => "restored",
        }
    }
    /// The layers every sequence of the format has (`restored/` is a reconstruction's extra).
    pub const ALL: [Layer; 3] = [Layer::Images, Layer::Clean, Layer::Static];
}

/// The binary masks of a sequence (PNG, 0 or 255).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MaskKind {
    /// `masks/dynamic/`: pixels where moving objects contribute at least half the opacity.
    Dynamic,
    /// `masks/water/`: open water (no surface: accumulated opacity below one half).
    Water,
}

impl MaskKind {
    /// Folder name.
    pub fn dir(self) -> &'static str {
        match self {
            MaskKind::Dynamic => "masks/dynamic",
            MaskKind::Water => "masks/water",
        }
    }
}

/// Folder of the class-index maps (`0` none, `k` the class `classes[k - 1]`).
pub const CLASS_DIR: &str = "masks/class";
/// Folder of the soft dynamic masks: the alpha dynamic objects contribute, `round(255 a)`.
pub const DYNAMIC_ALPHA_DIR: &str = "masks/dynamic_alpha";
/// A prediction's dynamic probability (before the threshold that gives `masks/dynamic`).
pub const DYNAMIC_PROB_DIR: &str = "masks/dynamic_prob";
/// With a text prompt, the disentangler's own probability `P_dyn` (before the fusion).
pub const DYNAMIC_BASE_PROB_DIR: &str = "masks/dynamic_base_prob";
/// With a text prompt, the semantic prior `P_sem` (the pixel embedding against the prompt's).
pub const SEMANTIC_PROB_DIR: &str = "masks/semantic_prob";
/// Folder of the depth maps (`NAME.png` 16-bit and `NAME.safetensors` float32).
pub const DEPTH_DIR: &str = "depth";
/// Folder of optional per-pixel media (`NAME.safetensors`: `beta_d`, `beta_b` `[H, W, 3]`,
/// `b_inf` `[3]`).
pub const MEDIUM_DIR: &str = "medium";

/// Pinhole intrinsics (the camera crate's one type, re-exported for the dataset's readers).
pub use nemosplat_splat::Intrinsics;

/// How depth is stored.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DepthMeta {
    /// Metres (or depth units) of one step of the 16-bit PNG; 0 in the PNG means no surface.
    pub png_metres_per_unit: f64,
    /// The depth given to open-water pixels in the float maps (the formation model needs one;
    /// see docs/DATASET.md). `None` when the float maps leave such pixels at NaN.
    pub water_depth: Option<f64>,
    /// `"metres"` for ground truth, `"relative"` for network depth without metric scale.
    pub units: String,
}

/// The medium of a sequence when it is uniform in space (per-frame veiling light in the frames).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MediumMeta {
    /// Attenuation coefficients per depth unit (R, G, B).
    pub beta_d: [f32; 3],
    /// Backscatter coefficients per depth unit (R, G, B).
    pub beta_b: [f32; 3],
    /// The transmission clamp restoration uses.
    pub t_min: f32,
    /// What the coefficients are per (`"1/m"` for metric depth).
    pub units: String,
}

/// One frame of `sequence.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameMeta {
    /// File stem in every folder (`000000`).
    pub name: String,
    /// Seconds (also the TUM timestamp).
    pub stamp: f64,
    /// Veiling light of the frame, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub b_inf: Option<[f32; 3]>,
    /// Per-frame intrinsics when they differ from the sequence's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intrinsics: Option<Intrinsics>,
}

/// `sequence.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SequenceMeta {
    pub format: String,
    pub version: u32,
    pub name: String,
    pub width: usize,
    pub height: usize,
    pub fps: f64,
    pub intrinsics: Intrinsics,
    #[serde(default)]
    pub depth: Option<DepthMeta>,
    #[serde(default)]
    pub medium: Option<MediumMeta>,
    /// Names of the dynamic classes (index `k` in `masks/class` is `classes[k - 1]`).
    #[serde(default)]
    pub classes: Vec<String>,
    pub frames: Vec<FrameMeta>,
    /// Where the data came from (generator, preset, seed, version, source footage...).
    #[serde(default)]
    pub provenance: serde_json::Value,
}

impl SequenceMeta {
    /// A metadata skeleton for `name` with no frames yet.
    pub fn new(name: &str, width: usize, height: usize, fps: f64, k: Intrinsics) -> Self {
        SequenceMeta {
            format: FORMAT_NAME.into(),
            version: FORMAT_VERSION,
            name: name.into(),
            width,
            height,
            fps,
            intrinsics: k,
            depth: None,
            medium: None,
            classes: Vec::new(),
            frames: Vec::new(),
            provenance: serde_json::Value::Null,
        }
    }

    fn validate(&self, path: &Path) -> Result<()> {
        let bad = |m: String| Err(DataError::format(path, m));
        if self.format != FORMAT_NAME {
            return bad(format!(
                "`format` is {:?}, expected {FORMAT_NAME:?}",
                self.format
            ));
        }
        if self.version != FORMAT_VERSION {
            return bad(format!(
                "format version {} is not supported (this build reads {FORMAT_VERSION})",
                self.version
            ));
        }
        if self.width == 0 || self.height == 0 {
            return bad(format!(
                "image size {}x{} is empty",
                self.width, self.height
            ));
        }
        check_image_size(path, self.width, self.height)?;
        if self.frames.is_empty() {
            return bad("the sequence has no frames".into());
        }
        let k = &self.intrinsics;
        if [k.fx, k.fy, k.cx, k.cy].iter().any(|v| !v.is_finite()) || k.fx <= 0.0 || k.fy <= 0.0 {
            return bad(format!("invalid intrinsics {k:?}"));
        }
        let mut names: Vec<&str> = self.frames.iter().map(|f| f.name.as_str()).collect();
        names.sort_unstable();
        if let Some(w) = names.windows(2).find(|w| w[0] == w[1]) {
            return bad(format!("frame name {:?} appears twice", w[0]));
        }
        if let Some(f) = self
            .frames
            .iter()
            .find(|f| f.name.is_empty() || f.name.contains(['/', '\\']) || !f.stamp.is_finite())
        {
            return bad(format!("invalid frame entry {:?}", f.name));
        }
        Ok(())
    }
}

/// The file stem of frame `i`.
pub fn frame_name(i: usize) -> String {
    format!("{i:06}")
}

/// A sequence folder opened for reading; files are read on demand.
#[derive(Clone, Debug)]
pub struct Sequence {
    pub root: PathBuf,
    pub meta: SequenceMeta,
    /// `cam_from_world` per frame when the folder has poses (TUM first, else COLMAP).
    pub poses: Option<Vec<Mat4>>,
}

impl Sequence {
    /// Whether `dir` looks like a sequence folder (has `sequence.json`).
    pub fn is_sequence(dir: &Path) -> bool {
        dir.join(META_FILE).is_file()
    }

    /// Opens `dir`: reads and checks `sequence.json` and the poses.
    pub fn open(dir: &Path) -> Result<Self> {
        let mpath = dir.join(META_FILE);
        let text = std::fs::read_to_string(&mpath).map_err(|e| DataError::io(&mpath, e))?;
        let meta: SequenceMeta = serde_json::from_str(&text)
            .map_err(|e| DataError::format(&mpath, format!("invalid sequence.json: {e}")))?;
        meta.validate(&mpath)?;
        let tum = dir.join(TUM_FILE);
        let colmap = dir.join(COLMAP_DIR);
        let poses = if tum.is_file() {
            let (stamps, p) = poses::read_tum(&tum)?;
            if p.len() != meta.frames.len() {
                return Err(DataError::format(
                    &tum,
                    format!("{} poses for {} frames", p.len(), meta.frames.len()),
                ));
            }
            if let Some((i, _)) = stamps
                .iter()
                .zip(&meta.frames)
                .enumerate()
                .find(|(_, (s, f))| (**s - f.stamp).abs() > 1e-6)
            {
                return Err(DataError::format(
                    &tum,
                    format!(
                        "timestamp of pose {i} ({}) differs from frame {:?} ({})",
                        stamps[i], meta.frames[i].name, meta.frames[i].stamp
                    ),
                ));
            }
            Some(p)
        } else if colmap.join("images.txt").is_file() {
            let model = poses::read_colmap_text(&colmap)?;
            Some(poses_by_name(&model, &meta, &colmap)?)
        } else {
            None
        };
        Ok(Sequence {
            root: dir.to_path_buf(),
            meta,
            poses,
        })
    }

    /// The depth open water renders at: `depth.water_depth` of sequence.json, else 100 (the
    /// synthetic data's convention, docs/DATASET.md).
    pub fn water_depth(&self) -> f32 {
        self.meta
            .depth
            .as_ref()
            .and_then(|d| d.water_depth)
            .unwrap_or(100.0) as f32
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.meta.frames.len()
    }
    /// Whether there are no frames (never true for an opened sequence).
    pub fn is_empty(&self) -> bool {
        self.meta.frames.is_empty()
    }

    fn file(&self, dir: &str, i: usize, ext: &str) -> PathBuf {
        self.root
            .join(dir)
            .join(format!("{}.{ext}", self.meta.frames[i].name))
    }

    fn check_index(&self, i: usize) -> Result<()> {
        if i >= self.len() {
            return Err(DataError::Invalid(format!(
                "{}: frame {i} out of range ({} frames)",
                self.root.display(),
                self.len()
            )));
        }
        Ok(())
    }

    fn check_size(&self, path: &Path, w: usize, h: usize) -> Result<()> {
        if (w, h) != (self.meta.width, self.meta.height) {
            return Err(DataError::format(
                path,
                format!(
                    "image is {w}x{h}, sequence.json says {}x{}",
                    self.meta.width, self.meta.height
                ),
            ));
        }
        Ok(())
    }

    /// Whether the sequence has `layer`.
    pub fn has_layer(&self, layer: Layer) -> bool {
        self.root.join(layer.dir()).is_dir()
    }

    /// Frame `i` of `layer` (`[H, W, 3]` in `[0, 1]`).
    pub fn rgb(&self, layer: Layer, i: usize) -> Result<RgbImage> {
        self.check_index(i)?;
        let p = self.file(layer.dir(), i, "png");
        let img = io::read_rgb(&p)?;
        self.check_size(&p, img.width, img.height)?;
        Ok(img)
    }

    /// Depth of frame `i` (`[H, W]`): the float32 map when present, else the 16-bit PNG (no
    /// surface = NaN). `None` when the sequence has no depth.
    pub fn depth(&self, i: usize) -> Result<Option<Vec<f32>>> {
        self.check_index(i)?;
        let (w, h) = (self.meta.width, self.meta.height);
        let st = self.file(DEPTH_DIR, i, "safetensors");
        if st.is_file() {
            return Ok(Some(io::read_f32_tensor(&st, "depth", &[h, w])?));
        }
        let png = self.file(DEPTH_DIR, i, "png");
        if png.is_file() {
            let scale = self
                .meta
                .depth
                .as_ref()
                .map(|d| d.png_metres_per_unit)
                .ok_or_else(|| {
                    DataError::format(
                        self.root.join(META_FILE),
                        "depth PNGs present but no `depth.png_metres_per_unit`",
                    )
                })?;
            let (dw, dh, d) = io::read_depth_png(&png, scale)?;
            self.check_size(&png, dw, dh)?;
            return Ok(Some(d));
        }
        Ok(None)
    }

    /// Mask `kind` of frame `i` (`[H, W]`, `true` where set); `None` when the folder is absent.
    pub fn mask(&self, kind: MaskKind, i: usize) -> Result<Option<Vec<bool>>> {
        self.check_index(i)?;
        if !self.root.join(kind.dir()).is_dir() {
            return Ok(None);
        }
        let p = self.file(kind.dir(), i, "png");
        let m = io::read_gray_png(&p)?;
        self.check_size(&p, m.width, m.height)?;
        Ok(Some(m.data.iter().map(|&v| v >= 128).collect()))
    }

    /// The alpha dynamic objects contribute at each pixel of frame `i` (`[H, W]` in [0, 1], 8-bit
    /// steps); `None` when absent. Finer than the binary mask: translucent or tiny animals that
    /// never reach one half still show here.
    pub fn dynamic_alpha(&self, i: usize) -> Result<Option<Vec<f32>>> {
        self.unit_map(DYNAMIC_ALPHA_DIR, i)
    }

    /// An 8-bit map of `[0, 1]` values of frame `i` from `dir`; `None` when `dir` is absent.
    fn unit_map(&self, dir: &str, i: usize) -> Result<Option<Vec<f32>>> {
        self.check_index(i)?;
        if !self.root.join(dir).is_dir() {
            return Ok(None);
        }
        let p = self.file(dir, i, "png");
        let m = io::read_gray_png(&p)?;
        self.check_size(&p, m.width, m.height)?;
        Ok(Some(m.data.iter().map(|&v| v as f32 / 255.0).collect()))
    }

    /// A prediction's dynamic probability for frame `i` (`[H, W]` in [0, 1], 8-bit steps);
    /// `None` when absent.
    pub fn dynamic_prob(&self, i: usize) -> Result<Option<Vec<f32>>> {
        self.unit_map(DYNAMIC_PROB_DIR, i)
    }

    /// A prompted prediction's fusion inputs `(P_dyn, P_sem)` for frame `i` (each `[H, W]` in
    /// [0, 1], 8-bit steps); `None` when the reconstruction had no prompt.
    pub fn prompt_maps(&self, i: usize) -> Result<Option<(Vec<f32>, Vec<f32>)>> {
        match (
            self.unit_map(DYNAMIC_BASE_PROB_DIR, i)?,
            self.unit_map(SEMANTIC_PROB_DIR, i)?,
        ) {
            (Some(b), Some(s)) => Ok(Some((b, s))),
            _ => Ok(None),
        }
    }

    /// Class-index map of frame `i` (`[H, W]`); `None` when absent.
    pub fn class_map(&self, i: usize) -> Result<Option<Vec<u8>>> {
        self.check_index(i)?;
        if !self.root.join(CLASS_DIR).is_dir() {
            return Ok(None);
        }
        let p = self.file(CLASS_DIR, i, "png");
        let m = io::read_gray_png(&p)?;
        self.check_size(&p, m.width, m.height)?;
        if let Some(v) = m
            .data
            .iter()
            .find(|&&v| v as usize > self.meta.classes.len())
        {
            return Err(DataError::format(
                &p,
                format!(
                    "class index {v} but sequence.json names {} classes",
                    self.meta.classes.len()
                ),
            ));
        }
        Ok(Some(m.data))
    }

    /// The medium of frame `i`: the per-pixel file when present, else the uniform medium of
    /// `sequence.json` with the frame's veiling light. `None` when unknown.
    pub fn medium(&self, i: usize) -> Result<Option<Medium>> {
        self.check_index(i)?;
        let (w, h) = (self.meta.width, self.meta.height);
        let p = self.file(MEDIUM_DIR, i, "safetensors");
        if p.is_file() {
            let beta_d = io::read_f32_tensor(&p, "beta_d", &[h, w, 3])?;
            let beta_b = io::read_f32_tensor(&p, "beta_b", &[h, w, 3])?;
            let b = io::read_f32_tensor(&p, "b_inf", &[3])?;
            let m = Medium {
                width: w,
                height: h,
                beta_d,
                beta_b,
                b_inf: [b[0], b[1], b[2]],
            };
            m.validate()
                .map_err(|e| DataError::format(&p, e.to_string()))?;
            return Ok(Some(m));
        }
        let (Some(mm), Some(b_inf)) = (&self.meta.medium, self.meta.frames[i].b_inf) else {
            return Ok(None);
        };
        let m = Medium::uniform(w, h, mm.beta_d, mm.beta_b, b_inf);
        m.validate()
            .map_err(|e| DataError::format(self.root.join(META_FILE), e.to_string()))?;
        Ok(Some(m))
    }

    /// Intrinsics of frame `i`.
    pub fn intrinsics(&self, i: usize) -> Intrinsics {
        self.meta.frames[i]
            .intrinsics
            .unwrap_or(self.meta.intrinsics)
    }

    /// The camera of frame `i` (needs poses).
    pub fn camera(&self, i: usize) -> Result<nemosplat_splat::Camera<f32>> {
        self.check_index(i)?;
        let poses = self.poses.as_ref().ok_or_else(|| {
            DataError::format(&self.root, "the sequence has no poses (poses/tum.txt)")
        })?;
        Ok(nemosplat_splat::Camera::from_parts(
            self.meta.width,
            self.meta.height,
            self.intrinsics(i).to_array(),
            poses[i],
        ))
    }

    /// The nested held-out sequence, when there is one.
    pub fn heldout(&self) -> Result<Option<Sequence>> {
        let d = self.root.join(HELDOUT_DIR);
        if Sequence::is_sequence(&d) {
            Ok(Some(Sequence::open(&d)?))
        } else {
            Ok(None)
        }
    }
}

/// Poses of the frames of `meta` looked up by image name in a COLMAP model.
fn poses_by_name(model: &poses::ColmapModel, meta: &SequenceMeta, dir: &Path) -> Result<Vec<Mat4>> {
    meta.frames
        .iter()
        .map(|f| {
            let stem = |n: &str| {
                Path::new(n)
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
            };
            model
                .images
                .iter()
                .find(|im| stem(&im.name).as_deref() == Some(f.name.as_str()))
                .map(|im| im.cam_from_world)
                .ok_or_else(|| {
                    DataError::format(dir, format!("no COLMAP image for frame {:?}", f.name))
                })
        })
        .collect()
}

/// What to do when the destination of a [`SequenceWriter`] already exists.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Overwrite {
    /// Refuse (the default of the command line).
    Refuse,
    /// Replace it once the new sequence is complete.
    Replace,
}

/// Builds a sequence folder in a temporary folder and moves it into place in [`finish`].
///
/// [`finish`]: SequenceWriter::finish
#[derive(Debug)]
pub struct SequenceWriter {
    dest: Option<PathBuf>,
    dir: PathBuf,
    overwrite: Overwrite,
    pub meta: SequenceMeta,
    poses: Vec<Mat4>,
    committed: bool,
}

impl Drop for SequenceWriter {
    /// A writer dropped before [`SequenceWriter::finish`] succeeded removes its staging folder.
    fn drop(&mut self) {
        if self.dest.is_some() && !self.committed {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

impl SequenceWriter {
    /// Starts a sequence that will live at `dest`.
    pub fn create(dest: &Path, meta: SequenceMeta, overwrite: Overwrite) -> Result<Self> {
        if dest.exists() && overwrite == Overwrite::Refuse {
            return Err(DataError::Invalid(format!(
                "{} already exists (pass --force to replace it)",
                dest.display()
            )));
        }
        let parent = match dest.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent).map_err(|e| DataError::io(&parent, e))?;
        let name = dest
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "sequence".into());
        remove_stale_staging(&parent, &name);
        let dir = parent.join(format!(".{name}.partial-{}", std::process::id()));
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(|e| DataError::io(&dir, e))?;
        }
        std::fs::create_dir_all(&dir).map_err(|e| DataError::io(&dir, e))?;
        Ok(SequenceWriter {
            dest: Some(dest.to_path_buf()),
            dir,
            overwrite,
            meta,
            poses: Vec::new(),
            committed: false,
        })
    }

    /// A sequence nested inside this one (e.g. `heldout/`), committed with its parent.
    pub fn nested(&self, sub: &str, meta: SequenceMeta) -> Result<SequenceWriter> {
        let dir = self.dir.join(sub);
        std::fs::create_dir_all(&dir).map_err(|e| DataError::io(&dir, e))?;
        Ok(SequenceWriter {
            dest: None,
            dir,
            overwrite: self.overwrite,
            meta,
            poses: Vec::new(),
            committed: false,
        })
    }

    /// The folder files are being written into.
    pub fn staging_dir(&self) -> &Path {
        &self.dir
    }

    fn path(&self, dir: &str, name: &str, ext: &str) -> PathBuf {
        self.dir.join(dir).join(format!("{name}.{ext}"))
    }

    fn size(&self) -> (usize, usize) {
        (self.meta.width, self.meta.height)
    }

    /// Adds a frame (its metadata and `cam_from_world`).
    pub fn push_frame(&mut self, frame: FrameMeta, cam_from_world: Mat4) {
        self.meta.frames.push(frame);
        self.poses.push(cam_from_world);
    }

    /// Writes `rgb: [H, W, 3]` of frame `name` in `layer`.
    pub fn write_rgb(&self, layer: Layer, name: &str, rgb: &[f32]) -> Result<()> {
        let (w, h) = self.size();
        io::write_rgb_png(&self.path(layer.dir(), name, "png"), rgb, w, h)
    }

    /// Writes depth `[H, W]` as float32 safetensors (exact) and 16-bit PNG (`meta.depth` scale;
    /// pixels of `no_surface` are written as 0 in the PNG).
    pub fn write_depth(
        &self,
        name: &str,
        depth: &[f32],
        no_surface: Option<&[bool]>,
    ) -> Result<()> {
        let (w, h) = self.size();
        let scale = self
            .meta
            .depth
            .as_ref()
            .map(|d| d.png_metres_per_unit)
            .ok_or_else(|| DataError::Invalid("set meta.depth before writing depth".into()))?;
        io::write_f32_safetensors(
            &self.path(DEPTH_DIR, name, "safetensors"),
            &[("depth", vec![h, w], depth)],
        )?;
        let png: Vec<f32> = match no_surface {
            Some(m) => depth
                .iter()
                .zip(m)
                .map(|(&d, &water)| if water { 0.0 } else { d })
                .collect(),
            None => depth.to_vec(),
        };
        io::write_depth_png(&self.path(DEPTH_DIR, name, "png"), &png, w, h, scale)
    }

    /// Writes a binary mask `[H, W]`.
    pub fn write_mask(&self, kind: MaskKind, name: &str, mask: &[bool]) -> Result<()> {
        let (w, h) = self.size();
        let v: Vec<u8> = mask.iter().map(|&b| if b { 255 } else { 0 }).collect();
        io::write_gray_png(&self.path(kind.dir(), name, "png"), &v, w, h)
    }

    /// Writes a class-index map `[H, W]`.
    pub fn write_class_map(&self, name: &str, classes: &[u8]) -> Result<()> {
        let (w, h) = self.size();
        io::write_gray_png(&self.path(CLASS_DIR, name, "png"), classes, w, h)
    }

    /// Writes the soft dynamic mask `[H, W]` in [0, 1].
    pub fn write_dynamic_alpha(&self, name: &str, alpha: &[f32]) -> Result<()> {
        let (w, h) = self.size();
        let v: Vec<u8> = alpha.iter().map(|&a| io::quantize_u8(a)).collect();
        io::write_gray_png(&self.path(DYNAMIC_ALPHA_DIR, name, "png"), &v, w, h)
    }

    /// Writes a predicted dynamic probability `[H, W]` in [0, 1] (8 bits, `round(255 p)`).
    pub fn write_dynamic_prob(&self, name: &str, prob: &[f32]) -> Result<()> {
        let (w, h) = self.size();
        let v: Vec<u8> = prob.iter().map(|&a| io::quantize_u8(a)).collect();
        io::write_gray_png(&self.path(DYNAMIC_PROB_DIR, name, "png"), &v, w, h)
    }

    /// Writes a prompted prediction's fusion inputs `P_dyn` and `P_sem` (`[H, W]` in [0, 1],
    /// 8 bits each).
    pub fn write_prompt_maps(&self, name: &str, p_dyn: &[f32], p_sem: &[f32]) -> Result<()> {
        let (w, h) = self.size();
        for (dir, v) in [(DYNAMIC_BASE_PROB_DIR, p_dyn), (SEMANTIC_PROB_DIR, p_sem)] {
            let q: Vec<u8> = v.iter().map(|&a| io::quantize_u8(a)).collect();
            io::write_gray_png(&self.path(dir, name, "png"), &q, w, h)?;
        }
        Ok(())
    }

    /// Writes a per-pixel medium.
    pub fn write_medium(&self, name: &str, m: &Medium) -> Result<()> {
        let (w, h) = self.size();
        io::write_f32_safetensors(
            &self.path(MEDIUM_DIR, name, "safetensors"),
            &[
                ("beta_d", vec![h, w, 3], &m.beta_d),
                ("beta_b", vec![h, w, 3], &m.beta_b),
                ("b_inf", vec![3], &m.b_inf),
            ],
        )
    }

    /// Writes the poses (TUM and COLMAP) and `sequence.json`, then moves the folder into place.
    pub fn finish(mut self) -> Result<PathBuf> {
        self.meta.validate(&self.dir.join(META_FILE))?;
        let stamps: Vec<f64> = self.meta.frames.iter().map(|f| f.stamp).collect();
        io::write_atomic(
            &self.dir.join(TUM_FILE),
            poses::tum_text(&stamps, &self.poses).as_bytes(),
        )?;
        let names: Vec<String> = self
            .meta
            .frames
            .iter()
            .map(|f| format!("{}.png", f.name))
            .collect();
        let ks: Vec<[f64; 4]> = self
            .meta
            .frames
            .iter()
            .map(|f| f.intrinsics.unwrap_or(self.meta.intrinsics).to_array())
            .collect();
        poses::write_colmap_text(
            &self.dir.join(COLMAP_DIR),
            self.meta.width,
            self.meta.height,
            &names,
            &ks,
            &self.poses,
        )?;
        let json = serde_json::to_vec_pretty(&self.meta)
            .map_err(|e| DataError::Invalid(format!("sequence.json: {e}")))?;
        io::write_atomic(&self.dir.join(META_FILE), &json)?;
        let Some(dest) = self.dest.clone() else {
            return Ok(self.dir.clone());
        };
        if dest.exists() {
            // Move the old folder aside first so that the destination is never half-replaced.
            let old = self.dir.with_extension("old");
            std::fs::rename(&dest, &old).map_err(|e| DataError::io(&dest, e))?;
            if let Err(e) = std::fs::rename(&self.dir, &dest) {
                let _ = std::fs::rename(&old, &dest);
                return Err(DataError::io(&dest, e));
            }
            self.committed = true;
            std::fs::remove_dir_all(&old).map_err(|e| DataError::io(&old, e))?;
        } else {
            std::fs::rename(&self.dir, &dest).map_err(|e| DataError::io(&dest, e))?;
        }
        self.committed = true;
        Ok(dest)
    }
}

/// Removes the staging folders (`.NAME.partial-PID`, and `.old` ones moved aside) that a killed
/// writer of `parent/NAME` left behind: those whose process is gone. Only where `/proc` tells
/// (Linux); elsewhere they stay, hidden, and harmless.
fn remove_stale_staging(parent: &Path, name: &str) {
    let proc = Path::new("/proc/self");
    if !proc.exists() {
        return;
    }
    let prefix = format!(".{name}.partial-");
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().into_owned();
        let Some(rest) = file.strip_prefix(&prefix) else {
            continue;
        };
        let pid = rest.strip_suffix(".old").unwrap_or(rest);
        let Ok(pid) = pid.parse::<u32>() else {
            continue;
        };
        if pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists() {
            tracing::info!(path = %e.path().display(), "removing a killed run's staging folder");
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

/// Refuses a frame size above the renderer's limits (`nemosplat_splat::camera::MAX_IMAGE_SIDE`
/// a side, `MAX_IMAGE_PIXELS` in all), before anything of that size is allocated: a size read
/// from a file (sequence.json, a video's header) may lie.
pub fn check_image_size(path: &Path, width: usize, height: usize) -> Result<()> {
    use nemosplat_splat::camera::{MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE};
    if width > MAX_IMAGE_SIDE
        || height > MAX_IMAGE_SIDE
        || width.saturating_mul(height) > MAX_IMAGE_PIXELS
    {
        return Err(DataError::format(
            path,
            format!(
                "frame size {width}x{height} is above the limit ({MAX_IMAGE_SIDE} a side, {MAX_IMAGE_PIXELS} pixels)"
            ),
        ));
    }
    Ok(())
}
