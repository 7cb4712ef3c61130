//! Transformer blocks as DINOv2 / VGGT / StreamVGGT write them: pre-norm attention and MLP
//! branches with LayerScale, optional qk-norm and 2D RoPE (`shared/fixtures/streamvggt/README.md`,
//! sections 1-3), and the key/value cache the streaming aggregator attends to.

use crate::checkpoint::Vb;
use crate::nn::ops::{sdpa, LayerNorm, Linear, Mlp};
use crate::Result;
use candle_core::{Tensor, D};

/// `Linear(in, out)` at `vb` (`weight`, `bias`).
pub fn linear(vb: &Vb, input: usize, output: usize) -> Result<Linear> {
    Linear::new(
        vb.get("weight", &[output, input])?,
        Some(vb.get("bias", &[output])?),
    )
}

/// `LayerNorm(dim, eps)` with affine parameters at `vb`.
pub fn layer_norm(vb: &Vb, dim: usize, eps: f64) -> Result<LayerNorm> {
    Ok(LayerNorm {
        weight: Some(vb.get("weight", &[dim])?),
        bias: Some(vb.get("bias", &[dim])?),
        eps,
    })
}

/// Cos / sin tables of 2D RoPE for a token sequence, `[N, head_dim]` each: the first half of the
/// head dimension rotated by the y position, the second by x (NeoX-style rotate-half inside each
/// half). Angles are computed in f32, as the reference does even for f64 models.
#[derive(Clone, Debug)]
pub struct Rope {
    pub cos: Tensor,
    pub sin: Tensor,
}

impl Rope {
    /// Tables for `positions` `(y, x)` per token.
    pub fn new(
        positions: &[(f32, f32)],
        head_dim: usize,
        base: f64,
        like: &Tensor,
    ) -> Result<Rope> {
        let d = head_dim / 2; // per axis
        let inv: Vec<f32> = (0..d / 2)
            .map(|k| 1.0f32 / (base as f32).powf((2 * k) as f32 / d as f32))
            .collect();
        let n = positions.len();
        let mut cos = vec![0f32; n * head_dim];
        let mut sin = vec![0f32; n * head_dim];
        for (t, &(y, x)) in positions.iter().enumerate() {
            for (axis, p) in [y, x].into_iter().enumerate() {
                for (k, &f) in inv.iter().enumerate() {
                    let a = p * f;
                    let (s, c) = (a.sin(), a.cos());
                    for dup in 0..2 {
                        let i = t * head_dim + axis * d + dup * (d / 2) + k;
                        cos[i] = c;
                        sin[i] = s;
                    }
                }
            }
        }
        let dev = like.device();
        Ok(Rope {
            cos: Tensor::from_vec(cos, (n, head_dim), dev)?.to_dtype(like.dtype())?,
            sin: Tensor::from_vec(sin, (n, head_dim), dev)?.to_dtype(like.dtype())?,
        })
    }

    /// Rotates `x: [B, H, N, head_dim]`.
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        let hd = x.dim(D::Minus1)?;
        let d = hd / 2;
        let h = d / 2;
        let half = |off: usize| -> Result<Tensor> {
            let a = x.narrow(D::Minus1, off, h)?;
            let b = x.narrow(D::Minus1, off + h, h)?;
            Ok(Tensor::cat(&[&b.neg()?, &a], D::Minus1)?)
        };
        let rot = Tensor::cat(&[&half(0)?, &half(d)?], D::Minus1)?;
        Ok((x.broadcast_mul(&self.cos)? + rot.broadcast_mul(&self.sin)?)?)
    }

    /// The table repeated `times` times along the tokens (frames of a global sequence).
    pub fn repeat(&self, times: usize) -> Result<Rope> {
        Ok(Rope {
            cos: self.cos.repeat((times, 1))?,
            sin: self.sin.repeat((times, 1))?,
        })
    }
}

/// Multi-head self-attention with an optional qk-norm (LayerNorm over the head dimension).
#[derive(Clone, Debug)]
pub struct Attention {
    pub qkv: Linear,
    pub proj: Linear,
    pub q_norm: Option<LayerNorm>,
    pub k_norm: Option<LayerNorm>,
    pub heads: usize,
}

impl Attention {
    pub fn load(vb: &Vb, dim: usize, heads: usize, qk_norm: bool) -> Result<Self> {
        let hd = dim / heads;
        let (q_norm, k_norm) = if qk_norm {
            (
                Some(layer_norm(&vb.pp("q_norm"), hd, 1e-5)?),
                Some(layer_norm(&vb.pp("k_norm"), hd, 1e-5)?),
            )
        } else {
            (None, None)
        };
        Ok(Attention {
            qkv: linear(&vb.pp("qkv"), dim, 3 * dim)?,
            proj: linear(&vb.pp("proj"), dim, dim)?,
            q_norm,
            k_norm,
            heads,
        })
    }

    /// Every parameter tensor.
    pub fn tensors_mut(&mut self) -> Vec<&mut Tensor> {
        let mut v = self.qkv.tensors_mut();
        v.extend(self.proj.tensors_mut());
        for n in [&mut self.q_norm, &mut self.k_norm].into_iter().flatten() {
            v.extend(n.tensors_mut());
        }
        v
    }

