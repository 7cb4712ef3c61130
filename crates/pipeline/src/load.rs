//! Reading back a reconstruction that `reconstruct` wrote (docs/DATASET.md layout plus
//! `scene/` and `summary.json`), so that `nemosplat refine RECON --out DIR` refines it with the
//! same code path as `reconstruct --refine`. What is read: the poses, intrinsics and veiling
//! light of `sequence.json` and `poses/`, per frame the float depth, the water mask, the dynamic
//! probability, the medium and the prompt maps, the Gaussians of `scene/static.ply` and
//! `scene/dynamic/NNNNNN.ply`, and the provenance (the input the frames came from, the
//! threshold, the held-out setting).

use crate::outputs::{FrameMaps, FramePrediction, MapsStore, Reconstruction};
use crate::{PipelineError, Result};
use nemosplat_data::format::frame_name;
use nemosplat_data::{MaskKind, Sequence};
use nemosplat_scene::gaussian::GaussianSet;
use nemosplat_scene::scene4d::{Composite, Scene4D, SceneFrame};
use nemosplat_splat::Camera;
use std::path::{Path, PathBuf};

fn bad(dir: &Path, what: impl std::fmt::Display) -> PipelineError {
    PipelineError::Invalid(format!("{}: {what}", dir.display()))
}

/// A reconstruction folder read back; `input` is the footage it was made from (from the
/// provenance), `holdout_every` the held-out setting it was made with.
#[derive(Debug)]
pub struct Loaded {
    pub rec: Reconstruction,
    pub input: PathBuf,
    pub holdout_every: Option<usize>,
    /// The timestamps of the novel views it rendered (its `heldout/`), to render again after a
    /// refinement from the refined cameras; empty when it has none.
    pub novel_stamps: Vec<f64>,
}

/// Reads the reconstruction written at `dir`.
pub fn load(dir: &Path) -> Result<Loaded> {
    let summary_path = dir.join("summary.json");
    if !summary_path.is_file() || !dir.join("scene").join("static.ply").is_file() {
        return Err(bad(
            dir,
            "not a reconstruction (no summary.json and scene/static.ply; run `nemosplat reconstruct` first)",
        ));
    }
    let text = std::fs::read_to_string(&summary_path)
        .map_err(|e| bad(&summary_path, format!("cannot read: {e}")))?;
    let summary: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| bad(&summary_path, format!("invalid JSON: {e}")))?;
    let prov = summary["provenance"].clone();
    if prov["mode"] != "network" {
        return Err(bad(
            dir,
            "only network reconstructions can be refined (oracle ones start from the ground truth)",
        ));
    }
    let input = prov["input"]
        .as_str()
        .map(PathBuf::from)
        .ok_or_else(|| bad(&summary_path, "provenance has no `input`"))?;
    let holdout_every = prov["config"]["holdout_every"].as_u64().map(|k| k as usize);
    let seq = Sequence::open(dir)?;
    let (w, h) = (seq.meta.width, seq.meta.height);
    let poses = seq
        .poses
        .clone()
        .ok_or_else(|| bad(dir, "no poses (poses/tum.txt)"))?;
    let water_depth = seq.water_depth();
    let read_set = |p: &Path| -> Result<GaussianSet> {
        let g = nemosplat_splat::ply::read_ply(p)?;
        Ok(GaussianSet::from_splat(&g))
    };
    let static_set = read_set(&dir.join("scene").join("static.ply"))?;
    let mut frames = Vec::with_capacity(seq.len());
    let mut scene_frames = Vec::with_capacity(seq.len());
    let mut dynamic = Vec::with_capacity(seq.len());
    for i in 0..seq.len() {
        let fm = &seq.meta.frames[i];
        let missing = |what: &str| bad(dir, format!("frame {i} has no {what}"));
        let depth = seq.depth(i)?.ok_or_else(|| missing("depth"))?;
        let water = seq
            .mask(MaskKind::Water, i)?
            .ok_or_else(|| missing("water mask"))?;
        let dynamic_prob = seq
            .dynamic_prob(i)?
            .ok_or_else(|| missing("dynamic probability"))?;
        let medium = seq.medium(i)?.ok_or_else(|| missing("medium"))?;
        let maps = FrameMaps {
            depth,
            confidence: None,
            dynamic_prob,
            prompt_maps: seq.prompt_maps(i)?,
            water,
            medium,
            restored: None,
        };
        let k = seq.intrinsics(i);
        let camera = Camera::from_parts(w, h, [k.fx, k.fy, k.cx, k.cy], poses[i]);
        scene_frames.push(SceneFrame {
            camera,
            stamp: fm.stamp,
            medium: None,
        });
        let dyn_path = dir
            .join("scene")
            .join("dynamic")
            .join(format!("{}.ply", frame_name(i)));
        dynamic.push(read_set(&dyn_path)?);
        frames.push(FramePrediction {
            name: fm.name.clone(),
            stamp: fm.stamp,
            cam_from_world: poses[i],
            intrinsics: k,
            b_inf: maps.medium.b_inf,
            maps: MapsStore::Memory(Box::new(maps)),
        });
    }
    let composite = if prov.get("refinement").is_some() {
        Composite::Coverage
    } else {
        Composite::Threshold
    };
    let tau = prov["config"]["tau"].as_f64().unwrap_or(0.5) as f32;
    let rec = Reconstruction {
        started: std::time::Instant::now(),
        name: seq.meta.name.clone(),
        width: w,
        height: h,
        fps: seq.meta.fps,
        depth_units: seq
            .meta
            .depth
            .as_ref()
            .map_or("relative".into(), |d| d.units.clone()),
        tau,
        frames,
        scene: Scene4D::new(static_set, dynamic, scene_frames, water_depth, composite),
        novel_views: Vec::new(),
        provenance: prov,
        timings: Vec::new(),
        spill: None,
        refinement: None,
        holdout: None,
        feed_forward_thumbs: Vec::new(),
        spz: Default::default(),
        scene4d: Default::default(),
    };
    let novel_stamps = match seq.heldout()? {
        Some(held) => held.meta.frames.iter().map(|f| f.stamp).collect(),
        None => Vec::new(),
    };
    Ok(Loaded {
        rec,
        input,
        holdout_every,
        novel_stamps,
    })
}
