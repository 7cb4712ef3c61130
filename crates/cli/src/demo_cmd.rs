//! `nemosplat demo`: the README's main command. Synthesises a sequence the shipped model never
//! saw in training (seed 201), reconstructs it with the shipped model (`models/small`), scores
//! the reconstruction (`eval`: ATE, PSNR / SSIM / LPIPS of the novel views) and runs the
//! baseline comparison (`benchmark`), printing both tables. Each step is this binary's own
//! subcommand, run in turn in this process.

use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Where the ground truth, the reconstruction and the tables go.
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Preset of the synthetic sequence (boulder, coral, deepsea).
    #[arg(long, default_value = "coral")]
    pub preset: String,
    /// Seed of the synthetic sequence (training used 101-103).
    #[arg(long, default_value_t = 201)]
    pub seed: u64,
    /// Frames of the sequence.
    #[arg(long, default_value_t = 48)]
    pub frames: usize,
    /// Optional text prompt for the dynamic mask.
    #[arg(long)]
    pub prompt: Option<String>,
    /// Also run the test-time refinement (`reconstruct --refine`, about 2-3 more minutes on 2 cores).
    #[arg(long)]
    pub refine: bool,
}

/// One step, in this process: the subcommand's own code path, as a user would type it.
fn step(what: &str, args: &[String]) -> Result<()> {
    eprintln!("== {what}: nemosplat {}", args.join(" "));
    // Each step's printed peak heap is its own.
    crate::alloc::reset_peak();
    crate::run_args(args).with_context(|| format!("{what} failed"))
}

pub fn run(a: &DemoArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    let model = crate::reconstruct_cmd::default_model_path();
    if !model.is_file() {
        bail!(
            "the shipped model {} is missing (scripts/train_default.sh trains it)",
            model.display()
        );
    }
    let gt = a.out.join("gt").join(format!("{}_{}", a.preset, a.seed));
    let rec = a
        .out
        .join("reconstruction")
        .join(format!("{}_{}", a.preset, a.seed));
    let s = |p: &PathBuf| p.display().to_string();
    step(
        "synthesise",
        &[
            "synth".into(),
            "--preset".into(),
            a.preset.clone(),
            "--seed".into(),
            a.seed.to_string(),
            "--frames".into(),
            a.frames.to_string(),
            "--out".into(),
            s(&gt),
            "--force".into(),
        ],
    )?;
    let mut r = vec![
        "reconstruct".into(),
        s(&gt),
        "--novel-stamps-from".into(),
        s(&gt),
        "--out".into(),
        s(&rec),
        "--force".into(),
    ];
    if let Some(p) = &a.prompt {
        r.extend(["--prompt".into(), p.clone()]);
    }
    if a.refine {
        r.push("--refine".into());
    }
    step("reconstruct with the shipped model", &r)?;
    step(
        "evaluate",
        &[
            "eval".into(),
            "--pred".into(),
            s(&rec),
            "--gt".into(),
            s(&gt),
        ],
    )?;
    step(
        "compare with baselines",
        &[
            "benchmark".into(),
            "--pred".into(),
            s(&rec),
            "--gt".into(),
            s(&gt),
        ],
    )?;
    println!(
        "demo done in {:.1} s: {} (report.md, eval/, benchmark.md)",
        t0.elapsed().as_secs_f64(),
        rec.display()
    );
    Ok(())
}
