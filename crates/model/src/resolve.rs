//! Which network a reconstruction runs and how it is built: a configuration name (`tiny`,
//! `small`, `full`: seeded random weights, to exercise the pipeline) or a checkpoint with its
//! `model.json` beside it (else the named configuration), and the prompt's text encoder
//! (MiniLM by default, CLIP's text tower from a folder), whose width the disentangler follows.

use crate::net::{NemoSplatConfig, NemoSplatNet};
use crate::text::{ClipText, MiniLm, TextEncoder};
use crate::{Checkpoint, ModelError, RandomInit, Result};
use candle_core::{DType, Device, Tensor};
use std::path::{Path, PathBuf};

/// What a run asks for.
#[derive(Clone, Debug)]
pub struct ModelRequest<'a> {
    /// A checkpoint path or a configuration name.
    pub model: &'a str,
    /// The configuration of a checkpoint that has no `model.json` beside it.
    pub config: &'a str,
    /// The text prompt, if any.
    pub prompt: Option<&'a str>,
    /// CLIP's text tower folder instead of MiniLM.
    pub clip: Option<&'a Path>,
}

/// The network, its configuration, where that came from, and the prompt's unit embedding.
#[derive(Debug)]
pub struct Resolved {
    pub net: NemoSplatNet,
    pub config: NemoSplatConfig,
    /// The `model.json` the configuration was read from, if any.
    pub config_file: Option<PathBuf>,
    /// Whether the weights are seeded random ones (a configuration name was given).
    pub random_weights: bool,
    /// `[D]` the prompt's embedding.
    pub text: Option<Tensor>,
}

fn invalid(msg: String) -> ModelError {
    ModelError::Invalid(msg)
}

/// The configuration of `req`: the checkpoint's `model.json`, else the named preset.
fn configuration(
    req: &ModelRequest<'_>,
) -> Result<(NemoSplatConfig, Option<PathBuf>, Option<PathBuf>)> {
    let (name, path) = match NemoSplatConfig::preset(req.model) {
        Some(_) => (req.model.to_string(), None),
        None => (req.config.to_string(), Some(PathBuf::from(req.model))),
    };
    let beside = path.as_ref().map(|p| Checkpoint::config_beside(p));
    let cfg = match beside.as_ref().filter(|j| j.is_file()) {
        Some(j) => {
            let text = std::fs::read_to_string(j)
                .map_err(|e| invalid(format!("reading {}: {e}", j.display())))?;
            serde_json::from_str::<NemoSplatConfig>(&text).map_err(|e| {
                invalid(format!(
                    "{}: not a NemoSplat configuration: {e}",
                    j.display()
                ))
            })?
        }
        None => NemoSplatConfig::preset(&name).ok_or_else(|| {
            invalid(format!(
                "unknown configuration {name:?} (tiny, small, full)"
            ))
        })?,
    };
    Ok((cfg, path, beside.filter(|j| j.is_file())))
}

/// The prompt's encoder, when there is a prompt.
fn encoder(req: &ModelRequest<'_>) -> Result<Option<Box<dyn TextEncoder>>> {
    Ok(match (req.prompt, req.clip) {
        (None, _) => None,
        (Some(_), Some(dir)) => Some(Box::new(ClipText::load(dir).map_err(|e| {
            invalid(format!(
                "loading CLIP's text tower from {}: {e}",
                dir.display()
            ))
        })?)),
        (Some(_), None) => {
            let dir = MiniLm::default_dir();
            Some(Box::new(MiniLm::load(&dir).map_err(|e| {
                invalid(format!(
                    "loading the MiniLM text encoder from {} (run scripts/fetch_minilm.sh): {e}",
                    dir.display()
                ))
            })?))
        }
    })
}

/// Builds the network `req` names.
pub fn resolve(req: &ModelRequest<'_>) -> Result<Resolved> {
    let (mut config, path, config_file) = configuration(req)?;
    let enc = encoder(req)?;
    if let Some(e) = &enc {
        // The embedding width follows the encoder.
        config.disentangler.embed_dim = e.dim();
    }
    let net = match &path {
        None => {
            let src = RandomInit {
                seed: 7,
                dtype: DType::F32,
                device: Device::Cpu,
            };
            NemoSplatNet::from_source(&src, &config)?
        }
        Some(p) => {
            let ck = Checkpoint::from_safetensors(p, DType::F32, &Device::Cpu)?;
            let net = NemoSplatNet::from_source(&ck, &config)?;
            ck.finish(&crate::streamvggt::geometry::IGNORED_PREFIXES)?;
            net
        }
    };
    let text = match (req.prompt, &enc) {
        (Some(p), Some(e)) => Some(Tensor::from_vec(e.encode(p)?, e.dim(), &Device::Cpu)?),
        _ => None,
    };
    Ok(Resolved {
        net,
        config,
        config_file,
        random_weights: path.is_none(),
        text,
    })
}
