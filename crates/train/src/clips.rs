//! Training clips from sequences in the dataset format (docs/DATASET.md), at the network's
//! input size: images preprocessed exactly as at inference (`nemosplat_model::streamvggt::preprocess`), the
//! maps (depth, masks, classes) sampled at the input pixels' centres (nearest: no blending of a
//! fish's depth with the seabed's).
//!
//! Targets come from the dataset's fields: poses and intrinsics (the 9-number encoding relative
//! to the clip's first frame), depth (also the scale-shift-invariant pseudo-label), dynamic and
//! water masks, classes. Each clip is normalised to unit mean depth (depth and translations
//! divided by it), as VGGT normalises its training scenes: only relative scale is observable.
//!
//! Sampling is a pure function of (seed, step), so a resumed run sees the same clips.
//! Augmentations: time reversal, horizontal mirroring (images, maps and poses mirrored
//! together, a valid scene), per-channel gain jitter of the recorded image.

use crate::{Result, TrainError};
use candle_core::{Device, Tensor};
use nemosplat_data::{Layer, MaskKind, Sequence};
use nemosplat_splat::Camera;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// How clips are drawn.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClipConfig {
    /// Clip lengths to mix (one drawn per step).
    pub lengths: Vec<usize>,
    /// Frame strides to mix.
    pub strides: Vec<usize>,
    pub reverse: bool,
    pub mirror: bool,
    /// Per-channel gain of the recorded image drawn from `1 +- gain_jitter`.
    pub gain_jitter: f32,
}

impl Default for ClipConfig {
    fn default() -> Self {
        ClipConfig {
            lengths: vec![2, 3, 4],
            strides: vec![1, 2, 3],
            reverse: true,
            mirror: true,
            gain_jitter: 0.08,
        }
    }
}

/// One sequence held at the input size.
#[derive(Debug)]
pub struct TrainSequence {
    pub root: PathBuf,
    pub len: usize,
    /// Model-input `(h, w)`.
    pub size: (usize, usize),
    /// Per frame `[3, h, w]` (preprocessed recorded frame).
    images: Vec<Vec<f32>>,
    /// Per frame `[h, w]`; water pixels hold 0.
    depth: Vec<Vec<f32>>,
    dynamic: Vec<Vec<u8>>,
    water: Vec<Vec<u8>>,
    /// Global class ids (0 background).
    classes: Vec<Vec<u32>>,
    /// `cam_from_world`, 4x4.
    poses: Vec<[[f64; 4]; 4]>,
    /// `[fx, fy, cx, cy]` at the input size.
    pub k: [f64; 4],
}

/// A training clip, tensors on the CPU.
#[derive(Debug)]
pub struct Clip {
    /// `[1, S, 3, h, w]` in [0, 1].
    pub images: Tensor,
    /// `[S, h, w, 3]` the same images (the recorded `I_raw` the losses compare with).
    pub i_raw: Tensor,
    /// `[S, h, w]` normalised depth (0 on water), and 0/1 validity (not water).
    pub depth: Tensor,
    pub depth_valid: Tensor,
    /// `[S, h, w]` 0/1.
    pub dynamic: Tensor,
    pub water: Tensor,
    /// `[S, h, w]` u32 global class ids.
    pub classes: Tensor,
    /// `[S, 9]` pose encodings relative to frame 0 (normalised translation).
    pub pose_enc: Tensor,
    /// Per frame, the camera at the input size whose `cam_from_world` is `cam_i_from_cam_0`
    /// (normalised translation: the first camera is the world).
    pub cameras: Vec<Camera<f32>>,
    /// The depth unit the clip was divided by.
    pub scale: f32,
    /// Which sequence and frames (for the log).
    pub source: String,
}

