//! The whole NemoSplat network (paper, Fig. 2): the geometry estimator's shared tokens feed the
//! Gaussian head, the disentangler and the media head. One frame at a time through the
//! streaming aggregator ([`NemoSplatNet::step`]), so memory stays bounded on long videos.
//!
//! Checkpoint layout: the geometry estimator under its StreamVGGT names (`aggregator.`,
//! `camera_head.`, `depth_head.`), then `gaussian_param_head.` (AnySplat's head, whose
//! checkpoint names it `encoder.gaussian_param_head.`), `disentangler.` and `media_head.`.

use crate::checkpoint::{Source, Vb};
use crate::heads::disentangler::{Disentangler, DisentanglerConfig, FusionConfig};
use crate::heads::gaussian_head::{GaussianHead, GaussianHeadConfig};
use crate::heads::media_head::{MediaHead, MediaHeadConfig};
use crate::streamvggt::aggregator::CachePolicy;
use crate::streamvggt::camera_head::CameraStream;
use crate::streamvggt::config::GeometryConfig;
use crate::streamvggt::geometry::{GeometryNet, GeometryStream};
use crate::{ModelError, Result};
use candle_core::Tensor;
use serde::{Deserialize, Serialize};

/// How the network accounts for the water.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WaterModel {
    /// The paper's model: a media head predicts `beta_D`, `beta_B`, `B_inf`; the Gaussians
    /// hold the water-free scene `J` and the formation model adds the water.
    #[default]
    Physical,
    /// The paper's ablation "w/o media head": no media head; the water is baked into the
    /// Gaussians' colours, which then render `I_obs` directly (the reported medium is clear
    /// water, so the "restored" `J` is the render itself).
    Baked,
}

/// A named configuration of the whole network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NemoSplatConfig {
    pub name: String,
    pub geometry: GeometryConfig,
    pub gaussian_head: GaussianHeadConfig,
    pub disentangler: DisentanglerConfig,
    pub media: MediaHeadConfig,
    pub fusion: FusionConfig,
    /// Absent in configurations written before the ablation existed: the physical model.
    #[serde(default)]
    pub water: WaterModel,
}

impl NemoSplatConfig {
    /// `tiny`, `small` or `full`.
    pub fn preset(name: &str) -> Option<Self> {
        let geometry = GeometryConfig::preset(name)?;
        let d = geometry.dpt.clone();
        // Heads scale with the geometry's DPT head: the disentangler at half its width, the
        // media head (smooth maps) at a quarter; `full` gets fixed widths and AnySplat's head.
        let (dis, media) = if name == "full" {
            (
                DisentanglerConfig {
                    features: 128,
                    out_channels: [128, 256, 512, 512],
                    layer_idx: d.layer_idx,
                    head_features: 64,
                    embed_dim: 384,
                },
                MediaHeadConfig {
                    features: 64,
                    out_channels: [64, 128, 256, 256],
                    layer_idx: d.layer_idx,
                    head_features: 32,
                },
            )
        } else {
            (
                DisentanglerConfig {
                    features: d.features / 2,
                    out_channels: d.out_channels.map(|c| (c / 2).max(4)),
                    layer_idx: d.layer_idx,
                    head_features: 16,
                    embed_dim: 384,
                },
                MediaHeadConfig {
                    features: d.features / 2,
                    out_channels: d.out_channels.map(|c| (c / 4).max(4)),
                    layer_idx: d.layer_idx,
                    head_features: 8,
                },
            )
        };
        let gs = match name {
            "full" => GaussianHeadConfig::anysplat(),
            // The AnySplat fixture's tiny head, so its weights load into `tiny`.
            "tiny" => GaussianHeadConfig {
                features: 32,
                out_channels: [8, 16, 32, 32],
                layer_idx: d.layer_idx,
                head_features_1: 16,
                head_features_2: 16,
                sh_degree: 4,
            },
            _ => GaussianHeadConfig {
                features: d.features,
                out_channels: d.out_channels,
                layer_idx: d.layer_idx,
                head_features_1: d.features / 2,
                head_features_2: d.features / 2,
                sh_degree: 4,
            },
        };
        Some(NemoSplatConfig {
            name: name.into(),
            geometry,
            gaussian_head: gs,
            disentangler: dis,
            media,
            fusion: FusionConfig::default(),
            water: WaterModel::Physical,
        })
    }
}

