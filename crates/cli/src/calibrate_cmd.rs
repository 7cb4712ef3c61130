//! `nemosplat calibrate --pred DIR --gt DIR --out DIR [--set-model MODEL.json]`: chooses the
//! dynamic-mask threshold `tau` (paper, Promptable Dynamic Disentangler: `M_i = P_final >= tau`)
//! on validation sequences. For each threshold on a grid it pools the mask IoU over each
//! sequence's frames (as `nemosplat benchmark` scores it), averages over sequences, and reports
//! the best; `--set-model` writes it into a model's `model.json` (`fusion.tau`), which
//! `reconstruct` then uses. Calibrate on sequences that are neither trained on nor used to
//! report results: choosing tau on the evaluation sequences would flatter the IoU.

use anyhow::{bail, Context, Result};
use clap::Args;
use nemosplat_data::{MaskKind, Sequence};
use nemosplat_pipeline::scoring::calibration::{accumulate, best, grid, iou};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// Folder of reconstructions (one sub-folder per sequence, with masks/dynamic_prob/).
    #[arg(long)]
    pub pred: PathBuf,
    /// Folder of the ground-truth sequences (same sub-folder names).
    #[arg(long)]
    pub gt: PathBuf,
    /// Where calibration.md and calibration.json go.
    #[arg(long)]
    pub out: PathBuf,
    /// A model's model.json whose `fusion.tau` is set to the chosen threshold.
    #[arg(long)]
    pub set_model: Option<PathBuf>,
}

/// Runs `nemosplat calibrate`.
pub fn run(a: &CalibrateArgs) -> Result<()> {
    let taus = grid();
    let mut names: Vec<String> = std::fs::read_dir(&a.pred)
        .with_context(|| format!("reading {}", a.pred.display()))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().join("sequence.json").is_file())
        .filter_map(|e| e.file_name().to_str().map(str::to_string))
        .collect();
    names.sort();
    if names.is_empty() {
        bail!(
            "{}: no reconstructions (sub-folders with sequence.json)",
            a.pred.display()
        );
    }
    let mut per_seq: Vec<Vec<f64>> = Vec::new();
    for name in &names {
        let pred = Sequence::open(&a.pred.join(name))
            .with_context(|| format!("opening the reconstruction {name}"))?;
        let gt = Sequence::open(&a.gt.join(name))
            .with_context(|| format!("opening the ground truth of {name}"))?;
        if pred.len() != gt.len() {
            bail!(
                "{name}: {} predicted frames for {} ground-truth frames",
                pred.len(),
                gt.len()
            );
        }
        let mut acc = vec![(0u64, 0u64); taus.len()];
        for i in 0..gt.len() {
            let prob = pred.dynamic_prob(i)?.with_context(|| {
                format!(
                    "{}: no masks/dynamic_prob/ (reconstruct again with this version)",
                    pred.root.display()
                )
            })?;
            let truth = gt
                .mask(MaskKind::Dynamic, i)?
                .with_context(|| format!("{}: no masks/dynamic/", gt.root.display()))?;
            accumulate(&prob, &truth, &taus, &mut acc);
        }
        per_seq.push(acc.into_iter().map(iou).collect());
    }
    let mean: Vec<f64> = (0..taus.len())
        .map(|k| per_seq.iter().map(|s| s[k]).sum::<f64>() / per_seq.len() as f64)
        .collect();
    let b = best(&taus, &mean);
    let mut md = format!(
        "# Dynamic-mask threshold calibration\n\nMask IoU pooled over each sequence's frames at `P_final >= tau`; best mean: **tau = {:.2}** (IoU {:.3}; at 0.50: {:.3}).\n\n| tau | {} | mean |\n|---:|{}---:|\n",
        taus[b],
        mean[b],
        mean[9],
        names.join(" | "),
        "---:|".repeat(names.len())
    );
    for k in 0..taus.len() {
        let cells: Vec<String> = per_seq.iter().map(|s| format!("{:.3}", s[k])).collect();
        let mark = if k == b { " **best**" } else { "" };
        md += &format!(
            "| {:.2}{mark} | {} | {:.3} |\n",
            taus[k],
            cells.join(" | "),
            mean[k]
        );
    }
    let json = serde_json::json!({
        "best_tau": taus[b],
        "best_mean_iou": mean[b],
        "taus": taus,
        "mean_iou": mean,
        "sequences": names,
        "iou": per_seq,
    });
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    nemosplat_data::io::write_atomic(&a.out.join("calibration.md"), md.as_bytes())?;
    nemosplat_data::io::write_atomic(
        &a.out.join("calibration.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    print!("{md}");
    if let Some(m) = &a.set_model {
        let text =
            std::fs::read_to_string(m).with_context(|| format!("reading {}", m.display()))?;
        let mut cfg: nemosplat_model::net::NemoSplatConfig = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a NemoSplat configuration", m.display()))?;
        cfg.fusion.tau = taus[b];
        nemosplat_data::io::write_atomic(m, serde_json::to_string_pretty(&cfg)?.as_bytes())?;
        println!("{}: fusion.tau = {:.2}", m.display(), taus[b]);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sweep_counts_by_hand() {
        // Four pixels: probabilities 0.1, 0.4, 0.6, 0.9; truth on the last two.
        let prob = [0.1, 0.4, 0.6, 0.9];
        let truth = [false, false, true, true];
        let taus = [0.05, 0.5, 0.7, 0.95];
        let mut acc = vec![(0, 0); 4];
        accumulate(&prob, &truth, &taus, &mut acc);
        // tau 0.05: all predicted, I 2, U 4; 0.5: exactly the truth; 0.7: one of two; 0.95: none.
        assert_eq!(acc, vec![(2, 4), (2, 2), (1, 2), (0, 2)], "counts");
        let ious: Vec<f64> = acc.iter().map(|&c| iou(c)).collect();
        assert_eq!(ious, vec![0.5, 1.0, 0.5, 0.0], "IoU");
        assert_eq!(best(&taus, &ious), 1, "best threshold");
        // Ties go to the threshold nearest 0.5.
        assert_eq!(best(&[0.3, 0.45, 0.7], &[0.8, 0.8, 0.8]), 1, "tie");
        assert_eq!(iou((0, 0)), 1.0, "two empty masks agree");
    }
}
