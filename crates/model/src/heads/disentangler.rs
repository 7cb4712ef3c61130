//! The Promptable Dynamic Disentangler (paper, Promptable Dynamic Disentangler): a DPT trunk on
//! the shared tokens gives a full-resolution feature map; a shallow 3-layer 3x3 CNN on the raw
//! image adds high-frequency cues residually; a small conv head predicts the dynamic probability
//! `M_dyn` and the water mask `M_wat`; an embedding head gives a per-pixel, L2-normalised
//! embedding compared with the prompt's text embedding (cosine `S_sem`).
//!
//! [`fuse_logits`] is the paper's confidence-aware fusion
//! `logit(P_final) = logit(P_dyn) + gamma (P_sem - tau_s)`, with `P_sem = (S_sem + 1) / 2`
//! (the cosine mapped to [0, 1]); without a prompt the output is `P_dyn` itself.

use crate::checkpoint::Vb;
use crate::streamvggt::dpt::{Conv, DptHead, DptSpec};
use crate::Result;
use candle_core::Tensor;
use serde::{Deserialize, Serialize};

/// Sizes of the disentangler.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DisentanglerConfig {
    pub features: usize,
    pub out_channels: [usize; 4],
    pub layer_idx: [usize; 4],
    /// Channels of the merged feature map.
    pub head_features: usize,
    /// Width of the per-pixel embedding (the text encoder's).
    pub embed_dim: usize,
}

/// The semantic fusion's constants.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FusionConfig {
    /// Semantic influence. 4: a perfectly matching prompt (P_sem = 1) moves the log-odds by
    /// +2 (p 0.5 -> 0.88), an opposite one by -2.
    pub gamma: f32,
    /// Semantic threshold: cosine 0 (unrelated) maps to P_sem = 0.5, the neutral point.
    pub tau_s: f32,
    /// The mask threshold `tau` on `P_final` (a pixel is dynamic at `P_final >= tau`): 0.5, the
    /// Bayes threshold of a calibrated probability, unless a trained model's `model.json`
    /// carries one chosen on validation sequences (its model card says which).
    #[serde(default = "default_tau")]
    pub tau: f32,
}

fn default_tau() -> f32 {
    0.5
}

impl Default for FusionConfig {
    fn default() -> Self {
        FusionConfig {
            gamma: 4.0,
            tau_s: 0.5,
            tau: default_tau(),
        }
    }
}

/// `logit(P_final) = logit(P_dyn) + gamma (P_sem - tau_s)`; `None` (no prompt) returns `P_dyn`
/// unchanged. Logits are taken of probabilities clamped to `[1e-7, 1 - 1e-7]`, so saturated
/// inputs give finite outputs.
pub fn fuse_logits(p_dyn: &[f32], p_sem: Option<&[f32]>, cfg: &FusionConfig) -> Vec<f32> {
    let Some(sem) = p_sem else {
        return p_dyn.to_vec();
    };
    p_dyn
        .iter()
        .zip(sem)
        .map(|(&p, &s)| {
            let p = p.clamp(1e-7, 1.0 - 1e-7);
            let l = (p / (1.0 - p)).ln() + cfg.gamma * (s - cfg.tau_s);
            1.0 / (1.0 + (-l).exp())
        })
        .collect()
}

/// The disentangler's parameters.
#[derive(Clone, Debug)]
pub struct Disentangler {
    pub dpt: DptHead,
    pub cnn: [Conv; 3],
    pub mask_a: Conv,
    pub mask_b: Conv,
    pub embed: Conv,
}

/// Per-frame outputs `[BS, H, W]` and `[BS, E, H, W]`.
#[derive(Clone, Debug)]
pub struct DisentanglerOutput {
    pub dynamic_prob: Tensor,
    pub water_prob: Tensor,
    /// L2-normalised per-pixel embeddings.
    pub embedding: Tensor,
}

