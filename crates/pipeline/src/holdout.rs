//! Held-out frames of a video without ground truth (issue 14, item 3): frames `i % K == K / 2`
//! add nothing to the scene; each is rendered from its own fitted pose (the scene frozen) with
//! the dynamic set and the medium of the nearest fitted frame, and scored against its recording
//! with PSNR, SSIM (3DGS convention) and LPIPS (AlexNet), beside the baseline that copies the
//! nearest fitted recording. Written as `holdout/NNNNNN.png` and `holdout/metrics.json`.

use crate::outputs::Reconstruction;
use crate::refinement::{fitted_frames, nearest_fitted, Holdout};
use crate::{PipelineError, Result};
use nemosplat_eval::image::{psnr, ssim_3dgs};
use nemosplat_eval::lpips::Lpips;
use nemosplat_scene::scene4d::{Content, Water};
use serde::Serialize;

/// The render's scores and the nearest-frame copy's, of one frame or their mean.
#[derive(Clone, Debug, Serialize)]
pub struct HoldoutMean {
    pub psnr: f64,
    pub ssim: f64,
    pub lpips: Option<f64>,
    pub copy_psnr: f64,
    pub copy_ssim: f64,
    pub copy_lpips: Option<f64>,
}

/// Scores of one held-out frame.
#[derive(Clone, Debug, Serialize)]
pub struct HoldoutFrame {
    pub index: usize,
    #[serde(flatten)]
    pub scores: HoldoutMean,
}

/// `holdout/metrics.json`, with the renders `[H, W, 3]` to write beside it.
#[derive(Clone, Debug, Serialize)]
pub struct HoldoutScores {
    pub k: usize,
    pub frames: Vec<HoldoutFrame>,
    pub mean: HoldoutMean,
    #[serde(skip)]
    pub renders: Vec<(usize, Vec<f32>)>,
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x.clamp(0.0, 1.0))).collect()
}

/// The three scores of `pred` against `truth`, `[H, W, 3]` each (quantised to 8 bits first, as
/// the files that are written and read back would be).
fn scores(
    pred: &[f32],
    truth: &[f32],
    w: usize,
    h: usize,
    lpips: Option<&Lpips>,
) -> Result<(f64, f64, Option<f64>)> {
    let q = |v: &[f32]| -> Vec<f32> {
        v.iter()
            .map(|&x| (x.clamp(0.0, 1.0) * 255.0).round() / 255.0)
            .collect()
    };
    let (p, t) = (q(pred), q(truth));
    let err =
        |e: nemosplat_eval::EvalError| PipelineError::Invalid(format!("held-out scores: {e}"));
    let (pd, td) = (f64s(&p), f64s(&t));
    let ps = psnr(&pd, &td).map_err(err)?;
    let ss = ssim_3dgs(&pd, &td, w, h).map_err(err)?;
    let lp = match lpips {
        Some(l) => Some(l.distance(&p, &t, w, h).map_err(err)?),
        None => None,
    };
    Ok((ps, ss, lp))
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        f64::NAN
    } else {
        s / n as f64
    }
}

/// Renders and scores the held-out frames of `rec` (whose cameras hold the fitted poses)
/// against `recorded: [F][H, W, 3]`.
pub fn score(
    rec: &Reconstruction,
    recorded: &[Vec<f32>],
    holdout: Holdout,
    lpips: Option<&Lpips>,
) -> Result<HoldoutScores> {
    let n = rec.frames.len();
    let (w, h) = (rec.width, rec.height);
    let fitted = fitted_frames(n, Some(holdout));
    if fitted.is_empty() || fitted.len() == n {
        return Err(PipelineError::Invalid(format!(
            "--holdout-every {}: {n} frames leave {} fitted and {} held out; both must be at least one",
            holdout.every,
            fitted.len(),
            n - fitted.len()
        )));
    }
    let mut frames = Vec::new();
    let mut renders = Vec::new();
    for i in (0..n).filter(|&i| holdout.holds_out(i)) {
        let near = nearest_fitted(&fitted, i);
        let medium = rec.frames[near].maps.load(w, h)?.medium;
        let r = rec.scene.render(
            &rec.scene.frames[i].camera,
            Content::WithDynamicOf(near),
            Water::With,
            Some(&medium),
        )?;
        let img = r.observed.unwrap_or_default();
        let (ps, ss, lp) = scores(&img, &recorded[i], w, h, lpips)?;
        let (cp, cs, cl) = scores(&recorded[near], &recorded[i], w, h, lpips)?;
        frames.push(HoldoutFrame {
            index: i,
            scores: HoldoutMean {
                psnr: ps,
                ssim: ss,
                lpips: lp,
                copy_psnr: cp,
                copy_ssim: cs,
                copy_lpips: cl,
            },
        });
        renders.push((i, img));
    }
    let m = |f: &dyn Fn(&HoldoutMean) -> f64| mean(frames.iter().map(|x| f(&x.scores)));
    let mo = |f: &dyn Fn(&HoldoutMean) -> Option<f64>| -> Option<f64> {
        frames
            .iter()
            .map(|x| f(&x.scores))
            .collect::<Option<Vec<f64>>>()
            .map(|v| mean(v.into_iter()))
    };
    let mean = HoldoutMean {
        psnr: m(&|f| f.psnr),
        ssim: m(&|f| f.ssim),
        lpips: mo(&|f| f.lpips),
        copy_psnr: m(&|f| f.copy_psnr),
        copy_ssim: m(&|f| f.copy_ssim),
        copy_lpips: mo(&|f| f.copy_lpips),
    };
    Ok(HoldoutScores {
        k: holdout.every,
        frames,
        mean,
        renders,
    })
}
