//! The streaming aggregator (paper, Geometry Estimator; StreamVGGT `Aggregator`): per frame the
//! tokens `[camera, 4 registers, patches]`, then `depth` pairs of a frame block (intra-frame
//! attention) and a global block (causal cross-frame attention), both with qk-norm and 2D RoPE.
//! Layer i outputs `cat(frame_out_i, global_out_i)`.
//!
//! Two ways to run it: [`Aggregator::forward_batch`] over all frames with the block-causal mask,
//! and [`Aggregator::stream_step`] one frame at a time against a key/value cache of the earlier
//! frames (post-norm, post-RoPE keys: equivalent to the reference's re-normalised raw cache).
//! [`CachePolicy::Window`] bounds the cache: frame 0 is kept as the anchor plus a sliding window
//! of recent frames, so memory is constant in sequence length (and results then differ from the
//! unbounded run once frames leave the window).

use crate::checkpoint::Vb;
use crate::nn::block::{Block, KvCache, Rope};
use crate::nn::ops::block_causal_mask;
use crate::streamvggt::config::GeometryConfig;
use crate::streamvggt::tokenizer::Tokenizer;
use crate::{ModelError, Result};
use candle_core::Tensor;
use nemosplat_splat::ShapeError;

/// Which earlier frames the streaming aggregator and camera head keep.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum CachePolicy {
    /// Every frame (exactly the batch-causal result; memory grows with the sequence).
    Unbounded,
    /// Frame 0 plus the `recent` most recent frames.
    Window { recent: usize },
}

/// The aggregator's parameters.
#[derive(Clone, Debug)]
pub struct Aggregator {
    pub tokenizer: Tokenizer,
    pub camera_token: Tensor,
    pub register_token: Tensor,
    pub frame_blocks: Vec<Block>,
    pub global_blocks: Vec<Block>,
    pub num_heads: usize,
    pub rope_freq: f64,
    pub patch: usize,
}

/// Streaming state: one cache per global block and the number of frames seen.
#[derive(Clone, Debug)]
pub struct AggregatorStream {
    pub caches: Vec<KvCache>,
    pub frames_seen: usize,
    pub policy: CachePolicy,
}

impl AggregatorStream {
    /// Bytes held by the caches.
    pub fn bytes(&self) -> usize {
        self.caches.iter().map(|c| c.bytes()).sum()
    }
}

/// `[1 + R + P]` RoPE positions `(y, x)`: specials at (0, 0), patches at (row + 1, col + 1).
pub fn positions(specials: usize, h: usize, w: usize) -> Vec<(f32, f32)> {
    let mut v = vec![(0.0, 0.0); specials];
    for r in 0..h {
        for c in 0..w {
            v.push(((r + 1) as f32, (c + 1) as f32));
        }
    }
    v
}

impl Aggregator {
    /// Loads `aggregator.*`.
    pub fn load(vb: &Vb, cfg: &GeometryConfig) -> Result<Self> {
        let c = cfg.embed_dim;
        if cfg.tokenizer.embed_dim != c {
            return Err(ModelError::Invalid(format!(
                "tokenizer width {} differs from the aggregator width {c}",
                cfg.tokenizer.embed_dim
            )));
        }
        let block = |name: &str, i: usize| {
            Block::load(
                &vb.pp(name).pp(i),
                c,
                cfg.num_heads,
                cfg.mlp_ratio,
                true,
                1e-5,
            )
        };
        Ok(Aggregator {
            tokenizer: Tokenizer::load(&vb.pp("patch_embed"), cfg)?,
            camera_token: vb.get("camera_token", &[1, 2, 1, c])?,
            register_token: vb.get("register_token", &[1, 2, cfg.num_register_tokens, c])?,
            frame_blocks: (0..cfg.depth)
                .map(|i| block("frame_blocks", i))
                .collect::<Result<_>>()?,
            global_blocks: (0..cfg.depth)
                .map(|i| block("global_blocks", i))
                .collect::<Result<_>>()?,
            num_heads: cfg.num_heads,
            rope_freq: cfg.rope_freq,
            patch: cfg.patch_size,
        })
    }

    fn specials(&self) -> Result<usize> {
        Ok(1 + self.register_token.dim(2)?)
    }

    /// Camera and register tokens of one frame from `slot` (0: first frame, 1: the others),
    /// `[1, 1 + R, C]`.
    fn special_tokens(&self, slot: usize) -> Result<Tensor> {
        let cam = self.camera_token.narrow(1, slot, 1)?.squeeze(1)?;
        let reg = self.register_token.narrow(1, slot, 1)?.squeeze(1)?;
        Ok(Tensor::cat(&[&cam, &reg], 1)?)
    }

