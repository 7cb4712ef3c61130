//! `nemosplat benchmark --pred DIR --gt DIR`: a trained model's reconstructions against simple
//! baselines (`nemosplat_pipeline::scoring::benchmark` scores them; this prints and writes
//! `benchmark.json`, `benchmark.md` and `ablations.md`). Without `--gt`: the held-out table of
//! `reconstruct --holdout-every K` folders.

use anyhow::{bail, Context, Result};
use clap::Args;
use nemosplat_data::io::write_atomic;
use nemosplat_eval::lpips::{default_weights_dir, Lpips, LpipsNet};
use nemosplat_pipeline::scoring::benchmark::{ablation_table, bench_dir, holdout_table, table};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct BenchmarkArgs {
    /// Reconstructions (one sequence folder or a folder of them, matched by name).
    #[arg(long)]
    pub pred: PathBuf,
    /// Ground truth (from `nemosplat synth`, with `heldout/`). Without it, the held-out frames
    /// of real footage (`reconstruct --holdout-every K`): PRED's `holdout/metrics.json` (or each
    /// sub-folder's) as a table against the nearest-frame copy.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Where benchmark.json and benchmark.md go (default: PRED).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// An ablation's reconstructions, `LABEL=DIR` (repeatable): `ablations.md` then compares
    /// the model's metrics with each ablation's on the sequences that both have.
    #[arg(long = "ablation", value_name = "LABEL=DIR")]
    pub ablations: Vec<String>,
}

pub fn run(a: &BenchmarkArgs) -> Result<()> {
    let Some(gt) = &a.gt else {
        let md = holdout_table(&a.pred)?;
        println!("{md}");
        return Ok(());
    };
    let lpips = Lpips::load(LpipsNet::Alex, &default_weights_dir())
        .context("loading LPIPS (run scripts/fetch_lpips.sh)")?;
    // Parse every flag before the (slow) scoring.
    let abl: Vec<(String, PathBuf)> = a
        .ablations
        .iter()
        .map(|s| match s.split_once('=') {
            Some((l, d)) if !l.is_empty() && !d.is_empty() => Ok((l.to_string(), PathBuf::from(d))),
            _ => bail!("--ablation {s:?}: expected LABEL=DIR"),
        })
        .collect::<Result<_>>()?;
    let (rows, missing) = bench_dir(&a.pred, gt, &lpips)?;
    let out = a.out.clone().unwrap_or_else(|| a.pred.clone());
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    write_atomic(
        &out.join("benchmark.json"),
        serde_json::to_string_pretty(&rows)?.as_bytes(),
    )?;
    let mut md = table(&rows);
    if !missing.is_empty() {
        md.push_str(&format!(
            "\nNo reconstruction of: {}.\n",
            missing.join(", ")
        ));
    }
    write_atomic(&out.join("benchmark.md"), md.as_bytes())?;
    println!("{md}");
    if !abl.is_empty() {
        let mut ab = Vec::new();
        for (label, dir) in abl {
            let (r, _) = bench_dir(&dir, gt, &lpips)
                .with_context(|| format!("ablation {label} ({})", dir.display()))?;
            ab.push((label, r));
        }
        let md = ablation_table(&rows, &ab);
        write_atomic(&out.join("ablations.md"), md.as_bytes())?;
        println!("{md}");
    }
    Ok(())
}
