//! all-MiniLM-L6-v2 as sentence-transformers runs it: WordPiece, `[CLS] ... [SEP]`, post-LN BERT
//! encoder (eps 1e-12, erf GELU), mean pooling, L2 normalisation.

use super::{TextEncoder, WordPiece};
use crate::checkpoint::{Checkpoint, Vb};
use crate::nn::block::{layer_norm, linear};
use crate::nn::ops::{sdpa, LayerNorm, Linear};
use crate::{ModelError, Result};
use candle_core::{DType, Device, Tensor};
use std::path::Path;

struct BertLayer {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    ln1: LayerNorm,
    up: Linear,
    down: Linear,
    ln2: LayerNorm,
}

/// all-MiniLM-L6-v2 (or any BERT sentence encoder with mean pooling).
pub struct MiniLm {
    tok: WordPiece,
    word: Tensor,
    pos: Tensor,
    typ: Tensor,
    ln: LayerNorm,
    layers: Vec<BertLayer>,
    heads: usize,
    dim: usize,
}

impl std::fmt::Debug for MiniLm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "MiniLm({} layers, {} wide)", self.layers.len(), self.dim)
    }
}

impl MiniLm {
    /// Loads `model.safetensors`, `config.json` and `vocab.txt` from `dir`.
    pub fn load(dir: &Path) -> Result<Self> {
        let cfg_path = dir.join("config.json");
        let cfg: serde_json::Value = std::fs::read_to_string(&cfg_path)
            .map_err(|e| e.to_string())
            .and_then(|t| serde_json::from_str(&t).map_err(|e| e.to_string()))
            .map_err(|msg| ModelError::Checkpoint {
                path: cfg_path.display().to_string(),
                msg,
            })?;
        let get = |k: &str| {
            cfg[k]
                .as_u64()
                .map(|v| v as usize)
                .ok_or_else(|| ModelError::Checkpoint {
                    path: cfg_path.display().to_string(),
                    msg: format!("no `{k}`"),
                })
        };
        let (d, heads, n_layers, inter, vocab, max_pos) = (
            get("hidden_size")?,
            get("num_attention_heads")?,
            get("num_hidden_layers")?,
            get("intermediate_size")?,
            get("vocab_size")?,
            get("max_position_embeddings")?,
        );
        let eps = cfg["layer_norm_eps"].as_f64().unwrap_or(1e-12);
        let ck =
            Checkpoint::from_safetensors(&dir.join("model.safetensors"), DType::F32, &Device::Cpu)?;
        let vb = Vb::new(&ck);
        let e = vb.pp("embeddings");
        let mut layers = Vec::with_capacity(n_layers);
        for i in 0..n_layers {
            let l = vb.pp("encoder").pp("layer").pp(i);
            let a = l.pp("attention");
            layers.push(BertLayer {
                q: linear(&a.pp("self").pp("query"), d, d)?,
                k: linear(&a.pp("self").pp("key"), d, d)?,
                v: linear(&a.pp("self").pp("value"), d, d)?,
                o: linear(&a.pp("output").pp("dense"), d, d)?,
                ln1: layer_norm(&a.pp("output").pp("LayerNorm"), d, eps)?,
                up: linear(&l.pp("intermediate").pp("dense"), d, inter)?,
                down: linear(&l.pp("output").pp("dense"), inter, d)?,
                ln2: layer_norm(&l.pp("output").pp("LayerNorm"), d, eps)?,
            });
        }
        let m = MiniLm {
            tok: WordPiece::load(&dir.join("vocab.txt"))?,
            word: e.pp("word_embeddings").get("weight", &[vocab, d])?,
            pos: e.pp("position_embeddings").get("weight", &[max_pos, d])?,
            typ: e.pp("token_type_embeddings").get("weight", &[2, d])?,
            ln: layer_norm(&e.pp("LayerNorm"), d, eps)?,
            layers,
            heads,
            dim: d,
        };
        ck.finish(&["embeddings.position_ids", "pooler."])?;
        Ok(m)
    }

    /// Where `scripts/fetch_minilm.sh` puts the files: `$NEMOSPLAT_MINILM_DIR`, else
    /// `$HOME/.cache/nemosplat/minilm` (`/tmp/...` without HOME).
    pub fn default_dir() -> std::path::PathBuf {
        match std::env::var_os("NEMOSPLAT_MINILM_DIR") {
            Some(p) => p.into(),
            None => {
                std::path::PathBuf::from(std::env::var_os("HOME").unwrap_or_else(|| "/tmp".into()))
                    .join(".cache/nemosplat/minilm")
            }
        }
    }
}

impl TextEncoder for MiniLm {
    fn dim(&self) -> usize {
        self.dim
    }

    fn encode(&self, text: &str) -> Result<Vec<f32>> {
        let max = self.pos.dim(0)?;
        let ids = self.tok.encode(text, max);
        let n = ids.len();
        let idx = Tensor::from_vec(ids, n, &Device::Cpu)?;
        let x = (self.word.index_select(&idx, 0)? + self.pos.narrow(0, 0, n)?)?;
        let x = x.broadcast_add(&self.typ.narrow(0, 0, 1)?)?;
        let mut x = self.ln.forward(&x)?.unsqueeze(0)?; // [1, n, d]
        let hd = self.dim / self.heads;
        let split = |t: Tensor| -> Result<Tensor> {
            Ok(t.reshape((1, n, self.heads, hd))?.transpose(1, 2)?)
        };
        for l in &self.layers {
            let q = split(l.q.forward(&x)?)?;
            let k = split(l.k.forward(&x)?)?;
            let v = split(l.v.forward(&x)?)?;
            let a = sdpa(&q, &k, &v, None)?
                .transpose(1, 2)?
                .reshape((1, n, self.dim))?;
            x = l.ln1.forward(&(l.o.forward(&a)? + &x)?)?;
            let h = l.down.forward(&l.up.forward(&x)?.gelu_erf()?)?;
            x = l.ln2.forward(&(h + &x)?)?;
        }
        let mean = x.mean(1)?.squeeze(0)?;
        let norm = mean
            .sqr()?
            .sum_all()?
            .sqrt()?
            .to_scalar::<f32>()?
            .max(1e-12);
        let v: Vec<f32> = mean.to_vec1()?;
        Ok(v.iter().map(|x| x / norm).collect())
    }
}
