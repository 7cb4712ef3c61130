//! `nemosplat refine RECON_DIR --out DIR`: the test-time refinement of a reconstruction that
//! `reconstruct` wrote, on the footage it was made from (its provenance), by the same code path
//! as `reconstruct --refine` (`nemosplat_pipeline::refinement`).

use crate::reconstruct_cmd::{
    read_recorded, refine_and_score, refine_config, write_with_progress, RefineFlags,
};
use anyhow::{bail, Context, Result};
use clap::Args;
use nemosplat_data::Overwrite;
use nemosplat_pipeline::refinement::Holdout;
use std::path::PathBuf;

/// Arguments of `nemosplat refine`.
#[derive(Debug, Args)]
pub struct RefineArgs {
    /// A folder `nemosplat reconstruct` wrote (network mode).
    pub recon: PathBuf,
    /// Where the refined reconstruction goes.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub refinement: RefineFlags,
    /// Replace OUT if it exists (only once the new reconstruction is complete).
    #[arg(long)]
    pub force: bool,
}

/// Runs `nemosplat refine`.
pub fn run(a: &RefineArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    let steal = nemosplat_splat::simd::StealMeter::start();
    let rcfg = refine_config(&a.refinement)?;
    rcfg.check()?;
    let holdout = a.refinement.holdout_every.map(Holdout::new).transpose()?;
    let loaded = nemosplat_pipeline::load::load(&a.recon)
        .with_context(|| format!("reading the reconstruction {}", a.recon.display()))?;
    if holdout.map(|h| h.every) != loaded.holdout_every {
        bail!(
            "{}: made with --holdout-every {:?}, refined with {:?}: held-out frames must be held out from the start (their Gaussians are in the scene otherwise); pass the same value",
            a.recon.display(),
            loaded.holdout_every,
            holdout.map(|h| h.every)
        );
    }
    if !a.force && a.out.exists() {
        bail!("{} exists (pass --force to replace it)", a.out.display());
    }
    let input = nemosplat_data::Input::open(&loaded.input).with_context(|| {
        format!(
            "reading the footage {} (from the provenance)",
            loaded.input.display()
        )
    })?;
    let stride = loaded.rec.provenance["config"]["stride"]
        .as_u64()
        .unwrap_or(1) as usize;
    let max_frames = loaded.rec.provenance["config"]["max_frames"]
        .as_u64()
        .map(|m| m as usize);
    let recorded = read_recorded(&input, nemosplat_data::FrameSelect { stride, max_frames })?;
    let (w, h) = (loaded.rec.width, loaded.rec.height);
    if recorded.len() != loaded.rec.frames.len() || recorded.iter().any(|r| r.len() != 3 * w * h) {
        bail!(
            "{}: {} frames of the footage for {} reconstructed frames of {w}x{h}",
            loaded.input.display(),
            recorded.len(),
            loaded.rec.frames.len()
        );
    }
    let mut rec = loaded.rec;
    refine_and_score(true, holdout, &rcfg, &recorded, &mut rec)?;
    if !loaded.novel_stamps.is_empty() {
        // The novel views again, between the refined cameras.
        rec.novel_views = nemosplat_pipeline::outputs::novel_views_at(&rec, &loaded.novel_stamps);
    }
    let overwrite = if a.force {
        Overwrite::Replace
    } else {
        Overwrite::Refuse
    };
    rec.started = t0;
    let summary = write_with_progress(&rec, &a.out, overwrite)?;
    println!(
        "{}: {} frames, {} static Gaussians, refined in {:.1} s, {}",
        a.out.display(),
        rec.frames.len(),
        summary.static_gaussians,
        t0.elapsed().as_secs_f64(),
        steal.short()
    );
    Ok(())
}
