//! The DPT depth head (paper, Geometry Estimator: "a DPT head regresses depth and confidence";
//! StreamVGGT `DPTHead` with `activation="exp", conf_activation="expp1"`, `streamvggt/README.md`
//! section 6): four token layers projected and resized to four scales, fused coarse to fine by
//! RefineNet blocks (bilinear `align_corners=True`), a UV position embedding added after the
//! projections and after the final upsample, and `depth = exp`, `conf = 1 + exp`.
//! The residual units reproduce the reference's in-place ReLU: `RCU(x) = ... + relu(x)`.

use crate::checkpoint::Vb;
use crate::nn::block::layer_norm;
use crate::nn::interp::bilinear_resize;
use crate::nn::ops::LayerNorm;
use crate::streamvggt::config::GeometryConfig;
use crate::Result;
use candle_core::Tensor;

/// A 2D convolution (PyTorch weight layout `[out, in, k, k]`).
#[derive(Clone, Debug)]
pub struct Conv {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub stride: usize,
    pub padding: usize,
}

impl Conv {
    /// Loads `weight [cout, cin, k, k]` (and `bias`) at `vb`.
    pub fn load(
        vb: &Vb,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        padding: usize,
        bias: bool,
    ) -> Result<Self> {
        Ok(Conv {
            weight: vb.get("weight", &[cout, cin, k, k])?,
            bias: if bias {
                Some(vb.get("bias", &[cout])?)
            } else {
                None
            },
            stride,
            padding,
        })
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::nn::conv::conv2d(
            x,
            &self.weight,
            self.bias.as_ref(),
            self.padding,
            self.stride,
        )
    }
}

/// `resize_layers[i]`: transposed convolutions (x4, x2), identity, strided convolution (/2).
#[derive(Clone, Debug)]
pub enum Resize {
    Up {
        weight: Tensor,
        bias: Tensor,
        stride: usize,
    },
    Identity,
    Down(Conv),
}

impl Resize {
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Resize::Up {
                weight,
                bias,
                stride,
            } => {
                let y = x.conv_transpose2d(weight, 0, 0, *stride, 1)?;
                Ok(y.broadcast_add(&bias.reshape((1, bias.dim(0)?, 1, 1))?)?)
            }
            Resize::Identity => Ok(x.clone()),
            Resize::Down(c) => c.forward(x),
        }
    }
}

/// `ResidualConvUnit`: `conv2(relu(conv1(relu(x)))) + relu(x)` (the in-place ReLU).
#[derive(Clone, Debug)]
pub struct Rcu {
    pub conv1: Conv,
    pub conv2: Conv,
}

impl Rcu {
    fn load(vb: &Vb, f: usize) -> Result<Self> {
        Ok(Rcu {
            conv1: Conv::load(&vb.pp("conv1"), f, f, 3, 1, 1, true)?,
            conv2: Conv::load(&vb.pp("conv2"), f, f, 3, 1, 1, true)?,
        })
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let r = x.relu()?;
        Ok((self.conv2.forward(&self.conv1.forward(&r)?.relu()?)? + r)?)
    }
}

/// `FeatureFusionBlock`: `out_conv(resize(RCU2(x0 + RCU1(x1))))`.
#[derive(Clone, Debug)]
pub struct Fusion {
    pub rcu1: Option<Rcu>,
    pub rcu2: Rcu,
    pub out_conv: Conv,
}

impl Fusion {
    fn load(vb: &Vb, f: usize, residual: bool) -> Result<Self> {
        Ok(Fusion {
            rcu1: if residual {
                Some(Rcu::load(&vb.pp("resConfUnit1"), f)?)
            } else {
                None
            },
            rcu2: Rcu::load(&vb.pp("resConfUnit2"), f)?,
            out_conv: Conv::load(&vb.pp("out_conv"), f, f, 1, 1, 0, true)?,
        })
    }
    /// Fuses and resizes to `size` (or x2).
    pub fn forward(
        &self,
        x0: &Tensor,
        x1: Option<&Tensor>,
        size: Option<(usize, usize)>,
    ) -> Result<Tensor> {
        let mut o = x0.clone();
        if let (Some(r), Some(x1)) = (&self.rcu1, x1) {
            o = (o + r.forward(x1)?)?;
        }
        let o = self.rcu2.forward(&o)?;
        let (_, _, h, w) = o.dims4()?;
        let (th, tw) = size.unwrap_or((2 * h, 2 * w));
        self.out_conv.forward(&bilinear_resize(&o, th, tw)?)
    }
}

/// The DPT head's parameters.
#[derive(Clone, Debug)]
pub struct DptHead {
    pub norm: LayerNorm,
    pub projects: Vec<Conv>,
    pub resize: Vec<Resize>,
    pub layer_rn: Vec<Conv>,
    pub refine: Vec<Fusion>,
    pub output_conv1: Conv,
    pub output_conv2a: Conv,
    pub output_conv2b: Conv,
    /// AnySplat's `input_merger`: `relu(conv7x7(image))` added after the final upsample.
    pub input_merger: Option<Conv>,
    pub layer_idx: [usize; 4],
    pub patch: usize,
}