impl TrainSequence {
    /// Loads every frame of `root` at the input width `target` (patch `patch`); `class_ids`
    /// maps the sequence's class names to global ids (1-based; 0 is the background).
    pub fn load(
        root: &Path,
        target: usize,
        patch: usize,
        class_ids: &dyn Fn(&str) -> u32,
    ) -> Result<Self> {
        let seq = Sequence::open(root).map_err(|e| TrainError::Invalid(e.to_string()))?;
        let de = |e: nemosplat_data::DataError| TrainError::Invalid(e.to_string());
        if seq.is_empty() {
            return Err(TrainError::Invalid(format!(
                "{}: the sequence has no frames",
                root.display()
            )));
        }
        let (w0, h0) = (seq.meta.width, seq.meta.height);
        let (h_res, h, crop) =
            nemosplat_model::streamvggt::preprocess::input_size(h0, w0, target, patch);
        let w = target;
        let (sx, sy) = (w as f64 / w0 as f64, h_res as f64 / h0 as f64);
        // Nearest source pixel of each input pixel centre.
        let src_x: Vec<usize> = (0..w)
            .map(|x| (((x as f64 + 0.5) / sx) as usize).min(w0 - 1))
            .collect();
        let src_y: Vec<usize> = (0..h)
            .map(|y| ((((y + crop) as f64 + 0.5) / sy) as usize).min(h0 - 1))
            .collect();
        let sample = |m: &[f32]| -> Vec<f32> {
            let mut o = Vec::with_capacity(w * h);
            for &y in &src_y {
                for &x in &src_x {
                    o.push(m[y * w0 + x]);
                }
            }
            o
        };
        let names: Vec<u32> = seq.meta.classes.iter().map(|c| class_ids(c)).collect();
        let k = seq.meta.intrinsics;
        let mut out = TrainSequence {
            root: root.to_path_buf(),
            len: seq.len(),
            size: (h, w),
            images: Vec::new(),
            depth: Vec::new(),
            dynamic: Vec::new(),
            water: Vec::new(),
            classes: Vec::new(),
            poses: Vec::new(),
            k: [k.fx * sx, k.fy * sy, k.cx * sx, k.cy * sy - crop as f64],
        };
        let missing = |what: &str, i: usize| {
            TrainError::Invalid(format!(
                "{}: frame {i} has no {what}, which training needs",
                root.display()
            ))
        };
        for i in 0..seq.len() {
            let rgb = seq.rgb(Layer::Images, i).map_err(de)?;
            let (x, _) = nemosplat_model::streamvggt::preprocess::preprocess(
                &[&rgb.data],
                h0,
                w0,
                target,
                patch,
                &Device::Cpu,
            )
            .map_err(|e| TrainError::Invalid(format!("{}: {e}", root.display())))?;
            out.images.push(x.flatten_all()?.to_vec1::<f32>()?);
            let water = seq
                .mask(MaskKind::Water, i)
                .map_err(de)?
                .ok_or_else(|| missing("water mask", i))?;
            let water = sample(&water.iter().map(|&b| b as u8 as f32).collect::<Vec<_>>());
            let depth = seq
                .depth(i)
                .map_err(de)?
                .ok_or_else(|| missing("depth", i))?;
            let depth = sample(&depth);
            if let Some(p) = depth.iter().position(|d| !d.is_finite()) {
                return Err(TrainError::Invalid(format!(
                    "{}: depth of frame {i} is not finite at input pixel {p}",
                    root.display()
                )));
            }
            let dynamic = seq
                .mask(MaskKind::Dynamic, i)
                .map_err(de)?
                .ok_or_else(|| missing("dynamic mask", i))?;
            let dynamic = sample(&dynamic.iter().map(|&b| b as u8 as f32).collect::<Vec<_>>());
            let classes = match seq.class_map(i).map_err(de)? {
                Some(c) => sample(&c.iter().map(|&v| v as f32).collect::<Vec<_>>()),
                None => vec![0.0; w * h],
            };
            out.depth.push(
                depth
                    .iter()
                    .zip(&water)
                    .map(|(&d, &wt)| if wt > 0.5 { 0.0 } else { d })
                    .collect(),
            );
            out.water
                .push(water.iter().map(|&v| (v > 0.5) as u8).collect());
            out.dynamic
                .push(dynamic.iter().map(|&v| (v > 0.5) as u8).collect());
            out.classes.push(
                classes
                    .iter()
                    .map(|&c| {
                        let c = c as usize;
                        if c == 0 || c > names.len() {
                            0
                        } else {
                            names[c - 1]
                        }
                    })
                    .collect(),
            );
            let cam = seq.camera(i).map_err(de)?;
            let m = cam.cam_from_world;
            let mut p = [[0f64; 4]; 4];
            for r in 0..4 {
                for c in 0..4 {
                    p[r][c] = m[r][c] as f64;
                }
            }
            out.poses.push(p);
        }
        Ok(out)
    }

