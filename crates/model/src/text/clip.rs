//! CLIP's text tower (Hugging Face `CLIPModel` names), pooled at the end-of-text token.

use super::{ClipTokenizer, TextEncoder};
use crate::checkpoint::{Checkpoint, Vb};
use crate::nn::block::{layer_norm, linear};
use crate::nn::ops::{sdpa, LayerNorm, Linear};
use crate::{ModelError, Result};
use candle_core::{DType, Device, Tensor};
use std::path::Path;

struct ClipLayer {
    ln1: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

/// CLIP's text tower (Hugging Face `CLIPModel` names: `text_model.*`, `text_projection`):
/// pre-LN causal transformer with quick-GELU, the final LayerNorm at the end-of-text token, the
/// projection, L2 normalisation. Loads a folder with `model.safetensors`, `config.json`
/// (`text_config`) and the tokenizer files.
pub struct ClipText {
    tok: ClipTokenizer,
    token: Tensor,
    pos: Tensor,
    layers: Vec<ClipLayer>,
    final_ln: LayerNorm,
    proj: Linear,
    heads: usize,
    width: usize,
    dim: usize,
}

impl std::fmt::Debug for ClipText {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "ClipText({} layers, {} wide, {}-d)",
            self.layers.len(),
            self.width,
            self.dim
        )
    }
}

impl ClipText {
    /// Loads the text tower from `dir` (the vision tower's keys are ignored).
    pub fn load(dir: &Path) -> Result<Self> {
        let cp = dir.join("config.json");
        let cfg: serde_json::Value = std::fs::read_to_string(&cp)
            .map_err(|e| e.to_string())
            .and_then(|t| serde_json::from_str(&t).map_err(|e| e.to_string()))
            .map_err(|msg| ModelError::Checkpoint {
                path: cp.display().to_string(),
                msg,
            })?;
        let tc = cfg.get("text_config").unwrap_or(&cfg);
        let g = |k: &str, d: usize| tc[k].as_u64().map_or(d, |v| v as usize);
        let (width, heads, n, inter, vocab, max_pos) = (
            g("hidden_size", 512),
            g("num_attention_heads", 8),
            g("num_hidden_layers", 12),
            g("intermediate_size", 2048),
            g("vocab_size", 49408),
            g("max_position_embeddings", 77),
        );
        let dim = cfg["projection_dim"].as_u64().map_or(512, |v| v as usize);
        let eps = tc["layer_norm_eps"].as_f64().unwrap_or(1e-5);
        let ck =
            Checkpoint::from_safetensors(&dir.join("model.safetensors"), DType::F32, &Device::Cpu)?;
        let vb = Vb::new(&ck);
        let t = vb.pp("text_model");
        let mut layers = Vec::with_capacity(n);
        for i in 0..n {
            let l = t.pp("encoder").pp("layers").pp(i);
            let a = l.pp("self_attn");
            layers.push(ClipLayer {
                ln1: layer_norm(&l.pp("layer_norm1"), width, eps)?,
                q: linear(&a.pp("q_proj"), width, width)?,
                k: linear(&a.pp("k_proj"), width, width)?,
                v: linear(&a.pp("v_proj"), width, width)?,
                o: linear(&a.pp("out_proj"), width, width)?,
                ln2: layer_norm(&l.pp("layer_norm2"), width, eps)?,
                fc1: linear(&l.pp("mlp").pp("fc1"), width, inter)?,
                fc2: linear(&l.pp("mlp").pp("fc2"), inter, width)?,
            });
        }
        let m = ClipText {
            tok: ClipTokenizer::load(dir)?,
            token: t
                .pp("embeddings")
                .pp("token_embedding")
                .get("weight", &[vocab, width])?,
            pos: t
                .pp("embeddings")
                .pp("position_embedding")
                .get("weight", &[max_pos, width])?,
            layers,
            final_ln: layer_norm(&t.pp("final_layer_norm"), width, eps)?,
            proj: Linear::new(vb.pp("text_projection").get("weight", &[dim, width])?, None)?,
            heads,
            width,
            dim,
        };
        ck.finish(&[
            "vision_model.",
            "visual_projection.",
            "logit_scale",
            "text_model.embeddings.position_ids",
        ])?;
        Ok(m)
    }
}

impl TextEncoder for ClipText {
    fn dim(&self) -> usize {
        self.dim
    }

    fn encode(&self, text: &str) -> Result<Vec<f32>> {
        let ids = self.tok.encode(text, self.pos.dim(0)?);
        let n = ids.len();
        let eot = ids.iter().position(|&i| i == self.tok.eot).unwrap_or(n - 1);
        let idx = Tensor::from_vec(ids, n, &Device::Cpu)?;
        let mut x =
            (self.token.index_select(&idx, 0)? + self.pos.narrow(0, 0, n)?)?.unsqueeze(0)?;
        let mask = crate::nn::ops::block_causal_mask(n, 1, DType::F32, &Device::Cpu)?;
        let hd = self.width / self.heads;
        let split = |t: Tensor| -> Result<Tensor> {
            Ok(t.reshape((1, n, self.heads, hd))?.transpose(1, 2)?)
        };
        for l in &self.layers {
            let h = l.ln1.forward(&x)?;
            let a = sdpa(
                &split(l.q.forward(&h)?)?,
                &split(l.k.forward(&h)?)?,
                &split(l.v.forward(&h)?)?,
                Some(&mask),
            )?;
            x = (x + l
                .o
                .forward(&a.transpose(1, 2)?.reshape((1, n, self.width))?)?)?;
            let h = l.fc1.forward(&l.ln2.forward(&x)?)?;
            let h = (&h * crate::nn::ops::sigmoid(&(&h * 1.702)?)?)?; // quick GELU
            x = (x + l.fc2.forward(&h)?)?;
        }
        let pooled = self.final_ln.forward(&x.narrow(1, eot, 1)?.squeeze(1)?)?;
        let e: Vec<f32> = self.proj.forward(&pooled)?.squeeze(0)?.to_vec1()?;
        let norm = e.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        Ok(e.iter().map(|v| v / norm).collect())
    }
}