/// The sizes of a DPT head.
#[derive(Clone, Debug, PartialEq)]
pub struct DptSpec {
    pub features: usize,
    pub out_channels: [usize; 4],
    pub layer_idx: [usize; 4],
    /// Channels of `output_conv1` (features / 2 in both references).
    pub head_features_1: usize,
    pub head_features_2: usize,
    pub output_dim: usize,
    /// Whether the head has AnySplat's `input_merger` (7x7 conv on the [0, 1] image).
    pub input_merger: bool,
}

/// The UV position embedding `[C, h, w]` (`create_uv_grid` + `position_grid_to_embed`, omega_0
/// 100), for an image of aspect `aspect = W / H`, times `0.1`.
pub fn uv_embed(c: usize, h: usize, w: usize, aspect: f64, like: &Tensor) -> Result<Tensor> {
    let diag = (aspect * aspect + 1.0).sqrt();
    let (sx, sy) = ((aspect / diag) as f32, (1.0 / diag) as f32);
    let lin = |span: f32, n: usize| -> Vec<f32> {
        let lo = -span * (n as f32 - 1.0) / n as f32;
        let hi = span * (n as f32 - 1.0) / n as f32;
        if n == 1 {
            return vec![lo];
        }
        let step = (hi - lo) / (n as f32 - 1.0);
        // torch.linspace: the first half counts up from `lo`, the second down from `hi`.
        (0..n)
            .map(|i| {
                if i < n / 2 {
                    lo + step * i as f32
                } else {
                    hi - step * (n - 1 - i) as f32
                }
            })
            .collect()
    };
    let (us, vs) = (lin(sx, w), lin(sy, h));
    let q = c / 4;
    let omega: Vec<f32> = (0..q)
        .map(|k| (1.0 / 100f64.powf(k as f64 / q as f64)) as f32)
        .collect();
    let mut out = vec![0f32; c * h * w];
    for y in 0..h {
        for x in 0..w {
            for (k, &om) in omega.iter().enumerate() {
                let (a, b) = (us[x] * om, vs[y] * om);
                let vals = [a.sin(), a.cos(), b.sin(), b.cos()];
                for (part, v) in vals.iter().enumerate() {
                    out[((part * q + k) * h + y) * w + x] = v * 0.1;
                }
            }
        }
    }
    Ok(Tensor::from_vec(out, (c, h, w), like.device())?.to_dtype(like.dtype())?)
}

impl DptHead {
    /// Loads `depth_head.*` (output 2 channels: depth, confidence).
    pub fn load(vb: &Vb, cfg: &GeometryConfig) -> Result<Self> {
        let p = &cfg.dpt;
        let spec = DptSpec {
            features: p.features,
            out_channels: p.out_channels,
            layer_idx: p.layer_idx,
            head_features_1: p.features / 2,
            head_features_2: p.head_features_2,
            output_dim: 2,
            input_merger: false,
        };
        Self::load_spec(vb, 2 * cfg.embed_dim, &spec, cfg.patch_size)
    }

