//! What the page needs to know of a reconstruction, read once when the server starts: the
//! frames with their cameras (`sequence.json`, `poses/`), their medium (`media.json`: the
//! per-frame means of beta_D and beta_B and B_inf), and which files hold the static scene
//! (`scene/static.spz`, else `scene/static.ply`), each frame's dynamic set, our CPU renders
//! (`images/`, `clean/`) and the recorded frames (the input the provenance names, when it is a
//! dataset folder or a folder of images).

use crate::{Result, ViewError};
use nemosplat_data::format::frame_name;
use nemosplat_data::Sequence;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// One frame as the page sees it.
#[derive(Clone, Debug, Serialize)]
pub struct FrameView {
    pub index: usize,
    pub name: String,
    pub stamp: f64,
    /// `world_from_cam`, row-major 4x4, OpenCV camera axes (x right, y down, z forward).
    pub world_from_cam: [f64; 16],
    /// `[fx, fy, cx, cy]` in pixels of the reconstruction's size.
    pub k: [f64; 4],
    /// The frame's medium: veiling light and the means of its attenuation and backscatter
    /// coefficient maps (1 / scene unit).
    pub b_inf: [f32; 3],
    pub beta_d: [f32; 3],
    pub beta_b: [f32; 3],
    /// URL of the frame's dynamic Gaussians, when it has any file.
    pub dynamic: Option<String>,
    /// URLs of our CPU renders of this camera (through the water, and the restored J_GS).
    pub render: Option<String>,
    pub clean: Option<String>,
    /// URL of the recorded frame, when the input can be found.
    pub recorded: Option<String>,
}

/// The page's view of a reconstruction folder.
#[derive(Clone, Debug, Serialize)]
pub struct Manifest {
    pub name: String,
    pub width: usize,
    pub height: usize,
    /// URL of the static scene and its format (`spz` or `ply`).
    pub static_scene: String,
    pub static_format: String,
    pub frames: Vec<FrameView>,
}

/// A reconstruction folder and what it serves.
#[derive(Clone, Debug)]
pub struct Served {
    pub root: PathBuf,
    pub manifest: Manifest,
    /// The recorded frame files by frame index (served at `/input/K`).
    pub recorded: Vec<Option<PathBuf>>,
}

fn bad(path: &Path, what: impl std::fmt::Display) -> ViewError {
    ViewError::Invalid(format!("{}: {what}", path.display()))
}

/// Per-frame medium of `media.json` (`frames[i].b_inf`, `beta_d_mean`, `beta_b_mean`).
fn read_media(path: &Path, n: usize) -> Result<Vec<[[f32; 3]; 3]>> {
    let text = std::fs::read_to_string(path).map_err(|e| bad(path, format!("cannot read: {e}")))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| bad(path, format!("invalid JSON: {e}")))?;
    let frames = v["frames"]
        .as_array()
        .ok_or_else(|| bad(path, "no `frames` array"))?;
    if frames.len() != n {
        return Err(bad(
            path,
            format!("{} frames, the sequence has {n}", frames.len()),
        ));
    }
    let triple = |f: &serde_json::Value, key: &str, i: usize| -> Result<[f32; 3]> {
        let a = f[key]
            .as_array()
            .filter(|a| a.len() == 3)
            .ok_or_else(|| bad(path, format!("frame {i}: `{key}` is not 3 numbers")))?;
        let mut out = [0f32; 3];
        for (o, x) in out.iter_mut().zip(a) {
            let x = x
                .as_f64()
                .filter(|x| x.is_finite())
                .ok_or_else(|| bad(path, format!("frame {i}: `{key}` holds a non-number")))?;
            *o = x as f32;
        }
        Ok(out)
    };
    frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            Ok([
                triple(f, "b_inf", i)?,
                triple(f, "beta_d_mean", i)?,
                triple(f, "beta_b_mean", i)?,
            ])
        })
        .collect()
}

