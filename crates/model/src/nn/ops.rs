//! The differentiable building blocks, composed from candle primitives that have a backward pass
//! (candle's fused `LayerNorm`, `softmax_last_dim` and `rope` drop gradients): linear layers with
//! pre-transposed weights, LayerNorm, softmax, multi-head attention, GELU (erf) MLPs.

use crate::Result;
use candle_core::{DType, Tensor, Var, D};

/// `x @ w^T + b` with `w: [out, in]` stored transposed (`wt: [in, out]`, contiguous) because
/// candle multiplies faster by a contiguous right-hand side.
#[derive(Clone, Debug)]
pub struct Linear {
    pub wt: Tensor,
    pub bias: Option<Tensor>,
    /// A low-rank adapter added to the output ([`Lora`]; `lora::attach` adds them).
    pub lora: Option<Lora>,
}

impl Linear {
    /// From a PyTorch-layout weight `[out, in]`.
    /// A weight that is not contiguous (a stride-0 placeholder from
    /// [`crate::checkpoint::ShapeRecorder`]) is kept as a view instead of being materialised.
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Result<Self> {
        let wt = weight.t()?;
        let wt = if weight.is_contiguous() {
            wt.contiguous()?
        } else {
            wt
        };
        Ok(Linear {
            wt,
            bias,
            lora: None,
        })
    }

    /// Input and output widths.
    pub fn dims(&self) -> Result<(usize, usize)> {
        Ok(self.wt.dims2()?)
    }

    /// `x: [..., in] -> [..., out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = match x.rank() {
            2 => x.matmul(&self.wt)?,
            _ => {
                let dims = x.dims().to_vec();
                let (_, out) = self.wt.dims2()?;
                let rows: usize = dims[..dims.len() - 1].iter().product();
                let mut shape = dims[..dims.len() - 1].to_vec();
                shape.push(out);
                x.reshape((rows, dims[dims.len() - 1]))?
                    .matmul(&self.wt)?
                    .reshape(shape)?
            }
        };
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        Ok(match &self.lora {
            Some(l) => (y + l.forward(x)?)?,
            None => y,
        })
    }

    /// Every parameter tensor (weight, bias; not the adapter).
    pub fn tensors_mut(&mut self) -> Vec<&mut Tensor> {
        let mut v = vec![&mut self.wt];
        if let Some(b) = &mut self.bias {
            v.push(b);
        }
        v
    }
}

/// The low-rank adapter of one linear layer (LoRA, Hu et al. 2021): `(alpha / r) B A x`.
#[derive(Clone, Debug)]
pub struct Lora {
    pub a: Var,
    pub b: Var,
    pub scale: f64,
}

impl Lora {
    /// `(alpha / r) (x A^T) B^T` for `x: [..., in]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let input = dims[dims.len() - 1];
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let h = x.reshape((rows, input))?.matmul(&self.a.as_tensor().t()?)?;
        let y = (h.matmul(&self.b.as_tensor().t()?)? * self.scale)?;
        let mut shape = dims[..dims.len() - 1].to_vec();
        shape.push(self.b.dim(0)?);
        Ok(y.reshape(shape)?)
    }
}

/// LayerNorm over the last dimension, composed (mean and biased variance, as torch).
#[derive(Clone, Debug)]
pub struct LayerNorm {
    pub weight: Option<Tensor>,
    pub bias: Option<Tensor>,
    pub eps: f64,
}

impl LayerNorm {
    /// Its affine parameters.
    pub fn tensors_mut(&mut self) -> Vec<&mut Tensor> {
        self.weight.iter_mut().chain(self.bias.iter_mut()).collect()
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let y = xc.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        let y = match &self.weight {
            Some(w) => y.broadcast_mul(w)?,
            None => y,
        };
        Ok(match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        })
    }
}

/// Softmax over the last dimension, composed (max-subtracted).
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&m)?.exp()?;
    Ok(e.broadcast_div(&e.sum_keepdim(D::Minus1)?)?)
}

/// Scaled dot-product attention `softmax(q k^T * scale + mask) v`.
/// `q: [B, H, Nq, d]`, `k, v: [B, H, Nk, d]`, `mask: [Nq, Nk]` additive (or none).
pub fn sdpa(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    let d = q.dim(D::Minus1)?;
    let scale = 1.0 / (d as f64).sqrt();
    let s = (q.contiguous()?.matmul(&k.t()?.contiguous()?)? * scale)?;
    let s = match mask {
        Some(m) => s.broadcast_add(m)?,
        None => s,
    };
    Ok(softmax_last(&s)?.matmul(&v.contiguous()?)?)
}

/// The block-causal mask of `frames` frames of `n` tokens: 0 where the key's frame is not after
/// the query's, `f32::MIN` (torch's `finfo.min`) elsewhere. `[frames * n, frames * n]`.
pub fn block_causal_mask(
    frames: usize,
    n: usize,
    dtype: DType,
    dev: &candle_core::Device,
) -> Result<Tensor> {
    let t = frames * n;
    let mut m = vec![0f32; t * t];
    for q in 0..t {
        for k in 0..t {
            if k / n > q / n {
                m[q * t + k] = f32::MIN;
            }
        }
    }
    Ok(Tensor::from_vec(m, (t, t), dev)?.to_dtype(dtype)?)
}

/// `fc2(gelu_erf(fc1(x)))`.
#[derive(Clone, Debug)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl Mlp {
    /// `fc1` and `fc2` parameters.
    pub fn tensors_mut(&mut self) -> Vec<&mut Tensor> {
        let mut v = self.fc1.tensors_mut();
        v.extend(self.fc2.tensors_mut());
        v
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(x)?.gelu_erf()?)
    }
}

/// Differentiable sigmoid composed as `(tanh(x / 2) + 1) / 2` (candle's fused op lacks a
/// backward on some paths). Stable for any logit: the form `1 / (1 + e^-x)` gives a NaN
/// gradient (inf / inf) once a logit passes about -88, which a mask head trained with a large
/// learning rate reaches.
pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    Ok((((x * 0.5)?.tanh()? + 1.0)? * 0.5)?)
}