    /// Loads a DPT head of any size reading `dim_in`-wide tokens.
    pub fn load_spec(vb: &Vb, dim_in: usize, p: &DptSpec, patch: usize) -> Result<Self> {
        let d = dim_in;
        let oc = p.out_channels;
        let f = p.features;
        let projects = (0..4)
            .map(|i| Conv::load(&vb.pp("projects").pp(i), d, oc[i], 1, 1, 0, true))
            .collect::<Result<Vec<_>>>()?;
        let rl = vb.pp("resize_layers");
        let resize = vec![
            Resize::Up {
                weight: rl.pp(0).get("weight", &[oc[0], oc[0], 4, 4])?,
                bias: rl.pp(0).get("bias", &[oc[0]])?,
                stride: 4,
            },
            Resize::Up {
                weight: rl.pp(1).get("weight", &[oc[1], oc[1], 2, 2])?,
                bias: rl.pp(1).get("bias", &[oc[1]])?,
                stride: 2,
            },
            Resize::Identity,
            Resize::Down(Conv::load(&rl.pp(3), oc[3], oc[3], 3, 2, 1, true)?),
        ];
        let sc = vb.pp("scratch");
        let layer_rn = (0..4)
            .map(|i| {
                Conv::load(
                    &sc.pp(format!("layer{}_rn", i + 1)),
                    oc[i],
                    f,
                    3,
                    1,
                    1,
                    false,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let refine = (0..4)
            .map(|i| Fusion::load(&sc.pp(format!("refinenet{}", i + 1)), f, i != 3))
            .collect::<Result<Vec<_>>>()?;
        let h1 = p.head_features_1;
        let input_merger = if p.input_merger {
            Some(Conv::load(
                &vb.pp("input_merger").pp(0),
                3,
                h1,
                7,
                1,
                3,
                true,
            )?)
        } else {
            None
        };
        Ok(DptHead {
            norm: layer_norm(&vb.pp("norm"), d, 1e-5)?,
            projects,
            resize,
            layer_rn,
            refine,
            output_conv1: Conv::load(&sc.pp("output_conv1"), f, h1, 3, 1, 1, true)?,
            output_conv2a: Conv::load(
                &sc.pp("output_conv2").pp(0),
                h1,
                p.head_features_2,
                3,
                1,
                1,
                true,
            )?,
            output_conv2b: Conv::load(
                &sc.pp("output_conv2").pp(2),
                p.head_features_2,
                p.output_dim,
                1,
                1,
                0,
                true,
            )?,
            input_merger,
            layer_idx: p.layer_idx,
            patch,
        })
    }

    /// The four resized feature maps (`resize_layers[i]` outputs) for frames
    /// `tokens[l]: [B, S, 5 + P, 2C]`.
    pub fn features(
        &self,
        tokens: &[Tensor],
        start: usize,
        img_h: usize,
        img_w: usize,
    ) -> Result<Vec<Tensor>> {
        let (h, w) = (img_h / self.patch, img_w / self.patch);
        let aspect = img_w as f64 / img_h as f64;
        let mut out = Vec::with_capacity(4);
        for (i, &l) in self.layer_idx.iter().enumerate() {
            let t = &tokens[l];
            let (b, s, n, d) = t.dims4()?;
            let x = t
                .narrow(2, start, n - start)?
                .reshape((b * s, n - start, d))?;
            let x = self.norm.forward(&x)?;
            let x = x.transpose(1, 2)?.reshape((b * s, d, h, w))?.contiguous()?;
            let x = self.projects[i].forward(&x)?;
            let c = x.dim(1)?;
            let x = x.broadcast_add(&uv_embed(c, h, w, aspect, &x)?.unsqueeze(0)?)?;
            out.push(self.resize[i].forward(&x)?);
        }
        Ok(out)
    }

    /// Raw output `[BS, output_dim, H, W]` from the four feature maps; `images: [BS, 3, H, W]`
    /// in [0, 1] feed the input merger when the head has one.
    pub fn fuse(
        &self,
        feats: &[Tensor],
        img_h: usize,
        img_w: usize,
        images: Option<&Tensor>,
    ) -> Result<Tensor> {
        let rn: Vec<Tensor> = feats
            .iter()
            .zip(&self.layer_rn)
            .map(|(f, c)| c.forward(f))
            .collect::<Result<_>>()?;
        let size = |t: &Tensor| -> Result<(usize, usize)> {
            let (_, _, h, w) = t.dims4()?;
            Ok((h, w))
        };
        let o = self.refine[3].forward(&rn[3], None, Some(size(&rn[2])?))?;
        let o = self.refine[2].forward(&o, Some(&rn[2]), Some(size(&rn[1])?))?;
        let o = self.refine[1].forward(&o, Some(&rn[1]), Some(size(&rn[0])?))?;
        let o = self.refine[0].forward(&o, Some(&rn[0]), None)?;
        let o = self.output_conv1.forward(&o)?;
        let (h, w) = (
            img_h / self.patch * self.patch,
            img_w / self.patch * self.patch,
        );
        let mut o = bilinear_resize(&o, h, w)?;
        if let Some(m) = &self.input_merger {
            let img = images.ok_or_else(|| {
                crate::ModelError::Invalid("this DPT head needs the images".into())
            })?;
            o = (o + m.forward(img)?.relu()?)?;
        }
        let c = o.dim(1)?;
        let o =
            o.broadcast_add(&uv_embed(c, h, w, img_w as f64 / img_h as f64, &o)?.unsqueeze(0)?)?;
        self.output_conv2b
            .forward(&self.output_conv2a.forward(&o)?.relu()?)
    }

    /// Depth `[B, S, H, W, 1]` (exp) and confidence `[B, S, H, W]` (1 + exp) of the frames.
    pub fn forward(
        &self,
        tokens: &[Tensor],
        start: usize,
        img_h: usize,
        img_w: usize,
    ) -> Result<(Tensor, Tensor)> {
        let (b, s) = (tokens[0].dim(0)?, tokens[0].dim(1)?);
        let raw = self.fuse(
            &self.features(tokens, start, img_h, img_w)?,
            img_h,
            img_w,
            None,
        )?;
        let (_, _, h, w) = raw.dims4()?;
        let depth = raw
            .narrow(1, 0, 1)?
            .exp()?
            .permute((0, 2, 3, 1))?
            .reshape((b, s, h, w, 1))?;
        let conf = (raw.narrow(1, 1, 1)?.exp()? + 1.0)?.reshape((b, s, h, w))?;
        Ok((depth, conf))
    }
}
