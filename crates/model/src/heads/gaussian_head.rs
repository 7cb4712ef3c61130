//! The Gaussian head of the Media-Aware Gaussian Predictor (paper: "following the Gaussian head
//! design of AnySplat"; AnySplat `VGGT_DPT_GS_Head`, `shared/fixtures/anysplat/README.md`): the
//! DPT trunk of the depth head, then `relu(conv7x7(image))` added after the final upsample
//! (the raw [0, 1] image, not normalised), and 84 raw channels per pixel for SH degree 4:
//! `[opacity logit, 3 scale, 4 rotation xyzw, 75 SH channel-major, fusion confidence]`.
//! Activation, unprojection and voxel fusion are in `nemosplat-scene`.

use crate::checkpoint::Vb;
use crate::streamvggt::dpt::{DptHead, DptSpec};
use crate::{ModelError, Result};
use candle_core::Tensor;
use nemosplat_splat::ShapeError;
use serde::{Deserialize, Serialize};

/// Sizes of the head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GaussianHeadConfig {
    pub features: usize,
    pub out_channels: [usize; 4],
    pub layer_idx: [usize; 4],
    pub head_features_1: usize,
    pub head_features_2: usize,
    pub sh_degree: usize,
}

impl GaussianHeadConfig {
    /// AnySplat's head (`features = 256`, 128-wide output convs, SH degree 4).
    pub fn anysplat() -> Self {
        GaussianHeadConfig {
            features: 256,
            out_channels: [256, 512, 1024, 1024],
            layer_idx: [4, 11, 17, 23],
            head_features_1: 128,
            head_features_2: 128,
            sh_degree: 4,
        }
    }

    /// Raw channels per pixel: opacity, scale (3), rotation (4), SH (3 (d+1)^2), confidence.
    pub fn output_dim(&self) -> usize {
        1 + 7 + 3 * (self.sh_degree + 1) * (self.sh_degree + 1) + 1
    }
}

/// The head.
#[derive(Clone, Debug)]
pub struct GaussianHead {
    pub dpt: DptHead,
    pub config: GaussianHeadConfig,
}

impl GaussianHead {
    /// Loads `gaussian_param_head.*` (AnySplat: `encoder.gaussian_param_head.*`) reading
    /// `dim_in`-wide aggregator tokens.
    pub fn load(vb: &Vb, dim_in: usize, cfg: &GaussianHeadConfig, patch: usize) -> Result<Self> {
        let spec = DptSpec {
            features: cfg.features,
            out_channels: cfg.out_channels,
            layer_idx: cfg.layer_idx,
            head_features_1: cfg.head_features_1,
            head_features_2: cfg.head_features_2,
            output_dim: cfg.output_dim(),
            input_merger: true,
        };
        Ok(GaussianHead {
            dpt: DptHead::load_spec(vb, dim_in, &spec, patch)?,
            config: cfg.clone(),
        })
    }

    /// Raw channels `[B, S, C, H, W]` for tokens `[B, S, 5 + P, dim_in]` (the aggregator's full
    /// layer list) and `images: [B, S, 3, H, W]` in [0, 1].
    pub fn forward(&self, tokens: &[Tensor], images: &Tensor, start: usize) -> Result<Tensor> {
        let (b, s, ch, hh, ww) = images.dims5()?;
        if ch != 3 {
            return Err(ModelError::from(ShapeError::new(
                "images",
                "[B, S, 3, H, W]",
                format!("{:?}", images.dims()),
            )));
        }
        let feats = self.dpt.features(tokens, start, hh, ww)?;
        let flat = images.reshape((b * s, 3, hh, ww))?;
        let raw = self.dpt.fuse(&feats, hh, ww, Some(&flat))?;
        let (_, c, h, w) = raw.dims4()?;
        Ok(raw.reshape((b, s, c, h, w))?)
    }
}
