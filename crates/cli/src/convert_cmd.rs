//! `nemosplat convert IN.pth OUT.safetensors`: a PyTorch checkpoint (StreamVGGT's
//! `checkpoints.pth`) to safetensors with the same key names, read without Python. The point and
//! track heads are dropped unless `--keep-all`; `--dtype` stores f32, f16 or bf16.

use anyhow::{bail, Context, Result};
use candle_core::DType;
use clap::{Args, ValueEnum};
use nemosplat_model::checkpoint::read_pth;
use nemosplat_model::streamvggt::geometry::IGNORED_PREFIXES;
use std::collections::HashMap;
use std::path::PathBuf;

/// Stored precision.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum StoreDtype {
    /// As in the input.
    Keep,
    F32,
    F16,
    Bf16,
}

/// Arguments of `nemosplat convert`.
#[derive(Debug, Args)]
pub struct ConvertArgs {
    /// PyTorch checkpoint (`torch.save` zip), or a scene (`.ply`, `.splat`, `.spz`).
    pub input: PathBuf,
    /// Output safetensors, or for a scene another scene format (by its extension).
    pub output: PathBuf,
    #[arg(long, value_enum, default_value_t = StoreDtype::Keep)]
    pub dtype: StoreDtype,
    /// Keep the point and track heads.
    #[arg(long)]
    pub keep_all: bool,
}

/// Runs `nemosplat convert`.
pub fn run(a: &ConvertArgs) -> Result<()> {
    if a.output.exists() && a.output == a.input {
        bail!("{}: output would overwrite the input", a.output.display());
    }
    if nemosplat_splat::SceneFormat::of(&a.input).is_some() {
        return convert_scene(a);
    }
    let tensors = read_pth(&a.input)?;
    let total = tensors.len();
    let mut kept: HashMap<String, candle_core::Tensor> = HashMap::new();
    let mut dropped = 0;
    for (k, t) in tensors {
        if !a.keep_all && IGNORED_PREFIXES.iter().any(|p| k.starts_with(p)) {
            dropped += 1;
            continue;
        }
        let t = match a.dtype {
            StoreDtype::Keep => t,
            StoreDtype::F32 => t.to_dtype(DType::F32)?,
            StoreDtype::F16 => t.to_dtype(DType::F16)?,
            StoreDtype::Bf16 => t.to_dtype(DType::BF16)?,
        };
        kept.insert(k, t);
    }
    let dir = match a.output.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        a.output
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        std::process::id()
    ));
    candle_core::safetensors::save(&kept, &tmp)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, &a.output).with_context(|| format!("writing {}", a.output.display()))?;
    println!(
        "{}: {} tensors ({} of {total} kept, {dropped} point/track-head tensors dropped)",
        a.output.display(),
        kept.len(),
        kept.len()
    );
    Ok(())
}

/// A scene from one format to another, told by the extensions.
fn convert_scene(a: &ConvertArgs) -> Result<()> {
    if nemosplat_splat::SceneFormat::of(&a.output).is_none() {
        bail!(
            "{}: a scene converts to .ply, .splat or .spz",
            a.output.display()
        );
    }
    let g = nemosplat_splat::read_scene(&a.input)?;
    nemosplat_splat::write_scene(&a.output, &g)?;
    let size = std::fs::metadata(&a.output).map(|m| m.len()).unwrap_or(0);
    println!(
        "{} Gaussians (SH degree {}) written to {} ({size} bytes)",
        g.len(),
        g.sh_degree,
        a.output.display()
    );
    Ok(())
}
