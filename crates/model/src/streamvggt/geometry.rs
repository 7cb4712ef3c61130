//! The geometry estimator as one network: aggregator, camera head and DPT depth head, loaded
//! from a StreamVGGT-named checkpoint, run in batch (all frames, causal) or streaming mode.

use crate::checkpoint::{Checkpoint, Source, Vb};
use crate::streamvggt::aggregator::{Aggregator, AggregatorStream, CachePolicy};
use crate::streamvggt::camera_head::{CameraHead, CameraHeadStream, CameraStream};
use crate::streamvggt::config::GeometryConfig;
use crate::streamvggt::dpt::DptHead;
use crate::{ModelError, Result};
use candle_core::{DType, Device, Tensor};
use nemosplat_splat::ShapeError;
use std::path::Path;

/// Checkpoint prefixes present in StreamVGGT checkpoints that this network does not use.
pub const IGNORED_PREFIXES: [&str; 2] = ["point_head.", "track_head."];

/// The network.
#[derive(Clone, Debug)]
pub struct GeometryNet {
    pub config: GeometryConfig,
    pub aggregator: Aggregator,
    pub camera_head: CameraHead,
    pub depth_head: DptHead,
}

/// What the network predicts for a clip.
#[derive(Clone, Debug)]
pub struct GeometryOutput {
    /// Aggregator layer outputs `[B, S, 5 + P, 2C]`.
    pub tokens: Vec<Tensor>,
    /// Activated pose encodings of every camera-head iteration, `[B, S, 9]`; the last is final.
    pub pose_iterations: Vec<Tensor>,
    /// `[B, S, H, W, 1]`.
    pub depth: Tensor,
    /// `[B, S, H, W]`.
    pub depth_conf: Tensor,
}

impl GeometryOutput {
    /// The final pose encoding `[B, S, 9]`.
    pub fn pose_enc(&self) -> Result<&Tensor> {
        self.pose_iterations
            .last()
            .ok_or_else(|| ModelError::Invalid("the camera head ran no iteration".into()))
    }
}

/// Streaming state of the whole network.
#[derive(Clone, Debug)]
pub struct GeometryStream {
    pub aggregator: AggregatorStream,
    pub camera: CameraHeadStream,
}

impl GeometryStream {
    /// Bytes held by all caches.
    pub fn cache_bytes(&self) -> usize {
        self.aggregator.bytes() + self.camera.bytes()
    }
}

impl GeometryNet {
    /// Builds the network from any parameter source at the checkpoint's root.
    pub fn from_source(src: &dyn Source, config: &GeometryConfig) -> Result<Self> {
        let vb = Vb::new(src);
        Ok(GeometryNet {
            config: config.clone(),
            aggregator: Aggregator::load(&vb.pp("aggregator"), config)?,
            camera_head: CameraHead::load(&vb.pp("camera_head"), config)?,
            depth_head: DptHead::load(&vb.pp("depth_head"), config)?,
        })
    }

    /// Builds the network from a checkpoint, refusing unexpected keys (point and track heads
    /// excepted).
    pub fn from_checkpoint(ck: &Checkpoint, config: &GeometryConfig) -> Result<Self> {
        let net = Self::from_source(ck, config)?;
        ck.finish(&IGNORED_PREFIXES)?;
        Ok(net)
    }

    /// Loads a safetensors checkpoint with StreamVGGT key names.
    pub fn load(path: &Path, config: &GeometryConfig, dtype: DType, dev: &Device) -> Result<Self> {
        Self::from_checkpoint(&Checkpoint::from_safetensors(path, dtype, dev)?, config)
    }

    fn check_images(&self, images: &Tensor) -> Result<(usize, usize)> {
        let dims = images.dims();
        let p = self.config.patch_size;
        if dims.len() != 5
            || dims[2] != 3
            || !dims[3].is_multiple_of(p)
            || !dims[4].is_multiple_of(p)
            || dims[1] == 0
        {
            return Err(ModelError::from(ShapeError::new(
                "images",
                format!("[B, S >= 1, 3, H, W] with H, W multiples of {p}"),
                format!("{dims:?}"),
            )));
        }
        Ok((dims[3], dims[4]))
    }

    /// All frames at once (block-causal). `images: [B, S, 3, H, W]` in [0, 1].
    pub fn forward_batch(&self, images: &Tensor) -> Result<GeometryOutput> {
        let (h, w) = self.check_images(images)?;
        let tokens = self.aggregator.forward_batch(images)?;
        self.heads(tokens, h, w, |ch, t| ch.forward_batch(t))
    }

    /// The camera head (run by `camera` on the last layer's pose tokens) and the depth head.
    fn heads(
        &self,
        tokens: Vec<Tensor>,
        h: usize,
        w: usize,
        camera: impl FnOnce(&CameraHead, &Tensor) -> Result<Vec<Tensor>>,
    ) -> Result<GeometryOutput> {
        let last = tokens
            .last()
            .ok_or_else(|| ModelError::Invalid("the aggregator has no layer".into()))?;
        let pose_iterations = camera(&self.camera_head, &self.camera_head.pose_tokens(last)?)?;
        let (depth, depth_conf) =
            self.depth_head
                .forward(&tokens, self.config.patch_start(), h, w)?;
        Ok(GeometryOutput {
            tokens,
            pose_iterations,
            depth,
            depth_conf,
        })
    }

    /// A fresh streaming state.
    pub fn stream(&self, camera: CameraStream, policy: CachePolicy) -> GeometryStream {
        GeometryStream {
            aggregator: self.aggregator.stream(policy),
            camera: self.camera_head.stream(camera, policy),
        }
    }

    /// One frame `image: [1, 3, H, W]` (outputs have S = 1).
    pub fn stream_step(&self, image: &Tensor, st: &mut GeometryStream) -> Result<GeometryOutput> {
        let (h, w) = self.check_images(&image.unsqueeze(0)?)?;
        let tokens = self.aggregator.stream_step(image, &mut st.aggregator)?;
        let cam = &mut st.camera;
        self.heads(tokens, h, w, |ch, t| ch.stream_step(t, cam))
    }
}