    /// The clip of frames `frames` (indices into this sequence), mirrored when `mirror`,
    /// with the recorded image's channels scaled by `gain`.
    pub fn clip(&self, frames: &[usize], mirror: bool, gain: [f32; 3]) -> Result<Clip> {
        let (h, w) = self.size;
        let s = frames.len();
        if s == 0 || frames.iter().any(|&f| f >= self.len) {
            return Err(TrainError::Invalid(format!(
                "clip frames {frames:?} out of range for {} frames",
                self.len
            )));
        }
        let mx = |x: usize| if mirror { w - 1 - x } else { x };
        // Mean valid depth of the clip: the unit of the normalised scene.
        let (mut sum, mut n) = (0f64, 0usize);
        for &f in frames {
            for (&d, &wt) in self.depth[f].iter().zip(&self.water[f]) {
                if wt == 0 && d > 0.0 {
                    sum += d as f64;
                    n += 1;
                }
            }
        }
        let scale = if n > 0 { (sum / n as f64) as f32 } else { 1.0 };
        let mut img = Vec::with_capacity(s * 3 * h * w);
        let mut raw = Vec::with_capacity(s * h * w * 3);
        let (mut depth, mut valid, mut dynamic, mut water, mut classes) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for &f in frames {
            let im = &self.images[f];
            for c in 0..3 {
                for y in 0..h {
                    for x in 0..w {
                        img.push((im[c * h * w + y * w + mx(x)] * gain[c]).clamp(0.0, 1.0));
                    }
                }
            }
            for y in 0..h {
                for x in 0..w {
                    let p = y * w + mx(x);
                    for c in 0..3 {
                        raw.push((im[c * h * w + p] * gain[c]).clamp(0.0, 1.0));
                    }
                    depth.push(self.depth[f][p] / scale);
                    valid.push(1.0 - self.water[f][p] as f32);
                    dynamic.push(self.dynamic[f][p] as f32);
                    water.push(self.water[f][p] as f32);
                    classes.push(self.classes[f][p]);
                }
            }
        }
        // Mirroring x is conjugation by F = diag(-1, 1, 1) of every pose (a mirrored world
        // seen by mirrored cameras); with the principal point at the centre the intrinsics stay.
        let first_inv = nemosplat_data::poses::invert_rigid(&self.poses[frames[0]]);
        let mut cameras = Vec::with_capacity(s);
        let mut enc = Vec::with_capacity(9 * s);
        for &f in frames {
            let mut m = nemosplat_data::poses::mul(&self.poses[f], &first_inv);
            for r in 0..3 {
                m[r][3] /= scale as f64;
            }
            if mirror {
                for r in 0..4 {
                    for c in 0..4 {
                        let sign = if (r == 0) != (c == 0) { -1.0 } else { 1.0 };
                        m[r][c] *= sign;
                    }
                }
            }
            let m3 = [m[0], m[1], m[2]];
            enc.extend_from_slice(&nemosplat_model::streamvggt::pose::encode(
                &m3, self.k[0], self.k[1], h, w,
            ));
            cameras.push(Camera::from_parts(w, h, self.k, m));
        }
        let dev = Device::Cpu;
        let name = self
            .root
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        Ok(Clip {
            images: Tensor::from_vec(img, (1, s, 3, h, w), &dev)?,
            i_raw: Tensor::from_vec(raw, (s, h, w, 3), &dev)?,
            depth: Tensor::from_vec(depth, (s, h, w), &dev)?,
            depth_valid: Tensor::from_vec(valid, (s, h, w), &dev)?,
            dynamic: Tensor::from_vec(dynamic, (s, h, w), &dev)?,
            water: Tensor::from_vec(water, (s, h, w), &dev)?,
            classes: Tensor::from_vec(classes, (s, h, w), &dev)?,
            pose_enc: Tensor::from_vec(enc, (s, 9), &dev)?,
            cameras,
            scale,
            source: format!("{name}{frames:?}{}", if mirror { " mirrored" } else { "" }),
        })
    }
}

/// Draws the clip of step `step`: a pure function of `(seed, step)`.
pub fn draw(seqs: &[TrainSequence], cfg: &ClipConfig, seed: u64, step: u64) -> Result<Clip> {
    if seqs.is_empty() || cfg.lengths.is_empty() || cfg.strides.is_empty() {
        return Err(TrainError::Invalid(
            "no training sequences, clip lengths or strides".into(),
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ step.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    let seq = &seqs[rng.gen_range(0..seqs.len())];
    let len = cfg.lengths[rng.gen_range(0..cfg.lengths.len())].max(1);
    let stride = cfg.strides[rng.gen_range(0..cfg.strides.len())].max(1);
    let span = (len - 1) * stride + 1;
    let (len, stride) = if span > seq.len {
        (len.min(seq.len), 1)
    } else {
        (len, stride)
    };
    let span = (len - 1) * stride + 1;
    let start = rng.gen_range(0..=seq.len - span);
    let mut frames: Vec<usize> = (0..len).map(|i| start + i * stride).collect();
    if cfg.reverse && rng.gen_bool(0.5) {
        frames.reverse();
    }
    let mirror = cfg.mirror && rng.gen_bool(0.5);
    let j = cfg.gain_jitter.max(0.0);
    let gain = [0; 3].map(|_| {
        if j > 0.0 {
            1.0 + rng.gen_range(-j..j)
        } else {
            1.0
        }
    });
    seq.clip(&frames, mirror, gain)
}
