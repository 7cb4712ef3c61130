//! `nemosplat synth`: write a synthetic underwater sequence with full ground truth
//! (`nemosplat_data::synth`, docs/DATASET.md).

use anyhow::{Context, Result};
use clap::Args;
use nemosplat_data::{synthesise, Overwrite, Preset, SynthConfig};
use std::path::PathBuf;

/// Arguments of `nemosplat synth`.
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Environment: boulder (clear coastal shore), coral (green turbid reef, fast orbit) or
    /// deepsea (dark sea floor, panning).
    #[arg(long, value_parser = parse_preset)]
    pub preset: Preset,
    /// Number of training frames.
    #[arg(long, default_value_t = 48)]
    pub frames: usize,
    /// Image size WIDTHxHEIGHT.
    #[arg(long, default_value = "320x240", value_parser = parse_size)]
    pub size: (usize, usize),
    /// Seed of the scene, the animals and their motion.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Frame rate (timestamps are frame / fps).
    #[arg(long, default_value_t = 10.0)]
    pub fps: f64,
    /// A held-out view half-way after every N-th frame (0: none).
    #[arg(long, default_value_t = 4)]
    pub heldout_every: usize,
    /// Output sequence folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Replace OUT if it exists (only once the new sequence is complete).
    #[arg(long)]
    pub force: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

fn parse_preset(s: &str) -> std::result::Result<Preset, String> {
    s.parse()
        .map_err(|e: nemosplat_data::DataError| e.to_string())
}

/// Parses `WIDTHxHEIGHT`.
pub fn parse_size(s: &str) -> std::result::Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{s:?}: expected WIDTHxHEIGHT"))?;
    let p = |v: &str| {
        v.trim()
            .parse::<usize>()
            .map_err(|_| format!("{s:?}: expected WIDTHxHEIGHT"))
    };
    Ok((p(w)?, p(h)?))
}

/// Runs `nemosplat synth`.
pub fn run(a: &SynthArgs) -> Result<()> {
    let config = SynthConfig {
        preset: a.preset,
        frames: a.frames,
        width: a.size.0,
        height: a.size.1,
        seed: a.seed,
        fps: a.fps,
        heldout_every: a.heldout_every,
    };
    let overwrite = if a.force {
        Overwrite::Replace
    } else {
        Overwrite::Refuse
    };
    let bar = crate::progress::bar("synth");
    let report = synthesise(&config, &a.out, overwrite, |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })
    .with_context(|| format!("synthesising {}", a.out.display()))?;
    bar.finish_and_clear();
    tracing::info!(?report, "synthesised");
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{}: {} frames + {} held-out views at {}x{}, {} static Gaussians",
            a.out.display(),
            report.frames,
            report.heldout,
            config.width,
            config.height,
            report.static_gaussians
        );
        println!(
            "time: {:.2} s (scene {:.2} s, render {:.2} s, write {:.2} s)",
            report.total_s, report.build_s, report.render_s, report.write_s
        );
        println!(
            "restoration with the true medium: {:.2} dB from the 8-bit files, {:.2} dB in float, on {:.1} % of pixels (transmission above the clamp)",
            nemosplat_eval::image::psnr_of_se(report.restore_se_8bit),
            nemosplat_eval::image::psnr_of_se(report.restore_se_float),
            100.0 * report.restore_coverage
        );
        println!(
            "dynamic pixels {:.2} %, open water {:.2} %",
            100.0 * report.dynamic_fraction,
            100.0 * report.water_fraction
        );
    }
    Ok(())
}
