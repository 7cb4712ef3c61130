//! The camera head (paper, Geometry Estimator: "9-DoF camera parameters regressed from the camera
//! tokens"; StreamVGGT `CameraHead`, `streamvggt/README.md` section 4): the last layer's camera
//! token, LayerNorm'd, modulated by the embedded current estimate (AdaLN: shift, scale, gate),
//! a transformer trunk over the frames, and a residual MLP update, 4 refinement iterations.
//!
//! Streaming, two behaviours ([`CameraStream`]): `Upstream` appends every iteration to the trunk
//! caches as the reference does (upstream issue #27; *not* equal to batch mode, pinned by the
//! `tiny_stream` fixture), `PerIteration` keeps one cache per iteration, which equals the
//! batch-causal head exactly. We default to `PerIteration`: the same frames give the same cameras
//! whether they arrive live or all at once.

use crate::checkpoint::Vb;
use crate::nn::block::{layer_norm, linear, Block, KvCache};
use crate::nn::ops::{block_causal_mask, LayerNorm, Linear, Mlp};
use crate::streamvggt::aggregator::CachePolicy;
use crate::streamvggt::config::GeometryConfig;
use crate::Result;
use candle_core::{Tensor, D};

/// How the streaming camera head caches its trunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraStream {
    /// One cache per refinement iteration: equals batch mode.
    PerIteration,
    /// The reference's cache, appended at every iteration (differs from batch mode).
    Upstream,
}

/// The camera head's parameters.
#[derive(Clone, Debug)]
pub struct CameraHead {
    pub token_norm: LayerNorm,
    pub trunk: Vec<Block>,
    pub trunk_norm: LayerNorm,
    pub adaln_norm: LayerNorm,
    pub embed_pose: Linear,
    pub modulation: Linear,
    pub pose_branch: Mlp,
    pub empty_pose: Tensor,
    pub iterations: usize,
}

/// Streaming state of the camera head.
#[derive(Clone, Debug)]
pub struct CameraHeadStream {
    pub mode: CameraStream,
    pub policy: CachePolicy,
    /// `[iteration][block]` for `PerIteration`, `[0][block]` for `Upstream`.
    pub caches: Vec<Vec<KvCache>>,
}

impl CameraHeadStream {
    /// Bytes held by the caches.
    pub fn bytes(&self) -> usize {
        self.caches.iter().flatten().map(|c| c.bytes()).sum()
    }
}

/// `activate_pose`: translation and quaternion linear, FoV through ReLU. `[.., 9]`.
pub fn activate_pose(raw: &Tensor) -> Result<Tensor> {
    let last = raw.rank() - 1;
    let tq = raw.narrow(last, 0, 7)?;
    let fov = raw.narrow(last, 7, 2)?.relu()?;
    Ok(Tensor::cat(&[&tq, &fov], last)?)
}

