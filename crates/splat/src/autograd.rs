//! candle autograd adapter for the CPU rasterizer: a [`candle_core::CustomOp2`] whose backward is
//! [`crate::render_backward`], so Gaussians and the camera pose can be optimised with candle.
//!
//! The per-Gaussian parameters are concatenated into one `[N, 11 + 3K]` tensor and the pose and
//! background into one `[19]` tensor (candle custom ops take at most three inputs); `cat` and
//! `narrow` carry the gradients back to the caller's tensors. Only CPU float32 tensors are accepted.

use crate::camera::Camera;
use crate::gaussians::{num_sh_coeffs, Gaussians};
use crate::render::{render, render_backward, Cotangents, Render, RenderSettings};
use candle_core::{backend::BackendStorage, CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};
use std::sync::Mutex;

/// Rendered images as tensors.
#[derive(Clone, Debug)]
pub struct RenderedTensors {
    /// `[H, W, 3]`
    pub rgb: Tensor,
    /// `[H, W]`
    pub alpha: Tensor,
    /// `[H, W]` accumulated depth
    pub depth: Tensor,
}

/// The forward inputs and result, kept for the backward pass.
type Cached = (Gaussians<f32>, Camera<f32>, Render<f32>);

struct RasterOp {
    /// Image size, intrinsics and planes; the pose comes with the inputs.
    lens: Camera<f32>,
    settings: RenderSettings<f32>,
    sh_degree: usize,
    n: usize,
    cache: Mutex<Option<Cached>>,
}

fn cerr(e: impl std::fmt::Display) -> candle_core::Error {
    candle_core::Error::Msg(e.to_string())
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        other => {
            return Err(cerr(format!(
                "rasterize: `{what}` must be f32, got {:?}",
                other.dtype()
            )))
        }
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => Err(cerr(format!("rasterize: `{what}` must be contiguous"))),
    }
}

impl RasterOp {
    fn unpack(
        &self,
        packed: &[f32],
        extras: &[f32],
    ) -> candle_core::Result<(Gaussians<f32>, Camera<f32>)> {
        let k = num_sh_coeffs(self.sh_degree);
        let p = 11 + 3 * k;
        if packed.len() != self.n * p || extras.len() != 19 {
            return Err(cerr("rasterize: packed inputs have the wrong size"));
        }
        let mut g = Gaussians::empty(self.sh_degree);
        for row in packed.chunks_exact(p) {
            g.means.extend_from_slice(&row[0..3]);
            g.quats_wxyz.extend_from_slice(&row[3..7]);
            g.log_scales.extend_from_slice(&row[7..10]);
            g.opacity_logits.push(row[10]);
            g.sh.extend_from_slice(&row[11..]);
        }
        let mut v = [[0f32; 4]; 4];
        for i in 0..4 {
            v[i].copy_from_slice(&extras[4 * i..4 * i + 4]);
        }
        let mut cam = self.lens.clone();
        cam.cam_from_world = v;
        Ok((g, cam))
    }

    fn settings_with_bg(&self, extras: &[f32]) -> RenderSettings<f32> {
        let mut s = self.settings.clone();
        s.background = [extras[16], extras[17], extras[18]];
        s
    }
}