impl Disentangler {
    /// Loads `disentangler.*` reading `dim_in`-wide tokens.
    pub fn load(vb: &Vb, dim_in: usize, cfg: &DisentanglerConfig, patch: usize) -> Result<Self> {
        let f = cfg.head_features;
        let spec = DptSpec {
            features: cfg.features,
            out_channels: cfg.out_channels,
            layer_idx: cfg.layer_idx,
            head_features_1: cfg.features / 2,
            head_features_2: f,
            output_dim: f,
            input_merger: false,
        };
        let c = vb.pp("cnn");
        let conv = |vb: &Vb, cin, cout, k, pad| Conv::load(vb, cin, cout, k, 1, pad, true);
        Ok(Disentangler {
            dpt: DptHead::load_spec(&vb.pp("dpt"), dim_in, &spec, patch)?,
            cnn: [
                conv(&c.pp(0), 3, f, 3, 1)?,
                conv(&c.pp(2), f, f, 3, 1)?,
                conv(&c.pp(4), f, f, 3, 1)?,
            ],
            mask_a: conv(&vb.pp("mask_head").pp(0), f, f, 3, 1)?,
            mask_b: conv(&vb.pp("mask_head").pp(2), f, 2, 1, 0)?,
            embed: conv(&vb.pp("embed_head"), f, cfg.embed_dim, 1, 0)?,
        })
    }

    /// Masks and embeddings for tokens `[B, S, 5 + P, dim_in]` and `images: [B, S, 3, H, W]`.
    pub fn forward(
        &self,
        tokens: &[Tensor],
        images: &Tensor,
        start: usize,
    ) -> Result<DisentanglerOutput> {
        let (b, s, _, hh, ww) = images.dims5()?;
        let flat = images.reshape((b * s, 3, hh, ww))?;
        let feats = self.dpt.features(tokens, start, hh, ww)?;
        let x = self.dpt.fuse(&feats, hh, ww, None)?;
        let mut c = flat;
        for (i, conv) in self.cnn.iter().enumerate() {
            c = conv.forward(&c)?;
            if i < 2 {
                c = c.relu()?;
            }
        }
        let x = (x + c)?;
        let logits = self.mask_b.forward(&self.mask_a.forward(&x)?.relu()?)?;
        let dynamic_prob = crate::nn::ops::sigmoid(&logits.narrow(1, 0, 1)?.squeeze(1)?)?;
        let water_prob = crate::nn::ops::sigmoid(&logits.narrow(1, 1, 1)?.squeeze(1)?)?;
        let e = self.embed.forward(&x)?;
        let norm = (e.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?;
        Ok(DisentanglerOutput {
            dynamic_prob,
            water_prob,
            embedding: e.broadcast_div(&norm)?,
        })
    }

    /// `P_sem = (cos + 1) / 2` of every pixel embedding `[BS, E, H, W]` with the unit text
    /// embedding `[E]`: `[BS, H, W]`.
    pub fn semantic(&self, embedding: &Tensor, text: &Tensor) -> Result<Tensor> {
        let e = embedding.dim(1)?;
        let t = text.reshape((1, e, 1, 1))?;
        let cos = embedding.broadcast_mul(&t)?.sum(1)?;
        Ok(((cos + 1.0)? * 0.5)?)
    }
}

/// The water loss's boundary-proximity weight `W_bound` (paper, Promptable Dynamic
/// Disentangler: "penalize predictions near image edges"): `1 + lambda exp(-d / sigma)` with `d`
/// the distance in pixels from the pixel centre to the nearest image border and
/// `sigma = sigma_frac * min(H, W)`. Open water touches the frame's border, where the DPT
/// features see the least context; the weight puts the loss there. `[H, W]`.
pub fn boundary_weight(height: usize, width: usize, lambda: f32, sigma_frac: f32) -> Vec<f32> {
    let sigma = (sigma_frac * height.min(width) as f32).max(1e-3);
    let mut w = Vec::with_capacity(height * width);
    for y in 0..height {
        for x in 0..width {
            let d = (x as f32 + 0.5)
                .min(width as f32 - x as f32 - 0.5)
                .min(y as f32 + 0.5)
                .min(height as f32 - y as f32 - 0.5);
            w.push(1.0 + lambda * (-d / sigma).exp());
        }
    }
    w
}