    /// `[N, 1 + R + P, C]` tokens entering the first frame block, for `images: [N, 3, H, W]`
    /// whose first image gets `first_slot` and the rest slot 1.
    pub fn input_tokens(&self, images: &Tensor, first_slot: usize) -> Result<Tensor> {
        let n = images.dim(0)?;
        let patches = self.tokenizer.forward(images)?;
        let (_, p, c) = patches.dims3()?;
        let s = self.specials()?;
        let first = self.special_tokens(first_slot)?;
        let mut rows = vec![Tensor::cat(&[&first, &patches.narrow(0, 0, 1)?], 1)?];
        if n > 1 {
            let rest = self.special_tokens(1)?.broadcast_as((n - 1, s, c))?;
            rows.push(Tensor::cat(&[&rest, &patches.narrow(0, 1, n - 1)?], 1)?);
        }
        let t = Tensor::cat(&rows, 0)?;
        debug_assert_eq!(t.dims(), [n, s + p, c], "token layout");
        Ok(t)
    }

    fn rope(&self, h: usize, w: usize, like: &Tensor) -> Result<Rope> {
        let c = like.dim(2)?;
        Rope::new(
            &positions(self.specials()?, h, w),
            c / self.num_heads,
            self.rope_freq,
            like,
        )
    }

    fn grid(&self, images: &Tensor) -> Result<(usize, usize)> {
        let (_, _, hh, ww) = images.dims4()?;
        Ok((hh / self.patch, ww / self.patch))
    }

    /// All frames at once with the block-causal mask. `images: [B, S, 3, H, W]` in [0, 1];
    /// returns the `depth` layer outputs `[B, S, 5 + P, 2C]`.
    pub fn forward_batch(&self, images: &Tensor) -> Result<Vec<Tensor>> {
        let (b, s, ch, hh, ww) = images.dims5()?;
        let flat = images.reshape((b * s, ch, hh, ww))?;
        let (h, w) = self.grid(&flat)?;
        let mut rows = Vec::with_capacity(b);
        for bi in 0..b {
            rows.push(self.input_tokens(&flat.narrow(0, bi * s, s)?, 0)?);
        }
        let mut x = Tensor::cat(&rows, 0)?; // [B*S, N, C]
        let (_, n, c) = x.dims3()?;
        let rope = self.rope(h, w, &x)?;
        let rope_global = rope.repeat(s)?;
        let mask = block_causal_mask(s, n, x.dtype(), x.device())?;
        let mut out = Vec::with_capacity(self.frame_blocks.len());
        for (fb, gb) in self.frame_blocks.iter().zip(&self.global_blocks) {
            x = fb.forward(&x, Some(&rope), None)?;
            let frame_out = x.reshape((b, s, n, c))?;
            let g = gb.forward(&x.reshape((b, s * n, c))?, Some(&rope_global), Some(&mask))?;
            let global_out = g.reshape((b, s, n, c))?;
            out.push(Tensor::cat(&[&frame_out, &global_out], 3)?);
            x = g.reshape((b * s, n, c))?;
        }
        Ok(out)
    }

    /// A fresh streaming state.
    pub fn stream(&self, policy: CachePolicy) -> AggregatorStream {
        AggregatorStream {
            caches: vec![KvCache::default(); self.global_blocks.len()],
            frames_seen: 0,
            policy,
        }
    }

    /// One frame `image: [1, 3, H, W]` against the cache; returns its layer outputs
    /// `[1, 1, 5 + P, 2C]` and appends it to the cache.
    pub fn stream_step(&self, image: &Tensor, st: &mut AggregatorStream) -> Result<Vec<Tensor>> {
        if image.dim(0)? != 1 {
            return Err(ModelError::from(ShapeError::new(
                "streamed image",
                "[1, 3, H, W]",
                format!("{:?}", image.dims()),
            )));
        }
        let (h, w) = self.grid(image)?;
        let slot = if st.frames_seen == 0 { 0 } else { 1 };
        let mut x = self.input_tokens(image, slot)?;
        let (_, n, c) = x.dims3()?;
        let rope = self.rope(h, w, &x)?;
        let mut out = Vec::with_capacity(self.frame_blocks.len());
        for ((fb, gb), cache) in self
            .frame_blocks
            .iter()
            .zip(&self.global_blocks)
            .zip(&mut st.caches)
        {
            x = fb.forward(&x, Some(&rope), None)?;
            let g = gb.forward_cached(&x, Some(&rope), cache)?;
            if let CachePolicy::Window { recent } = st.policy {
                cache.trim(1, recent);
            }
            out.push(Tensor::cat(
                &[&x.reshape((1, 1, n, c))?, &g.reshape((1, 1, n, c))?],
                3,
            )?);
            x = g;
        }
        st.frames_seen += 1;
        Ok(out)
    }
}