impl CustomOp2 for RasterOp {
    fn name(&self) -> &'static str {
        "nemosplat-rasterize"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let packed = contiguous_f32(s1, l1, "gaussians")?;
        let extras = contiguous_f32(s2, l2, "pose/background")?;
        let (g, cam) = self.unpack(packed, extras)?;
        let settings = self.settings_with_bg(extras);
        let r = render(&g, &cam, &settings).map_err(cerr)?;
        let n = cam.width * cam.height;
        let mut out = Vec::with_capacity(5 * n);
        for p in 0..n {
            out.extend_from_slice(&r.rgb[3 * p..3 * p + 3]);
            out.push(r.alpha[p]);
            out.push(r.depth[p]);
        }
        if let Ok(mut c) = self.cache.lock() {
            *c = Some((g, cam, r));
        }
        Ok((
            CpuStorage::F32(out),
            Shape::from((self.lens.height, self.lens.width, 5)),
        ))
    }

    fn bwd(
        &self,
        arg1: &Tensor,
        arg2: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let extras: Vec<f32> = arg2.to_dtype(DType::F32)?.to_vec1()?;
        let cached = self.cache.lock().ok().and_then(|mut c| c.take());
        let (g, cam, fwd) = match cached {
            Some(c) => c,
            None => {
                let packed: Vec<f32> = arg1.flatten_all()?.to_vec1()?;
                let (g, cam) = self.unpack(&packed, &extras)?;
                let r = render(&g, &cam, &self.settings_with_bg(&extras)).map_err(cerr)?;
                (g, cam, r)
            }
        };
        let gr: Vec<f32> = grad_res.flatten_all()?.to_vec1()?;
        let n = cam.width * cam.height;
        let mut v_rgb = Vec::with_capacity(3 * n);
        let mut v_a = Vec::with_capacity(n);
        let mut v_d = Vec::with_capacity(n);
        for p in gr.chunks_exact(5) {
            v_rgb.extend_from_slice(&p[0..3]);
            v_a.push(p[3]);
            v_d.push(p[4]);
        }
        let cot = Cotangents {
            rgb: Some(&v_rgb),
            alpha: Some(&v_a),
            depth: Some(&v_d),
            depth_expected: None,
        };
        let settings = self.settings_with_bg(&extras);
        let grads = render_backward(&g, &cam, &settings, &fwd, &cot).map_err(cerr)?;
        let k3 = 3 * num_sh_coeffs(self.sh_degree);
        let p = 11 + k3;
        let mut packed = Vec::with_capacity(self.n * p);
        for i in 0..self.n {
            packed.extend_from_slice(&grads.means[3 * i..3 * i + 3]);
            packed.extend_from_slice(&grads.quats_wxyz[4 * i..4 * i + 4]);
            packed.extend_from_slice(&grads.log_scales[3 * i..3 * i + 3]);
            packed.push(grads.opacity_logits[i]);
            packed.extend_from_slice(&grads.sh[k3 * i..k3 * (i + 1)]);
        }
        let mut ex: Vec<f32> = grads.cam_from_world.iter().flatten().copied().collect();
        ex.extend_from_slice(&grads.background);
        let g1 = Tensor::from_vec(packed, (self.n, p), arg1.device())?;
        let g2 = Tensor::from_vec(ex, 19, arg2.device())?;
        Ok((Some(g1), Some(g2)))
    }
}

/// Differentiable rasterization of candle tensors.
///
/// Shapes: `means [N,3]`, `quats_wxyz [N,4]`, `log_scales [N,3]`, `opacity_logits [N]`,
/// `sh [N,K,3]`, `background [3]`, `cam_from_world [4,4]`; all f32 on the CPU. `lens` gives the
/// image size, intrinsics and near / far planes; its own `cam_from_world` is not used (the pose
/// is the tensor input, so it gets a gradient).
#[allow(clippy::too_many_arguments)]
pub fn rasterize(
    means: &Tensor,
    quats_wxyz: &Tensor,
    log_scales: &Tensor,
    opacity_logits: &Tensor,
    sh: &Tensor,
    background: &Tensor,
    cam_from_world: &Tensor,
    lens: &Camera<f32>,
    settings: &RenderSettings<f32>,
) -> candle_core::Result<RenderedTensors> {
    let n = means.dim(0)?;
    let check = |t: &Tensor, what: &str, dims: &[usize]| -> candle_core::Result<()> {
        if t.dims() != dims {
            return Err(cerr(format!(
                "rasterize: `{what}` must be {dims:?}, got {:?}",
                t.dims()
            )));
        }
        if t.dtype() != DType::F32 {
            return Err(cerr(format!(
                "rasterize: `{what}` must be f32, got {:?}",
                t.dtype()
            )));
        }
        Ok(())
    };
    let k = if sh.rank() == 3 { sh.dim(1)? } else { 0 };
    let degree = (0..=4).find(|&d| num_sh_coeffs(d) == k).ok_or_else(|| {
        cerr(format!(
            "rasterize: `sh` must be [N, K, 3] with K in 1,4,9,16,25, got {:?}",
            sh.dims()
        ))
    })?;
    check(means, "means", &[n, 3])?;
    check(quats_wxyz, "quats_wxyz", &[n, 4])?;
    check(log_scales, "log_scales", &[n, 3])?;
    check(opacity_logits, "opacity_logits", &[n])?;
    check(sh, "sh", &[n, k, 3])?;
    check(background, "background", &[3])?;
    check(cam_from_world, "cam_from_world", &[4, 4])?;
    let packed = Tensor::cat(
        &[
            means.clone(),
            quats_wxyz.clone(),
            log_scales.clone(),
            opacity_logits.unsqueeze(1)?,
            sh.flatten_from(1)?,
        ],
        1,
    )?
    .contiguous()?;
    let extras =
        Tensor::cat(&[cam_from_world.flatten_all()?, background.clone()], 0)?.contiguous()?;
    let op = RasterOp {
        lens: lens.clone(),
        settings: settings.clone(),
        sh_degree: degree,
        n,
        cache: Mutex::new(None),
    };
    let out = packed.apply_op2(&extras, op)?;
    Ok(RenderedTensors {
        rgb: out.narrow(2, 0, 3)?,
        alpha: out.narrow(2, 3, 1)?.squeeze(2)?,
        depth: out.narrow(2, 4, 1)?.squeeze(2)?,
    })
}
