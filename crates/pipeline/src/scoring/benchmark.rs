//! The benchmark of reconstructions against simple baselines (what `nemosplat benchmark`
//! prints), per sequence and on average:
//!
//! | metric | model | baseline |
//! |---|---|---|
//! | ATE RMSE after Sim(3) alignment | predicted poses | every frame at the identity |
//! | depth AbsRel after per-frame median scaling | predicted depth | a constant depth |
//! | dynamic-mask IoU | predicted mask | no pixel dynamic |
//! | novel views between frames, PSNR / SSIM / LPIPS | rendered `I_obs` | the nearest input frame |
//! | restored J against the clean ground truth, PSNR | `restored/` | the raw input |
//! | rendered J_GS against the clean ground truth, PSNR | `clean/` | the raw input |
//!
//! Two restorations: `restored/` inverts the formation model on each recorded frame with the
//! predicted medium and depth (the media head's work alone), `clean/` renders J from the
//! Gaussians (the media head's and the Gaussian head's together). Depth and J are scored on
//! ground-truth surface pixels (not open water: J is black there by definition, the raw frame
//! shows water). Without ground truth, [`holdout_table`] lists the held-out frames of real
//! footage (`reconstruct --holdout-every K`).

use super::{invalid, trajectory};
use crate::Result;
use nemosplat_data::{Layer, MaskKind, Sequence};
use nemosplat_eval::ate::{ate, Alignment};
use nemosplat_eval::image::{psnr, ssim_3dgs};
use nemosplat_eval::lpips::Lpips;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// PSNR on the pixels of `mask` (all channels).
fn masked_psnr(a: &[f32], b: &[f32], mask: &[bool]) -> f64 {
    nemosplat_eval::image::masked_psnr(a, b, Some(mask))
}

/// One metric, model and baseline, and which direction is better.
#[derive(Clone, Debug, Serialize)]
pub struct Pair {
    pub model: f64,
    pub baseline: f64,
    pub higher_is_better: bool,
}