/// The network.
#[derive(Clone, Debug)]
pub struct NemoSplatNet {
    pub config: NemoSplatConfig,
    pub geometry: GeometryNet,
    pub gaussian_head: GaussianHead,
    pub disentangler: Disentangler,
    /// `None` with [`WaterModel::Baked`].
    pub media_head: Option<MediaHead>,
}

/// Everything predicted for a clip, as tensors on the autograd graph (for training).
#[derive(Clone, Debug)]
pub struct ClipOutput {
    /// Pose iterations `[B, S, 9]`, depth `[B, S, H, W, 1]`, confidence `[B, S, H, W]`.
    pub geometry: crate::streamvggt::geometry::GeometryOutput,
    /// Raw Gaussian channels `[B, S, C, H, W]` (when asked for).
    pub raw_gaussians: Option<Tensor>,
    /// `P_dyn`, water `[B*S, H, W]`, unit embeddings `[B*S, E, H, W]` (when asked for).
    pub disentangler: Option<crate::heads::disentangler::DisentanglerOutput>,
    /// `beta_d`, `beta_b: [B*S, H, W, 3]`, `b_inf: [B*S, 3]` (when asked for).
    pub media: Option<crate::heads::media_head::MediaOutput>,
}

/// Which heads [`NemoSplatNet::forward_clip`] runs besides the geometry estimator (a training
/// stage that trains and scores only some of them skips the others' cost).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Heads {
    pub gaussian: bool,
    pub disentangler: bool,
    pub media: bool,
}

impl Heads {
    /// Every head.
    pub const ALL: Heads = Heads {
        gaussian: true,
        disentangler: true,
        media: true,
    };
}

/// Everything predicted for one frame, as plain arrays at the model-input size `h x w`.
#[derive(Clone, Debug)]
pub struct FrameOutput {
    pub height: usize,
    pub width: usize,
    pub pose_enc: [f32; 9],
    /// `[h, w]`.
    pub depth: Vec<f32>,
    pub depth_conf: Vec<f32>,
    /// `[h, w]` after the prompt fusion (or `P_dyn` without a prompt).
    pub dynamic_prob: Vec<f32>,
    /// With a prompt, the fusion's two inputs `(P_dyn, P_sem)`, each `[h, w]`: what the
    /// fusion constants are calibrated on.
    pub prompt_maps: Option<(Vec<f32>, Vec<f32>)>,
    pub water_prob: Vec<f32>,
    /// `[C, h, w]` raw Gaussian channels (C = 84 for SH degree 4).
    pub raw_gaussians: Vec<f32>,
    /// `[h, w, 3]`.
    pub beta_d: Vec<f32>,
    pub beta_b: Vec<f32>,
    pub b_inf: [f32; 3],
}

fn vec1(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.flatten_all()?
        .to_dtype(candle_core::DType::F32)?
        .to_vec1()?)
}

impl NemoSplatNet {
    /// Builds the network from a parameter source.
    pub fn from_source(src: &dyn Source, config: &NemoSplatConfig) -> Result<Self> {
        let vb = Vb::new(src);
        let g = &config.geometry;
        let d = 2 * g.embed_dim;
        Ok(NemoSplatNet {
            geometry: GeometryNet::from_source(src, g)?,
            gaussian_head: GaussianHead::load(
                &vb.pp("gaussian_param_head"),
                d,
                &config.gaussian_head,
                g.patch_size,
            )?,
            disentangler: Disentangler::load(
                &vb.pp("disentangler"),
                d,
                &config.disentangler,
                g.patch_size,
            )?,
            media_head: match config.water {
                WaterModel::Physical => Some(MediaHead::load(
                    &vb.pp("media_head"),
                    d,
                    &config.media,
                    g.patch_size,
                )?),
                WaterModel::Baked => None,
            },
            config: config.clone(),
        })
    }

