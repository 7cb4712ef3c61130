//! Scoring a predicted sequence against its ground truth (what `nemosplat eval` reports): ATE
//! after the chosen alignment with evo's association, PSNR, SSIM (3DGS and scikit-image) and
//! LPIPS per image of the chosen split and layer, and the trajectory plot.

use super::{invalid, trajectory};
use crate::Result;
use nemosplat_data::io::write_atomic;
use nemosplat_data::{Layer, Sequence};
use nemosplat_eval::ate::{ate, Alignment, Trajectory};
use nemosplat_eval::image::{psnr, ssim_3dgs, ssim_skimage};
use nemosplat_eval::lpips::Lpips;
use nemosplat_eval::plot::plot_trajectories;
use nemosplat_eval::report::{AteSummary, ImageScores, SequenceScores};
use std::path::{Path, PathBuf};

/// Which views are scored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Split {
    /// `heldout/` when both sides have it (novel views), else the frames.
    Auto,
    /// The training frames.
    Frames,
    /// The held-out views between frames.
    Heldout,
}

/// What `score_sequence` scores.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub split: Split,
    /// The predicted layer (`Restored` is scored against the truth's `Clean`).
    pub layer: Layer,
    pub alignment: Alignment,
    /// How the alignment is named in the plot's title.
    pub alignment_label: String,
    /// Maximum timestamp difference (s) of associated poses, as evo's --t_max_diff.
    pub max_diff: f64,
}

/// Pairs of (pred, gt) sequence folders.
pub fn pair_sequences(pred: &Path, gt: &Path) -> Result<Vec<(PathBuf, PathBuf)>> {
    if Sequence::is_sequence(gt) {
        if !Sequence::is_sequence(pred) {
            return Err(invalid(format!(
                "{}: no sequence.json (the ground truth is one sequence)",
                pred.display()
            )));
        }
        return Ok(vec![(pred.to_path_buf(), gt.to_path_buf())]);
    }
    let rd = std::fs::read_dir(gt)
        .map_err(|e| invalid(format!("{}: cannot list: {e}", gt.display())))?;
    let mut names: Vec<String> = Vec::new();
    for e in rd {
        let e = e.map_err(|e| invalid(format!("{}: {e}", gt.display())))?;
        if Sequence::is_sequence(&e.path()) {
            names.push(e.file_name().to_string_lossy().into_owned());
        }
    }
    if names.is_empty() {
        return Err(invalid(format!(
            "{}: neither a sequence nor a folder of sequences",
            gt.display()
        )));
    }
    names.sort();
    names
        .into_iter()
        .map(|n| {
            let p = pred.join(&n);
            if !Sequence::is_sequence(&p) {
                return Err(invalid(format!(
                    "{}: missing prediction for ground-truth sequence {n}",
                    p.display()
                )));
            }
            Ok((p, gt.join(&n)))
        })
        .collect()
}

fn title_of(seq: &Sequence, folder: &Path) -> String {
    let preset = seq.meta.provenance["preset"]
        .as_str()
        .and_then(|p| p.parse::<nemosplat_data::Preset>().ok());
    match preset {
        Some(p) if folder.file_name().is_some() => {
            let name = folder
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            format!("{} ({name})", p.title())
        }
        _ => seq.meta.name.clone(),
    }
}

/// The predicted trajectory, ready to associate with the ground truth's by timestamp (evo's
/// rule). When fewer than 3 poses associate but the frames pair up (every predicted frame is a
/// ground-truth frame by name, or both have as many frames), the prediction takes the ground
/// truth's timestamps frame by frame, and a warning says so: a folder of images reconstructed
/// without the sequence's time base gets timestamps 0, 1, 2, ... Otherwise the error gives both
/// time ranges and how to fix it.
fn paired_by_time_or_frame(
    tg: &Trajectory,
    mut tp: Trajectory,
    gt: &Sequence,
    pred: &Sequence,
    max_diff: f64,
) -> Result<Trajectory> {
    if nemosplat_eval::ate::associate(tg, &tp, max_diff).len() >= 3 {
        return Ok(tp);
    }
    let range = |t: &Trajectory| {
        let lo = t.stamps.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = t.stamps.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        format!("{lo:.3}..{hi:.3} s")
    };
    let by_name: Option<Vec<f64>> = pred
        .meta
        .frames
        .iter()
        .map(|p| {
            gt.meta
                .frames
                .iter()
                .find(|g| g.name == p.name)
                .map(|g| g.stamp)
        })
        .collect();
    let (stamps, how) = match by_name {
        Some(s) => (s, "frame name"),
        None if pred.len() == gt.len() => (gt.meta.frames.iter().map(|g| g.stamp).collect(), "frame index"),
        None => {
            return Err(invalid(format!(
                "the timestamps of {} ({}, {} frames) and {} ({}, {} frames) do not associate within {max_diff} s and the frames do not pair by name or count: reconstruct from the sequence folder (or its images/), or pass --fps",
                pred.root.display(),
                range(&tp),
                pred.len(),
                gt.root.display(),
                range(tg),
                gt.len()
            )))
        }
    };
    tracing::warn!(
        pred = %pred.root.display(),
        pred_stamps = %range(&tp),
        gt_stamps = %range(tg),
        "timestamps do not associate: poses paired by {how}"
    );
    eprintln!(
        "note: {}: timestamps {} do not meet the ground truth's {}; poses paired by {how}",
        pred.root.display(),
        range(&tp),
        range(tg)
    );
    tp.stamps = stamps;
    Ok(tp)
}