impl Pair {
    fn beats(&self) -> bool {
        if self.higher_is_better {
            self.model > self.baseline
        } else {
            self.model < self.baseline
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct SequenceBench {
    pub name: String,
    pub ate_rmse: Pair,
    pub depth_absrel: Pair,
    pub dynamic_iou: Pair,
    pub novel_psnr: Pair,
    pub novel_ssim: Pair,
    pub novel_lpips: Pair,
    pub restored_psnr: Pair,
    pub rendered_j_psnr: Pair,
    /// What `restored/` can reach: the recorded frames restored with the true depth and medium
    /// (the same `t_min` clamp, from the same 8-bit frames), PSNR on the same pixels; `None`
    /// when the ground truth has no medium.
    pub restored_bound_psnr: Option<f64>,
}

fn f64v(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// Median of `gt / pred` over `valid`, the per-frame scale of a depth without metric scale.
fn median_scale(pred: &[f32], gt: &[f32], valid: &[bool]) -> f64 {
    let mut r: Vec<f64> = pred
        .iter()
        .zip(gt)
        .zip(valid)
        .filter(|((p, g), v)| **v && **p > 0.0 && **g > 0.0)
        .map(|((p, g), _)| *g as f64 / *p as f64)
        .collect();
    if r.is_empty() {
        return 1.0;
    }
    r.sort_by(f64::total_cmp);
    r[r.len() / 2]
}

fn absrel(pred: &[f32], gt: &[f32], valid: &[bool]) -> (f64, usize) {
    let s = median_scale(pred, gt, valid);
    let mut sum = 0.0;
    let mut n = 0;
    for ((p, g), v) in pred.iter().zip(gt).zip(valid) {
        if *v && *g > 0.0 {
            sum += (s * *p as f64 - *g as f64).abs() / *g as f64;
            n += 1;
        }
    }
    (sum, n)
}

/// Novel views between frames (`heldout/`): PSNR, SSIM and LPIPS of the prediction and of the
/// nearest input frame copied, means over the views.
fn novel_views(
    pred: &Sequence,
    gt: &Sequence,
    lpips: &Lpips,
    name: &str,
) -> Result<(Pair, Pair, Pair)> {
    let n = gt.len();
    let (w, h) = (gt.meta.width, gt.meta.height);
    let gh = gt
        .heldout()?
        .ok_or_else(|| invalid(format!("{name}: ground truth without heldout/")))?;
    let ph = pred.heldout()?.ok_or_else(|| {
        invalid(format!(
            "{name}: prediction without heldout/ (reconstruct with --novel-stamps-from GT)"
        ))
    })?;
    if ph.len() != gh.len() {
        return Err(invalid(format!(
            "{name}: {} predicted novel views for {} held-out views",
            ph.len(),
            gh.len()
        )));
    }
    let (mut p_m, mut p_b, mut s_m, mut s_b, mut l_m, mut l_b) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for i in 0..gh.len() {
        let g = gh.rgb(Layer::Images, i)?.data;
        let p = ph.rgb(Layer::Images, i)?.data;
        let t = gh.meta.frames[i].stamp;
        let near = (0..n)
            .min_by(|&a, &b| {
                (gt.meta.frames[a].stamp - t)
                    .abs()
                    .total_cmp(&(gt.meta.frames[b].stamp - t).abs())
            })
            .unwrap_or(0);
        let copy = gt.rgb(Layer::Images, near)?.data;
        let (g64, p64, c64) = (f64v(&g), f64v(&p), f64v(&copy));
        p_m += psnr(&p64, &g64)?;
        p_b += psnr(&c64, &g64)?;
        s_m += ssim_3dgs(&p64, &g64, w, h)?;
        s_b += ssim_3dgs(&c64, &g64, w, h)?;
        l_m += lpips.distance(&p, &g, w, h)?;
        l_b += lpips.distance(&copy, &g, w, h)?;
    }
    let k = gh.len().max(1) as f64;
    let pair = |model: f64, baseline: f64, higher_is_better| Pair {
        model: model / k,
        baseline: baseline / k,
        higher_is_better,
    };
    Ok((
        pair(p_m, p_b, true),
        pair(s_m, s_b, true),
        pair(l_m, l_b, false),
    ))
}

fn bench_one(pred: &Sequence, gt: &Sequence, lpips: &Lpips, name: &str) -> Result<SequenceBench> {
    let n = gt.len();
    if pred.len() != n {
        return Err(invalid(format!(
            "{name}: {} predicted frames for {n} ground-truth frames",
            pred.len()
        )));
    }
    let (w, h) = (gt.meta.width, gt.meta.height);
    if (pred.meta.width, pred.meta.height) != (w, h) {
        return Err(invalid(format!("{name}: predicted frames are not {w}x{h}")));
    }
    // Poses.
    let tg =
        trajectory(gt).ok_or_else(|| invalid(format!("{name}: ground truth without poses")))?;
    let tp =
        trajectory(pred).ok_or_else(|| invalid(format!("{name}: prediction without poses")))?;
    let model_ate = ate(&tg, &tp, Alignment::Sim3, 0.01)?.rmse;
    // Identity poses put every camera at one point; the best similarity maps that point to the
    // ground-truth centroid (a zero scale), so the ATE is the trajectory's spread about it.
    let c = tg
        .positions
        .iter()
        .fold([0.0; 3], |a, p| [a[0] + p[0], a[1] + p[1], a[2] + p[2]]);
    let m = tg.positions.len().max(1) as f64;
    let c = c.map(|v| v / m);
    let base_ate = (tg
        .positions
        .iter()
        .map(|p| (0..3).map(|k| (p[k] - c[k]).powi(2)).sum::<f64>())
        .sum::<f64>()
        / m)
        .sqrt();
    // Per frame: depth, masks, restoration.
    let (mut ar_m, mut ar_b, mut ar_n) = (0.0, 0.0, 0usize);
    let (mut inter, mut union) = (0usize, 0usize);
    let (mut j_m, mut j_b, mut r_m) = (Vec::new(), Vec::new(), Vec::new());
    let mut r_bound = Some(Vec::new());
    for i in 0..n {
        let water = gt
            .mask(MaskKind::Water, i)?
            .ok_or_else(|| invalid(format!("{name}: no ground-truth water mask")))?;
        let surface: Vec<bool> = water.iter().map(|w| !w).collect();
        let gd = gt
            .depth(i)?
            .ok_or_else(|| invalid(format!("{name}: no ground-truth depth")))?;
        let pd = pred
            .depth(i)?
            .ok_or_else(|| invalid(format!("{name}: no predicted depth")))?;
        let (s, c) = absrel(&pd, &gd, &surface);
        ar_m += s;
        ar_n += c;
        let (s, _) = absrel(&vec![1.0; gd.len()], &gd, &surface);
        ar_b += s;
        let gm = gt
            .mask(MaskKind::Dynamic, i)?
            .ok_or_else(|| invalid(format!("{name}: no ground-truth dynamic mask")))?;
        let pm = pred
            .mask(MaskKind::Dynamic, i)?
            .ok_or_else(|| invalid(format!("{name}: no predicted dynamic mask")))?;
        for (a, b) in gm.iter().zip(&pm) {
            inter += (*a && *b) as usize;
            union += (*a || *b) as usize;
        }
        let clean = gt.rgb(Layer::Clean, i)?.data;
        j_m.push(masked_psnr(
            &pred.rgb(Layer::Clean, i)?.data,
            &clean,
            &surface,
        ));
        let raw = gt.rgb(Layer::Images, i)?.data;
        j_b.push(masked_psnr(&raw, &clean, &surface));
        let restored = pred.rgb(Layer::Restored, i).map_err(|e| {
            invalid(format!(
                "{name}: no restored/ frame {i} (reconstruct again with this version): {e}"
            ))
        })?;
        r_m.push(masked_psnr(&restored.data, &clean, &surface));
        r_bound = match (r_bound, gt.medium(i)?) {
            (Some(mut v), Some(m)) => {
                let j = nemosplat_medium::restore(&raw, &gd, &m, nemosplat_medium::DEFAULT_T_MIN)
                    .map_err(|e| invalid(format!("{name}: restoring frame {i}: {e}")))?;
                let j: Vec<f32> = j.iter().map(|v| v.clamp(0.0, 1.0)).collect();
                v.push(masked_psnr(&j, &clean, &surface));
                Some(v)
            }
            _ => None,
        };
    }
    // The IoU of two empty masks is 1 (nothing to find, nothing found), of "none" otherwise 0.
    let iou = crate::scoring::calibration::iou((inter as u64, union as u64));
    let base_iou = if union == 0 { 1.0 } else { 0.0 };
    let (novel_psnr, novel_ssim, novel_lpips) = novel_views(pred, gt, lpips, name)?;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    Ok(SequenceBench {
        name: name.to_string(),
        ate_rmse: Pair {
            model: model_ate,
            baseline: base_ate,
            higher_is_better: false,
        },
        depth_absrel: Pair {
            model: ar_m / ar_n.max(1) as f64,
            baseline: ar_b / ar_n.max(1) as f64,
            higher_is_better: false,
        },
        dynamic_iou: Pair {
            model: iou,
            baseline: base_iou,
            higher_is_better: true,
        },
        novel_psnr,
        novel_ssim,
        novel_lpips,
        restored_psnr: Pair {
            model: mean(&r_m),
            baseline: mean(&j_b),
            higher_is_better: true,
        },
        rendered_j_psnr: Pair {
            model: mean(&j_m),
            baseline: mean(&j_b),
            higher_is_better: true,
        },
        restored_bound_psnr: r_bound.map(|v| mean(&v)),
    })
}

fn pairs(s: &SequenceBench) -> [(&'static str, &Pair); 8] {
    [
        ("ATE RMSE, Sim(3) (vs identity poses)", &s.ate_rmse),
        (
            "depth AbsRel, median-scaled (vs constant depth)",
            &s.depth_absrel,
        ),
        ("dynamic-mask IoU (vs no dynamic pixel)", &s.dynamic_iou),
        (
            "novel views PSNR dB (vs nearest input frame)",
            &s.novel_psnr,
        ),
        ("novel views SSIM (vs nearest input frame)", &s.novel_ssim),
        ("novel views LPIPS (vs nearest input frame)", &s.novel_lpips),
        ("restored J PSNR dB (vs the raw input)", &s.restored_psnr),
        (
            "rendered J_GS PSNR dB (vs the raw input)",
            &s.rendered_j_psnr,
        ),
    ]
}

/// The Markdown table: one row per metric, model / baseline per sequence and the mean.
pub fn table(rows: &[SequenceBench]) -> String {
    let mut md = String::from("| metric |");
    for r in rows {
        md.push_str(&format!(" {} |", r.name));
    }
    md.push_str(" mean | model better |\n|---|");
    for _ in rows {
        md.push_str("---:|");
    }
    md.push_str("---:|---|\n");
    let labels = pairs(&rows[0]).map(|p| p.0);
    for (m, label) in labels.iter().enumerate() {
        md.push_str(&format!("| {label} |"));
        let (mut sm, mut sb) = (0.0, 0.0);
        for r in rows {
            let p = pairs(r)[m].1;
            md.push_str(&format!(" {:.3} / {:.3} |", p.model, p.baseline));
            sm += p.model;
            sb += p.baseline;
        }
        let k = rows.len() as f64;
        let avg = Pair {
            model: sm / k,
            baseline: sb / k,
            higher_is_better: pairs(&rows[0])[m].1.higher_is_better,
        };
        let wins = rows.iter().filter(|r| pairs(r)[m].1.beats()).count();
        md.push_str(&format!(
            " {:.3} / {:.3} | {} of {} |\n",
            avg.model,
            avg.baseline,
            wins,
            rows.len()
        ));
    }
    md.push_str("\nEach cell: model / baseline.\n");
    let bounds: Vec<String> = rows
        .iter()
        .filter_map(|r| r.restored_bound_psnr.map(|b| format!("{} {b:.3}", r.name)))
        .collect();
    if bounds.len() == rows.len() {
        let k = rows.len() as f64;
        let m = rows
            .iter()
            .filter_map(|r| r.restored_bound_psnr)
            .sum::<f64>()
            / k;
        md.push_str(&format!(
            "\nrestored J with the true depth and medium (what `restored/` can reach from 8-bit \
             frames with the transmission clamped at t_min), PSNR dB: {}; mean {m:.3}.\n",
            bounds.join(", ")
        ));
    }
    md
}

fn sequences(dir: &Path) -> Result<Vec<PathBuf>> {
    if Sequence::is_sequence(dir) {
        return Ok(vec![dir.to_path_buf()]);
    }
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| invalid(format!("listing {}: {e}", dir.display())))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| Sequence::is_sequence(p))
        .collect();
    v.sort();
    if v.is_empty() {
        return Err(invalid(format!(
            "{}: no sequence (sequence.json) found",
            dir.display()
        )));
    }
    Ok(v)
}

/// The benchmark of every reconstruction under `pred` (a sequence, or a folder of them matched
/// by name with the sequences under `gt`); ground truth without a reconstruction is listed.
pub fn bench_dir(
    pred: &Path,
    gt: &Path,
    lpips: &Lpips,
) -> Result<(Vec<SequenceBench>, Vec<String>)> {
    let gts = sequences(gt)?;
    let single = gts.len() == 1 && Sequence::is_sequence(pred);
    let (mut rows, mut missing) = (Vec::new(), Vec::new());
    for g in &gts {
        let name = g
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let p = if single {
            pred.to_path_buf()
        } else {
            pred.join(&name)
        };
        if !single && !p.exists() {
            missing.push(name);
            continue;
        }
        let gt = Sequence::open(g).map_err(|e| invalid(format!("reading {}: {e}", g.display())))?;
        let pr =
            Sequence::open(&p).map_err(|e| invalid(format!("reading {}: {e}", p.display())))?;
        rows.push(bench_one(&pr, &gt, lpips, &name)?);
    }
    if rows.is_empty() {
        return Err(invalid(format!(
            "{}: no reconstruction of any sequence of {}",
            pred.display(),
            gt.display()
        )));
    }
    Ok((rows, missing))
}

/// The ablation table: for each ablation, the mean of each metric over the sequences it shares
/// with the model, the model's mean over the same sequences, and on how many of them the model
/// is better (ties, as where an ablation leaves a metric unchanged, counted apart).
pub fn ablation_table(
    model: &[SequenceBench],
    ablations: &[(String, Vec<SequenceBench>)],
) -> String {
    let mut md = String::from("| metric (mean) |");
    for (label, rows) in ablations {
        md.push_str(&format!(
            " model / {label} ({} seq.) | model better |",
            rows.len()
        ));
    }
    md.push_str("\n|---|");
    for _ in ablations {
        md.push_str("---:|---|");
    }
    md.push('\n');
    let labels = pairs(&model[0]).map(|p| p.0);
    for (m, label) in labels.iter().enumerate() {
        let name = label.split(" (vs").next().unwrap_or(label);
        md.push_str(&format!("| {name} |"));
        for (_, rows) in ablations {
            let (mut wins, mut ties, mut n) = (0, 0, 0);
            let (mut sm, mut sa) = (0.0, 0.0);
            for r in rows {
                if let Some(f) = model.iter().find(|f| f.name == r.name) {
                    let cmp = Pair {
                        model: pairs(f)[m].1.model,
                        baseline: pairs(r)[m].1.model,
                        higher_is_better: pairs(f)[m].1.higher_is_better,
                    };
                    wins += usize::from(cmp.beats());
                    ties += usize::from(cmp.model == cmp.baseline);
                    sm += cmp.model;
                    sa += cmp.baseline;
                    n += 1;
                }
            }
            let k = n.max(1) as f64;
            let tie = if ties > 0 {
                format!(" ({ties} equal)")
            } else {
                String::new()
            };
            md.push_str(&format!(
                " {:.3} / {:.3} | {wins} of {n}{tie} |",
                sm / k,
                sa / k
            ));
        }
        md.push('\n');
    }
    md.push_str("\nEach cell: the model / the ablation, means over the sequences both have.\n");
    md
}

/// The held-out table of `reconstruct --holdout-every` folders (`holdout/metrics.json`).
pub fn holdout_table(pred: &Path) -> Result<String> {
    let mut dirs: Vec<PathBuf> = if pred.join("holdout/metrics.json").is_file() {
        vec![pred.to_path_buf()]
    } else {
        std::fs::read_dir(pred)
            .map_err(|e| invalid(format!("reading {}: {e}", pred.display())))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join("holdout/metrics.json").is_file())
            .collect()
    };
    dirs.sort();
    if dirs.is_empty() {
        return Err(invalid(format!(
            "{}: no holdout/metrics.json (reconstruct with --holdout-every K, or pass --gt)",
            pred.display()
        )));
    }
    let mut md = String::from("| sequence | K | PSNR | copy PSNR | SSIM | copy SSIM | LPIPS | copy LPIPS |\n|---|---:|---:|---:|---:|---:|---:|---:|\n");
    for d in dirs {
        let p = d.join("holdout/metrics.json");
        let v: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(&p)
                .map_err(|e| invalid(format!("reading {}: {e}", p.display())))?,
        )
        .map_err(|e| invalid(format!("{}: invalid JSON: {e}", p.display())))?;
        let m = &v["mean"];
        let f = |k: &str| m[k].as_f64().map_or("-".to_string(), |x| format!("{x:.3}"));
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
            d.file_name()
                .map_or(String::new(), |s| s.to_string_lossy().into_owned()),
            v["k"],
            f("psnr"),
            f("copy_psnr"),
            f("ssim"),
            f("copy_ssim"),
            f("lpips"),
            f("copy_lpips")
        ));
    }
    Ok(md)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    fn bench(name: &str, v: f64) -> SequenceBench {
        let p = |higher_is_better| Pair {
            model: v,
            baseline: 0.5,
            higher_is_better,
        };
        SequenceBench {
            name: name.into(),
            ate_rmse: p(false),
            depth_absrel: p(false),
            dynamic_iou: p(true),
            novel_psnr: p(true),
            novel_ssim: p(true),
            novel_lpips: p(false),
            restored_psnr: p(true),
            rendered_j_psnr: p(true),
            restored_bound_psnr: None,
        }
    }

    #[test]
    fn the_ablation_table_compares_on_shared_sequences_in_each_metrics_direction() {
        let model = [bench("a", 1.0), bench("b", 3.0)];
        // The ablation has only "a", with a lower value: better for ATE, AbsRel and LPIPS,
        // worse for the others.
        let md = ablation_table(&model, &[("no x".into(), vec![bench("a", 0.25)])]);
        let row = |label: &str| {
            md.lines()
                .find(|l| l.starts_with(&format!("| {label} |")))
                .unwrap_or_else(|| panic!("no row {label} in\n{md}"))
                .to_string()
        };
        assert!(md.contains("model / no x (1 seq.)"), "{md}");
        // Means over the shared sequence "a" only (the model's "b" is not compared).
        assert_eq!(
            row("ATE RMSE, Sim(3)"),
            "| ATE RMSE, Sim(3) | 1.000 / 0.250 | 0 of 1 |"
        );
        assert_eq!(
            row("dynamic-mask IoU"),
            "| dynamic-mask IoU | 1.000 / 0.250 | 1 of 1 |"
        );
        assert_eq!(
            row("novel views LPIPS"),
            "| novel views LPIPS | 1.000 / 0.250 | 0 of 1 |"
        );
        assert_eq!(
            row("rendered J_GS PSNR dB"),
            "| rendered J_GS PSNR dB | 1.000 / 0.250 | 1 of 1 |"
        );
        // An ablation that leaves a metric unchanged is a tie, not a loss.
        let same = ablation_table(&model, &[("same".into(), vec![bench("a", 1.0)])]);
        assert!(
            same.contains("| 1.000 / 1.000 | 0 of 1 (1 equal) |"),
            "{same}"
        );
    }
}