    /// A whole clip `images: [B, S, 3, H, W]` in [0, 1] at once (block-causal attention, equal
    /// to streaming it with [`Self::step`]), every output a tensor that gradients flow through.
    pub fn forward_clip(&self, images: &Tensor, heads: Heads) -> Result<ClipOutput> {
        let (_, _, _, h, w) = images.dims5()?;
        let geometry = self.geometry.forward_batch(images)?;
        let start = self.config.geometry.patch_start();
        let raw_gaussians = if heads.gaussian {
            Some(
                self.gaussian_head
                    .forward(&geometry.tokens, images, start)?,
            )
        } else {
            None
        };
        let disentangler = if heads.disentangler {
            Some(self.disentangler.forward(&geometry.tokens, images, start)?)
        } else {
            None
        };
        let media = match (&self.media_head, heads.media) {
            (Some(m), true) => Some(m.forward(&geometry.tokens, start, h, w)?),
            _ => None,
        };
        Ok(ClipOutput {
            geometry,
            raw_gaussians,
            disentangler,
            media,
        })
    }

    /// A fresh streaming state.
    pub fn stream(&self, policy: CachePolicy) -> GeometryStream {
        self.geometry.stream(CameraStream::PerIteration, policy)
    }

    /// One frame `image: [1, 3, h, w]` in [0, 1]; `text`: the unit prompt embedding, if any.
    pub fn step(
        &self,
        image: &Tensor,
        st: &mut GeometryStream,
        text: Option<&Tensor>,
    ) -> Result<FrameOutput> {
        let (_, _, h, w) = image.dims4()?;
        let g = self.geometry.stream_step(image, st)?;
        let start = self.config.geometry.patch_start();
        let images = image.unsqueeze(0)?;
        let raw = self.gaussian_head.forward(&g.tokens, &images, start)?;
        let dis = self.disentangler.forward(&g.tokens, &images, start)?;
        let media = match &self.media_head {
            Some(m) => Some(m.forward(&g.tokens, start, h, w)?),
            None => None,
        };
        let p_dyn = vec1(&dis.dynamic_prob)?;
        let p_sem = match text {
            Some(t) => Some(vec1(&self.disentangler.semantic(&dis.embedding, t)?)?),
            None => None,
        };
        let dynamic_prob =
            crate::heads::disentangler::fuse_logits(&p_dyn, p_sem.as_deref(), &self.config.fusion);
        let prompt_maps = p_sem.map(|s| (p_dyn, s));
        let pe = vec1(g.pose_enc()?)?;
        let pose_enc: [f32; 9] = pe
            .as_slice()
            .try_into()
            .map_err(|_| ModelError::Invalid(format!("pose encoding has {} values", pe.len())))?;
        // Baked water: clear water (no attenuation, no backscatter), so I_obs = J.
        let (beta_d, beta_b, b_inf) = match &media {
            Some(m) => {
                let b = vec1(&m.b_inf)?;
                (vec1(&m.beta_d)?, vec1(&m.beta_b)?, [b[0], b[1], b[2]])
            }
            None => (vec![0.0; h * w * 3], vec![0.0; h * w * 3], [0.0; 3]),
        };
        Ok(FrameOutput {
            height: h,
            width: w,
            pose_enc,
            depth: vec1(&g.depth)?,
            depth_conf: vec1(&g.depth_conf)?,
            dynamic_prob,
            prompt_maps,
            water_prob: vec1(&dis.water_prob)?,
            raw_gaussians: vec1(&raw)?,
            beta_d,
            beta_b,
            b_inf,
        })
    }
}
