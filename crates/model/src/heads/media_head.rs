//! The media head of the Media-Aware Gaussian Predictor (paper: "the network maps the spatial
//! features into the governing parameters of the underwater image formation model"): a DPT
//! trunk on the shared tokens predicts per-pixel attenuation `beta_D` and backscatter `beta_B`
//! (softplus, per unit of the predicted depth: only `beta * D` is identifiable, see
//! `nemosplat-medium`), and an MLP on the last layer's camera token predicts the frame's veiling
//! light `B_inf` (sigmoid, in [0, 1]). The water mask constrains `B_inf` through `L_Binf` at
//! training time.

use crate::checkpoint::Vb;
use crate::nn::block::linear;
use crate::nn::ops::Mlp;
use crate::streamvggt::dpt::{DptHead, DptSpec};
use crate::Result;
use candle_core::Tensor;
use serde::{Deserialize, Serialize};

/// Sizes of the media head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MediaHeadConfig {
    pub features: usize,
    pub out_channels: [usize; 4],
    pub layer_idx: [usize; 4],
    pub head_features: usize,
}

/// The head's parameters.
#[derive(Clone, Debug)]
pub struct MediaHead {
    pub dpt: DptHead,
    pub binf: Mlp,
}

/// Per-frame media: `beta_d`, `beta_b: [BS, H, W, 3]`, `b_inf: [BS, 3]`.
#[derive(Clone, Debug)]
pub struct MediaOutput {
    pub beta_d: Tensor,
    pub beta_b: Tensor,
    pub b_inf: Tensor,
}

/// `log(1 + e^x)` composed from differentiable ops.
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    // log(1 + e^x) = max(x, 0) + log(1 + e^-|x|): stable and differentiable.
    Ok((x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?)
}

impl MediaHead {
    /// Loads `media_head.*` reading `dim_in`-wide tokens.
    pub fn load(vb: &Vb, dim_in: usize, cfg: &MediaHeadConfig, patch: usize) -> Result<Self> {
        let spec = DptSpec {
            features: cfg.features,
            out_channels: cfg.out_channels,
            layer_idx: cfg.layer_idx,
            head_features_1: cfg.features / 2,
            head_features_2: cfg.head_features,
            output_dim: 6,
            input_merger: false,
        };
        let hidden = dim_in / 4;
        Ok(MediaHead {
            dpt: DptHead::load_spec(&vb.pp("dpt"), dim_in, &spec, patch)?,
            binf: Mlp {
                fc1: linear(&vb.pp("binf").pp("fc1"), dim_in, hidden)?,
                fc2: linear(&vb.pp("binf").pp("fc2"), hidden, 3)?,
            },
        })
    }

    /// Media for tokens `[B, S, 5 + P, dim_in]` of images `H x W`.
    pub fn forward(
        &self,
        tokens: &[Tensor],
        start: usize,
        img_h: usize,
        img_w: usize,
    ) -> Result<MediaOutput> {
        let feats = self.dpt.features(tokens, start, img_h, img_w)?;
        let raw = self.dpt.fuse(&feats, img_h, img_w, None)?; // [BS, 6, H, W]
        let betas = softplus(&raw)?.permute((0, 2, 3, 1))?; // [BS, H, W, 6]
        let last = tokens
            .last()
            .ok_or_else(|| crate::ModelError::Invalid("no token layer".into()))?;
        let (b, s, _, d) = last.dims4()?;
        let cam = last.narrow(2, 0, 1)?.reshape((b * s, d))?;
        let b_inf = crate::nn::ops::sigmoid(&self.binf.forward(&cam)?)?;
        Ok(MediaOutput {
            beta_d: betas.narrow(3, 0, 3)?.contiguous()?,
            beta_b: betas.narrow(3, 3, 3)?.contiguous()?,
            b_inf,
        })
    }
}