/// Scores one sequence pair; writes its trajectory plot into `out`.
pub fn score_sequence(
    a: &EvalOptions,
    pred_dir: &Path,
    gt_dir: &Path,
    lpips: Option<&Lpips>,
    out: &Path,
) -> Result<(SequenceScores, String)> {
    let pred = Sequence::open(pred_dir)?;
    let gt = Sequence::open(gt_dir)?;
    let name = gt_dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| gt.meta.name.clone());
    let alignment = a.alignment;
    let mut ate_summary = None;
    if let (Some(tg), Some(tp)) = (trajectory(&gt), trajectory(&pred)) {
        let tp = paired_by_time_or_frame(&tg, tp, &gt, &pred, a.max_diff)?;
        let r = ate(&tg, &tp, alignment, a.max_diff).map_err(|e| {
            invalid(format!("{}: {e}", {
                format!("ATE of {} against {}", pred_dir.display(), gt_dir.display())
            }))
        })?;
        let aligned: Vec<[f64; 3]> = tp.positions.iter().map(|p| r.alignment.apply(p)).collect();
        let title = format!("{name}: ATE RMSE {:.4} ({})", r.rmse, a.alignment_label);
        let cv = plot_trajectories(&tg.positions, &aligned, &title, 720, 600);
        let png = nemosplat_data::io::encode_rgb8_png(&cv.rgb, cv.width, cv.height)?;
        write_atomic(&out.join(format!("trajectory_{name}.png")), &png)?;
        ate_summary = Some(AteSummary {
            rmse: r.rmse,
            mean: r.mean,
            median: r.median,
            max: r.max,
            scale: r.alignment.scale,
            n_pairs: r.n_pairs,
        });
    }
    let (ps, gs, split) = match a.split {
        Split::Frames => (pred.clone(), gt.clone(), "frames"),
        Split::Heldout => (
            pred.heldout()?
                .ok_or_else(|| invalid(format!("{}: no heldout/ sequence", pred_dir.display())))?,
            gt.heldout()?
                .ok_or_else(|| invalid(format!("{}: no heldout/ sequence", gt_dir.display())))?,
            "heldout",
        ),
        Split::Auto => match (pred.heldout()?, gt.heldout()?) {
            (Some(p), Some(g)) => (p, g, "heldout"),
            _ => (pred.clone(), gt.clone(), "frames"),
        },
    };
    let layer = a.layer;
    // A restoration is scored against the water-free truth.
    let gt_layer = match layer {
        Layer::Restored => Layer::Clean,
        l => l,
    };
    let mut images = Vec::new();
    if gs.has_layer(gt_layer) {
        for (i, f) in gs.meta.frames.iter().enumerate() {
            let j = ps
                .meta
                .frames
                .iter()
                .position(|p| p.name == f.name)
                .ok_or_else(|| {
                    invalid({
                        format!(
                            "{}: no frame {:?} in the prediction",
                            ps.root.display(),
                            f.name
                        )
                    })
                })?;
            let g = gs.rgb(gt_layer, i)?;
            let p = ps.rgb(layer, j)?;
            if (p.width, p.height) != (g.width, g.height) {
                return Err(invalid(format!(
                    "{}: frame {:?} is {}x{}, ground truth is {}x{}",
                    ps.root.display(),
                    f.name,
                    p.width,
                    p.height,
                    g.width,
                    g.height
                )));
            }
            let pd: Vec<f64> = p.data.iter().map(|&v| v as f64).collect();
            let gd: Vec<f64> = g.data.iter().map(|&v| v as f64).collect();
            let (w, h) = (g.width, g.height);
            images.push(ImageScores {
                name: f.name.clone(),
                psnr: psnr(&pd, &gd)?,
                ssim: ssim_3dgs(&pd, &gd, w, h)?,
                ssim_skimage: ssim_skimage(&pd, &gd, w, h)?,
                lpips: match lpips {
                    Some(l) => Some(l.distance(&p.data, &g.data, w, h)?),
                    None => None,
                },
            });
        }
    }
    Ok((
        SequenceScores {
            name,
            title: title_of(&gt, gt_dir),
            ate: ate_summary,
            images,
        },
        split.to_string(),
    ))
}
