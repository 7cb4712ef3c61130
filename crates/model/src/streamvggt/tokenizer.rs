//! The DINOv2 tokenizer with registers (paper, Geometry Estimator: "each frame is tokenized via
//! DINOv2 into 14x14 patches"), as `DinoVisionTransformer.forward_features` with
//! `interpolate_antialias=True, interpolate_offset=0` (`streamvggt/README.md`, section 1):
//! ImageNet normalisation, patch conv, cls token, position embedding (grid part resized with
//! antialiased bicubic unless the grid is the trained square one), registers inserted after the
//! position embedding, blocks (LayerNorm eps 1e-6), final norm, patch tokens only.

use crate::checkpoint::Vb;
use crate::nn::block::{layer_norm, Block};
use crate::nn::interp;
use crate::nn::ops::LayerNorm;
use crate::streamvggt::config::GeometryConfig;
use crate::{ModelError, Result};
use candle_core::{Tensor, D};
use nemosplat_splat::ShapeError;

/// ImageNet mean and standard deviation (RGB).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The tokenizer's parameters.
#[derive(Clone, Debug)]
pub struct Tokenizer {
    pub patch_weight: Tensor,
    pub patch_bias: Tensor,
    pub cls_token: Tensor,
    pub pos_embed: Tensor,
    pub register_tokens: Tensor,
    pub mask_token: Tensor,
    pub blocks: Vec<Block>,
    pub norm: LayerNorm,
    pub patch: usize,
    /// Side of the trained position-embedding grid (37 for 518 / 14).
    pub grid: usize,
}

impl Tokenizer {
    /// Loads `aggregator.patch_embed.*`.
    pub fn load(vb: &Vb, cfg: &GeometryConfig) -> Result<Self> {
        let t = &cfg.tokenizer;
        let c = t.embed_dim;
        let p = cfg.patch_size;
        let grid = cfg.img_size / p;
        let blocks = (0..t.depth)
            .map(|i| {
                Block::load(
                    &vb.pp("blocks").pp(i),
                    c,
                    t.num_heads,
                    t.mlp_ratio,
                    false,
                    1e-6,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Tokenizer {
            patch_weight: vb
                .pp("patch_embed")
                .pp("proj")
                .get("weight", &[c, 3, p, p])?,
            patch_bias: vb.pp("patch_embed").pp("proj").get("bias", &[c])?,
            cls_token: vb.get("cls_token", &[1, 1, c])?,
            pos_embed: vb.get("pos_embed", &[1, 1 + grid * grid, c])?,
            register_tokens: vb.get("register_tokens", &[1, t.num_register_tokens, c])?,
            mask_token: vb.get("mask_token", &[1, c])?,
            blocks,
            norm: layer_norm(&vb.pp("norm"), c, 1e-6)?,
            patch: p,
            grid,
        })
    }

    /// The position embedding for an `h x w` patch grid, `[1, 1 + h*w, C]` (row 0: cls, never
    /// resized; the resize is skipped only for the trained square grid).
    pub fn pos_embed_for(&self, h: usize, w: usize) -> Result<Tensor> {
        let g = self.grid;
        if h == g && w == g {
            return Ok(self.pos_embed.clone());
        }
        let c = self.pos_embed.dim(2)?;
        let cls = self.pos_embed.narrow(1, 0, 1)?;
        let grid = self
            .pos_embed
            .narrow(1, 1, g * g)?
            .reshape((1, g, g, c))?
            .permute((0, 3, 1, 2))?
            .contiguous()?;
        let (dt, dev) = (grid.dtype(), grid.device());
        let ry = interp::matrix(&interp::bicubic_antialias(g, h), h, g, dt, dev)?;
        let rx = interp::matrix(&interp::bicubic_antialias(g, w), w, g, dt, dev)?;
        let r = interp::resize(&grid, &ry, &rx)?; // [1, C, h, w]
        let r = r.permute((0, 2, 3, 1))?.reshape((1, h * w, c))?;
        Ok(Tensor::cat(&[&cls, &r], 1)?)
    }

    /// ImageNet-normalised `images: [N, 3, H, W]` in [0, 1].
    pub fn normalise(images: &Tensor) -> Result<Tensor> {
        let dev = images.device();
        let mean =
            Tensor::from_slice(&IMAGENET_MEAN, (1, 3, 1, 1), dev)?.to_dtype(images.dtype())?;
        let std = Tensor::from_slice(&IMAGENET_STD, (1, 3, 1, 1), dev)?.to_dtype(images.dtype())?;
        Ok(images.broadcast_sub(&mean)?.broadcast_div(&std)?)
    }

    /// The tokens entering the first block, `[N, 1 + R + P, C]` (cls, registers, patches), for
    /// normalised `x: [N, 3, H, W]`.
    pub fn block_input(&self, x: &Tensor) -> Result<Tensor> {
        let (n, ch, hh, ww) = x.dims4()?;
        let p = self.patch;
        if ch != 3 || !hh.is_multiple_of(p) || !ww.is_multiple_of(p) || hh == 0 || ww == 0 {
            return Err(ModelError::from(ShapeError::new(
                "images",
                format!("[N, 3, H, W] with H and W multiples of {p}"),
                format!("{:?}", x.dims()),
            )));
        }
        let (h, w) = (hh / p, ww / p);
        let c = self.cls_token.dim(2)?;
        let t = x
            .conv2d(&self.patch_weight, 0, p, 1, 1)?
            .broadcast_add(&self.patch_bias.reshape((1, c, 1, 1))?)?;
        let t = t.flatten_from(2)?.transpose(1, 2)?; // [N, P, C]
        let cls = self.cls_token.broadcast_as((n, 1, c))?;
        let t = Tensor::cat(&[&cls, &t], 1)?;
        let t = t.broadcast_add(&self.pos_embed_for(h, w)?)?;
        let r = self.register_tokens.dim(1)?;
        let regs = self.register_tokens.broadcast_as((n, r, c))?;
        Ok(Tensor::cat(
            &[&t.narrow(1, 0, 1)?, &regs, &t.narrow(1, 1, h * w)?],
            1,
        )?)
    }

    /// Patch tokens after the blocks and the final norm, `[N, P, C]`, for images in [0, 1].
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let mut t = self.block_input(&Self::normalise(images)?)?;
        for b in &self.blocks {
            t = b.forward(&t, None, None)?;
        }
        let t = self.norm.forward(&t)?;
        let skip = 1 + self.register_tokens.dim(1)?;
        let total = t.dim(1)?;
        Ok(t.narrow(1, skip, total - skip)?)
    }

    /// Width of the tokens.
    pub fn dim(&self) -> Result<usize> {
        Ok(self.cls_token.dim(D::Minus1)?)
    }
}