impl CameraHead {
    /// Loads `camera_head.*`.
    pub fn load(vb: &Vb, cfg: &GeometryConfig) -> Result<Self> {
        let d = 2 * cfg.embed_dim;
        let c = &cfg.camera;
        let trunk = (0..c.trunk_depth)
            .map(|i| {
                Block::load(
                    &vb.pp("trunk").pp(i),
                    d,
                    c.num_heads,
                    c.mlp_ratio,
                    false,
                    1e-5,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(CameraHead {
            token_norm: layer_norm(&vb.pp("token_norm"), d, 1e-5)?,
            trunk,
            trunk_norm: layer_norm(&vb.pp("trunk_norm"), d, 1e-5)?,
            adaln_norm: LayerNorm {
                weight: None,
                bias: None,
                eps: 1e-6,
            },
            embed_pose: linear(&vb.pp("embed_pose"), 9, d)?,
            modulation: linear(&vb.pp("poseLN_modulation").pp(1), d, 3 * d)?,
            pose_branch: Mlp {
                fc1: linear(&vb.pp("pose_branch").pp("fc1"), d, d / 2)?,
                fc2: linear(&vb.pp("pose_branch").pp("fc2"), d / 2, 9)?,
            },
            empty_pose: vb.get("empty_pose_tokens", &[1, 1, 9])?,
            iterations: c.iterations,
        })
    }

    /// `token_norm` of the camera tokens of the last layer: `tokens: [B, S, N, 2C] -> [B, S, 2C]`.
    pub fn pose_tokens(&self, last_layer: &Tensor) -> Result<Tensor> {
        self.token_norm
            .forward(&last_layer.narrow(2, 0, 1)?.squeeze(2)?)
    }

    /// The modulated trunk input of one iteration. `t: [B, S, 2C]`, `raw: [B, S, 9]` or none.
    fn modulated(&self, t: &Tensor, raw: Option<&Tensor>) -> Result<Tensor> {
        let (b, s, _) = t.dims3()?;
        let inp = match raw {
            None => self.empty_pose.broadcast_as((b, s, 9))?.contiguous()?,
            // The estimate is fed back without gradient, as the reference does (`detach`).
            Some(r) => r.detach(),
        };
        let m = self
            .modulation
            .forward(&self.embed_pose.forward(&inp)?.silu()?)?;
        let d = t.dim(D::Minus1)?;
        let (shift, scale, gate) = (
            m.narrow(2, 0, d)?,
            m.narrow(2, d, d)?,
            m.narrow(2, 2 * d, d)?,
        );
        let normed = self.adaln_norm.forward(t)?;
        let modulated = (normed.broadcast_mul(&(scale + 1.0)?)? + shift)?;
        Ok((gate.mul(&modulated)? + t)?)
    }

    fn update(&self, x: &Tensor, raw: Option<Tensor>) -> Result<Tensor> {
        let delta = self.pose_branch.forward(&self.trunk_norm.forward(x)?)?;
        Ok(match raw {
            None => delta,
            Some(r) => (r + delta)?,
        })
    }

    /// Batch mode over `[B, S, 2C]` pose tokens with a causal mask over the frames; returns the
    /// activated encoding of every iteration, `[B, S, 9]` each.
    pub fn forward_batch(&self, t: &Tensor) -> Result<Vec<Tensor>> {
        let s = t.dim(1)?;
        let mask = block_causal_mask(s, 1, t.dtype(), t.device())?;
        let mut raw: Option<Tensor> = None;
        let mut out = Vec::with_capacity(self.iterations);
        for _ in 0..self.iterations {
            let mut x = self.modulated(t, raw.as_ref())?;
            for b in &self.trunk {
                x = b.forward(&x, None, Some(&mask))?;
            }
            let r = self.update(&x, raw.take())?;
            out.push(activate_pose(&r)?);
            raw = Some(r);
        }
        Ok(out)
    }

    /// A fresh streaming state.
    pub fn stream(&self, mode: CameraStream, policy: CachePolicy) -> CameraHeadStream {
        let sets = match mode {
            CameraStream::PerIteration => self.iterations,
            CameraStream::Upstream => 1,
        };
        CameraHeadStream {
            mode,
            policy,
            caches: vec![vec![KvCache::default(); self.trunk.len()]; sets],
        }
    }

    /// One frame's pose token `t: [1, 1, 2C]`; returns every iteration's activated encoding.
    pub fn stream_step(&self, t: &Tensor, st: &mut CameraHeadStream) -> Result<Vec<Tensor>> {
        let mut raw: Option<Tensor> = None;
        let mut out = Vec::with_capacity(self.iterations);
        for it in 0..self.iterations {
            let set = match st.mode {
                CameraStream::PerIteration => it,
                CameraStream::Upstream => 0,
            };
            let mut x = self.modulated(t, raw.as_ref())?;
            for (b, cache) in self.trunk.iter().zip(&mut st.caches[set]) {
                x = b.forward_cached(&x, None, cache)?;
            }
            let r = self.update(&x, raw.take())?;
            out.push(activate_pose(&r)?);
            raw = Some(r);
        }
        if let CachePolicy::Window { recent } = st.policy {
            let per_frame = match st.mode {
                CameraStream::PerIteration => 1,
                CameraStream::Upstream => self.iterations,
            };
            for c in st.caches.iter_mut().flatten() {
                c.trim(per_frame, recent * per_frame);
            }
        }
        Ok(out)
    }
}
