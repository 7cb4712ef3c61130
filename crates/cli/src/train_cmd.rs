//! `nemosplat train --config configs/small.toml --data DIR... --out RUN [--resume]`: the
//! staged training of `nemosplat-train` with a progress bar; writes `RUN/log.jsonl`,
//! `RUN/loss_curve.png`, checkpoints, and `RUN/model.safetensors` (+ `model.json`).

use anyhow::{bail, Context, Result};
use clap::Args;
use nemosplat_train::trainer::{loss_curve, TrainConfig, Trainer};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Training configuration (TOML; every field optional, defaults in `TrainConfig`).
    #[arg(long)]
    pub config: PathBuf,
    /// Sequences in the dataset format, or folders of them.
    #[arg(long, num_args = 1.., required = true)]
    pub data: Vec<PathBuf>,
    /// Run folder (created).
    #[arg(long)]
    pub out: PathBuf,
    /// Continue the run in OUT from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Only redraw OUT/loss_curve.png from OUT/log.jsonl (no data, no step).
    #[arg(long)]
    pub plot_only: bool,
    /// Stop after this many steps of this invocation (the schedule stays; resume continues).
    #[arg(long)]
    pub max_steps: Option<u64>,
}

/// Reads a training configuration, naming the file on error.
pub fn read_config(path: &std::path::Path) -> Result<TrainConfig> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading the training configuration {}", path.display()))?;
    toml::from_str(&text)
        .with_context(|| format!("{}: not a valid training configuration", path.display()))
}

pub fn run(a: &TrainArgs) -> Result<()> {
    if a.plot_only {
        loss_curve(&a.out.join("log.jsonl"), &a.out.join("loss_curve.png"))?;
        println!("{}", a.out.join("loss_curve.png").display());
        return Ok(());
    }
    let cfg = read_config(&a.config)?;
    let dir = nemosplat_model::text::MiniLm::default_dir();
    let text = nemosplat_model::text::MiniLm::load(&dir).with_context(|| {
        format!(
            "loading the MiniLM text encoder from {} (run scripts/fetch_minilm.sh)",
            dir.display()
        )
    })?;
    let t0 = std::time::Instant::now();
    let mut tr = Trainer::new(cfg, &a.data, &a.out, &text, a.resume)
        .with_context(|| format!("preparing the run in {}", a.out.display()))?;
    let total = tr.total_steps();
    eprintln!(
        "training {} on {} sequences: {} steps over {} stages, {} trainable values in stage {}",
        tr.config.model,
        tr.sequences(),
        total,
        tr.config.stages.len(),
        tr.store.trainable_count(),
        tr.position.stage_index + 1
    );
    let bar = indicatif::ProgressBar::new(total);
    bar.set_position(tr.position.global_step);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} [{elapsed_precise} < {eta_precise}] {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut done = 0u64;
    let mut last = None;
    while a.max_steps.is_none_or(|m| done < m) {
        let Some(rec) = tr.step()? else { break };
        bar.set_position(rec.step + 1);
        bar.set_message(format!(
            "{:?} loss {:.4} ({:.1} s/step)",
            rec.stage,
            rec.terms.get("total").copied().unwrap_or(f64::NAN),
            rec.seconds
        ));
        done += 1;
        last = Some(rec);
    }
    bar.finish_and_clear();
    if done > 0
        && !tr
            .position
            .global_step
            .is_multiple_of(tr.config.checkpoint_every.max(1) as u64)
    {
        tr.checkpoint()?;
    }
    loss_curve(&a.out.join("log.jsonl"), &a.out.join("loss_curve.png"))?;
    if tr.position.global_step >= total {
        let model = a.out.join("model.safetensors");
        let bytes = tr.export(&model)?;
        eprintln!("model: {} ({:.1} MB)", model.display(), bytes as f64 / 1e6);
    } else if done == 0 {
        bail!("no step was run");
    }
    let secs = t0.elapsed().as_secs_f64();
    let summary = serde_json::json!({
        "steps_this_run": done,
        "global_step": tr.position.global_step,
        "total_steps": total,
        "seconds": secs,
        "last": last,
    });
    nemosplat_data::io::write_atomic(
        &a.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    println!(
        "{done} steps in {secs:.1} s; run at step {}/{total}; log {}",
        tr.position.global_step,
        a.out.join("log.jsonl").display()
    );
    Ok(())
}