    /// `x: [B, N, C]` -> q, k, v `[B, H, N, hd]` with qk-norm and RoPE applied.
    pub fn qkv(&self, x: &Tensor, rope: Option<&Rope>) -> Result<(Tensor, Tensor, Tensor)> {
        let (b, n, c) = x.dims3()?;
        let hd = c / self.heads;
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((b, n, 3, self.heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let (mut q, mut k) = (qkv.get(0)?, qkv.get(1)?);
        let v = qkv.get(2)?;
        if let (Some(qn), Some(kn)) = (&self.q_norm, &self.k_norm) {
            q = qn.forward(&q)?;
            k = kn.forward(&k)?;
        }
        if let Some(r) = rope {
            q = r.apply(&q)?;
            k = r.apply(&k)?;
        }
        Ok((q, k, v))
    }

    /// Attention of `q` over `k, v` and the output projection; `[B, N, C]`.
    pub fn attend(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (b, h, n, hd) = q.dims4()?;
        let o = sdpa(q, k, v, mask)?
            .transpose(1, 2)?
            .reshape((b, n, h * hd))?;
        self.proj.forward(&o)
    }
}

/// Keys and values of earlier steps, post-norm and post-RoPE, one entry per cached unit (a frame
/// of the aggregator, an iteration of the camera head), `[B, H, n, hd]` each.
#[derive(Clone, Debug, Default)]
pub struct KvCache {
    pub entries: Vec<(Tensor, Tensor)>,
}

impl KvCache {
    /// Keeps the first `anchor` entries and the last `recent`, dropping those in between (the
    /// bounded cache: the first frame anchors the coordinate system, the recent ones carry the
    /// local geometry).
    pub fn trim(&mut self, anchor: usize, recent: usize) {
        let n = self.entries.len();
        if n > anchor + recent {
            self.entries.drain(anchor..n - recent);
        }
    }

    /// Total bytes held.
    pub fn bytes(&self) -> usize {
        self.entries
            .iter()
            .map(|(k, v)| (k.elem_count() + v.elem_count()) * k.dtype().size_in_bytes())
            .sum()
    }
}

/// A pre-norm transformer block with LayerScale.
#[derive(Clone, Debug)]
pub struct Block {
    pub norm1: LayerNorm,
    pub attn: Attention,
    pub ls1: Tensor,
    pub norm2: LayerNorm,
    pub mlp: Mlp,
    pub ls2: Tensor,
}

impl Block {
    /// Loads `norm1, attn, ls1, norm2, mlp, ls2` at `vb`.
    pub fn load(
        vb: &Vb,
        dim: usize,
        heads: usize,
        mlp_ratio: f64,
        qk_norm: bool,
        eps: f64,
    ) -> Result<Self> {
        let hidden = (dim as f64 * mlp_ratio) as usize;
        Ok(Block {
            norm1: layer_norm(&vb.pp("norm1"), dim, eps)?,
            attn: Attention::load(&vb.pp("attn"), dim, heads, qk_norm)?,
            ls1: vb.pp("ls1").get("gamma", &[dim])?,
            norm2: layer_norm(&vb.pp("norm2"), dim, eps)?,
            mlp: Mlp {
                fc1: linear(&vb.pp("mlp").pp("fc1"), dim, hidden)?,
                fc2: linear(&vb.pp("mlp").pp("fc2"), hidden, dim)?,
            },
            ls2: vb.pp("ls2").get("gamma", &[dim])?,
        })
    }

    /// Every parameter tensor.
    pub fn tensors_mut(&mut self) -> Vec<&mut Tensor> {
        let mut v = self.norm1.tensors_mut();
        v.extend(self.attn.tensors_mut());
        v.push(&mut self.ls1);
        v.extend(self.norm2.tensors_mut());
        v.extend(self.mlp.tensors_mut());
        v.push(&mut self.ls2);
        v
    }

    fn mlp_branch(&self, x: &Tensor) -> Result<Tensor> {
        Ok((x + self
            .mlp
            .forward(&self.norm2.forward(x)?)?
            .broadcast_mul(&self.ls2)?)?)
    }

    /// `x: [B, N, C]` with an optional additive mask `[N, N]`.
    pub fn forward(
        &self,
        x: &Tensor,
        rope: Option<&Rope>,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (q, k, v) = self.attn.qkv(&self.norm1.forward(x)?, rope)?;
        let a = self.attn.attend(&q, &k, &v, mask)?;
        let x = (x + a.broadcast_mul(&self.ls1)?)?;
        self.mlp_branch(&x)
    }

    /// One streaming step: the new tokens attend (without mask) to the cached keys and values
    /// and to their own; their keys and values are then appended to `cache` as one entry.
    pub fn forward_cached(
        &self,
        x: &Tensor,
        rope: Option<&Rope>,
        cache: &mut KvCache,
    ) -> Result<Tensor> {
        let (q, k, v) = self.attn.qkv(&self.norm1.forward(x)?, rope)?;
        let mut ks: Vec<&Tensor> = cache.entries.iter().map(|(k, _)| k).collect();
        let mut vs: Vec<&Tensor> = cache.entries.iter().map(|(_, v)| v).collect();
        ks.push(&k);
        vs.push(&v);
        let (kk, vv) = (Tensor::cat(&ks, 2)?, Tensor::cat(&vs, 2)?);
        let a = self.attn.attend(&q, &kk, &vv, None)?;
        cache.entries.push((k, v));
        let x = (x + a.broadcast_mul(&self.ls1)?)?;
        self.mlp_branch(&x)
    }
}
