//! `nemosplat quality IMAGE...`: the no-reference underwater scores UCIQE and UIQM per image, the
//! numbers people report for real footage where no clean ground truth exists.
//!
//! JPEGs are decoded with the `image` crate, whose decoder differs slightly from libjpeg-turbo
//! (UCIQE moves by up to 1e-3 and UIQM by up to 0.03 on the FUnIE-GAN test images); PNGs are exact.

use anyhow::{Context, Result};
use clap::Args;
use nemosplat_eval::quality::{uciqe, uiqm};
use std::path::PathBuf;

/// Arguments of `nemosplat quality`.
#[derive(Debug, Args)]
pub struct QualityArgs {
    /// Images to score (PNG or JPEG).
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, serde::Serialize)]
struct Row {
    image: String,
    width: usize,
    height: usize,
    uciqe: f64,
    uiqm: f64,
    uicm: f64,
    uism: f64,
    uiconm: f64,
}

/// Runs `nemosplat quality`.
pub fn run(a: &QualityArgs) -> Result<()> {
    let mut rows = Vec::new();
    for p in &a.images {
        // The format from the content: data sets hold JPEGs named `.png`.
        let (w, h, rgb) = nemosplat_data::io::read_rgb8(p)?;
        let u = uciqe(&rgb, w, h).with_context(|| p.display().to_string())?;
        let q = uiqm(&rgb, w, h).with_context(|| p.display().to_string())?;
        rows.push(Row {
            image: p.display().to_string(),
            width: w,
            height: h,
            uciqe: u.uciqe,
            uiqm: q.uiqm,
            uicm: q.uicm,
            uism: q.uism,
            uiconm: q.uiconm,
        });
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!("| image | size | UCIQE | UIQM | UICM | UISM | UIConM |");
        println!("|---|---|---:|---:|---:|---:|---:|");
        for r in &rows {
            println!(
                "| {} | {}x{} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} |",
                r.image, r.width, r.height, r.uciqe, r.uiqm, r.uicm, r.uism, r.uiconm
            );
        }
    }
    Ok(())
}