/// The recorded frames of `input`: a dataset folder's `images/NAME.png`, or the images of a
/// plain folder in name order; none for anything else (a video is not decoded for the page).
fn recorded_frames(input: &Path, names: &[String]) -> Vec<Option<PathBuf>> {
    if Sequence::is_sequence(input) {
        return names
            .iter()
            .map(|n| Some(input.join("images").join(format!("{n}.png"))).filter(|p| p.is_file()))
            .collect();
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(input)
        .map(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                        matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg")
                    })
                })
                .collect()
        })
        .unwrap_or_default();
    files.sort();
    (0..names.len()).map(|i| files.get(i).cloned()).collect()
}

/// The input the reconstruction names in `summary.json`'s provenance, if it exists as given
/// (relative to the working folder) or relative to the reconstruction's parent.
fn provenance_input(root: &Path) -> Option<PathBuf> {
    let text = std::fs::read_to_string(root.join("summary.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    let input = PathBuf::from(v["provenance"]["input"].as_str()?);
    let beside = root.parent().map(|p| p.join(&input));
    [Some(input), beside]
        .into_iter()
        .flatten()
        .find(|p| p.is_dir())
}

impl Served {
    /// Reads the reconstruction at `root`; `input` overrides where the recorded frames are
    /// (default: the provenance's input).
    pub fn open(root: &Path, input: Option<&Path>) -> Result<Self> {
        let seq =
            Sequence::open(root).map_err(|e| bad(root, format!("not a reconstruction: {e}")))?;
        let n = seq.len();
        if n == 0 {
            return Err(bad(root, "the reconstruction has no frames"));
        }
        let poses = seq
            .poses
            .clone()
            .ok_or_else(|| bad(root, "no poses (poses/tum.txt)"))?;
        let media = read_media(&root.join("media.json"), n)?;
        let scene = root.join("scene");
        let (static_scene, static_format) = if scene.join("static.spz").is_file() {
            ("recon/scene/static.spz", "spz")
        } else if scene.join("static.ply").is_file() {
            ("recon/scene/static.ply", "ply")
        } else {
            return Err(bad(root, "no scene/static.spz or scene/static.ply"));
        };
        let names: Vec<String> = seq.meta.frames.iter().map(|f| f.name.clone()).collect();
        let input = input
            .map(Path::to_path_buf)
            .or_else(|| provenance_input(root));
        let recorded = input
            .map(|p| recorded_frames(&p, &names))
            .unwrap_or_else(|| vec![None; n]);
        let url_if = |rel: String| root.join(&rel).is_file().then(|| format!("recon/{rel}"));
        let frames = (0..n)
            .map(|i| {
                let cam_from_world = poses[i];
                let world_from_cam = nemosplat_data::poses::invert_rigid(&cam_from_world);
                let k = seq.intrinsics(i);
                let name = frame_name(i);
                FrameView {
                    index: i,
                    name: names[i].clone(),
                    stamp: seq.meta.frames[i].stamp,
                    world_from_cam: std::array::from_fn(|j| world_from_cam[j / 4][j % 4]),
                    k: [k.fx, k.fy, k.cx, k.cy],
                    b_inf: media[i][0],
                    beta_d: media[i][1],
                    beta_b: media[i][2],
                    dynamic: url_if(format!("scene/dynamic/{name}.ply")),
                    render: url_if(format!("images/{}.png", names[i])),
                    clean: url_if(format!("clean/{}.png", names[i])),
                    recorded: recorded[i].as_ref().map(|_| format!("input/{i}")),
                }
            })
            .collect();
        Ok(Served {
            root: root.to_path_buf(),
            manifest: Manifest {
                name: seq.meta.name.clone(),
                width: seq.meta.width,
                height: seq.meta.height,
                static_scene: static_scene.into(),
                static_format: static_format.into(),
                frames,
            },
            recorded,
        })
    }
}
