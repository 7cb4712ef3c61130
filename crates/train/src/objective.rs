//! One training step's objective for a stage (paper, Implementation Details: "Stage 1 optimizes
//! the Promptable Dynamic Disentangler ... Stage 2 ... the full pipeline ... the visual backbone
//! is frozen and LoRA is applied").
//!
//! Our `small` model has no pre-trained backbone to freeze (the paper starts from StreamVGGT's
//! weights, which exist only for `full`), so a [`Stage::Geometry`] stage comes first and stands
//! in for that pre-training: the backbone, camera and depth heads learn `L_geo` against the
//! teacher (the dataset's poses and depth, or a StreamVGGT checkpoint). With the public
//! checkpoint loaded, that stage is skipped and the schedule is exactly the paper's.
//!
//! The rendering terms of stage 2 (`L_phys-render`, `L_dc`, `L_J`) render each frame of the
//! clip from the Gaussians of every frame of the clip, placed by the teacher's relative poses:
//! other frames' Gaussians with their opacity scaled by `1 - P_dyn` and `1 - P_water`
//! (detached: the soft form of the partition, which trains nothing of the masks), the frame's
//! own at full opacity minus water, every second pixel, rendered at half resolution (what two
//! CPU cores afford), degree-0 colour.

use crate::clips::Clip;
use crate::losses::*;
use crate::{Result, TrainError};
use candle_core::{DType, Device, Tensor};
use nemosplat_model::net::{ClipOutput, Heads, NemoSplatNet};
use nemosplat_splat::autograd::rasterize;
use nemosplat_splat::RenderSettings;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A training stage.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Backbone + camera + depth heads on `L_geo` (the stand-in for StreamVGGT pre-training).
    Geometry,
    /// Stage 1: the disentangler alone on `L_dyn + L_wat + L_sem`.
    Disentangler,
    /// Stage 2: every head, LoRA on the frozen backbone, `L_geo + masks + L_render`.
    Full,
}

impl Stage {
    /// Key prefixes of the parameters the stage trains.
    pub fn trainable_prefixes(self) -> Vec<String> {
        let v: &[&str] = match self {
            Stage::Geometry => &["aggregator.", "camera_head.", "depth_head."],
            Stage::Disentangler => &["disentangler."],
            Stage::Full => &[
                "camera_head.",
                "depth_head.",
                "gaussian_param_head.",
                "disentangler.",
                "media_head.",
            ],
        };
        v.iter().map(|s| s.to_string()).collect()
    }

    /// Whether the stage trains LoRA adapters on the aggregator.
    pub fn uses_lora(self) -> bool {
        self == Stage::Full
    }
}

/// Fixed inputs of the objective besides the clip.
#[derive(Debug)]
pub struct Objective<'a> {
    pub weights: LossWeights,
    /// Unit text embeddings `[K, E]` of the global classes (0: background).
    pub class_text: &'a Tensor,
    /// `W_bound [h, w]`.
    pub w_bound: &'a Tensor,
    pub lpips: Option<&'a nemosplat_eval::lpips::Lpips>,
    /// Transmission clamp of `L_J`'s restoration.
    pub t_min: f64,
}

/// The total loss and its terms (unweighted values, for the log).
#[derive(Debug)]
pub struct StepLoss {
    pub total: Tensor,
    pub terms: BTreeMap<String, f64>,
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

struct Acc {
    total: Option<Tensor>,
    terms: BTreeMap<String, f64>,
}

impl Acc {
    fn add(&mut self, name: &str, weight: f64, t: Tensor) -> Result<()> {
        let v = scalar(&t)?;
        if !v.is_finite() {
            return Err(TrainError::Invalid(format!("loss term {name} is {v}")));
        }
        self.terms.insert(name.to_string(), v);
        if weight != 0.0 {
            let w = (t * weight)?;
            self.total = Some(match self.total.take() {
                None => w,
                Some(s) => (s + w)?,
            });
        }
        Ok(())
    }
}

/// Rows and columns 0, 2, 4, ... of `[S, H, W, ...]`.
fn half(t: &Tensor) -> Result<Tensor> {
    let (h, w) = (t.dim(1)?, t.dim(2)?);
    let idx = |n: usize| {
        Tensor::from_vec(
            (0..n).step_by(2).map(|i| i as u32).collect::<Vec<_>>(),
            n.div_ceil(2),
            &Device::Cpu,
        )
    };
    Ok(t.contiguous()?
        .index_select(&idx(h)?, 1)?
        .contiguous()?
        .index_select(&idx(w)?, 2)?)
}

fn logit(p: &Tensor) -> Result<Tensor> {
    let p = p.clamp(1e-6, 1.0 - 1e-6)?;
    Ok(p.log()?.sub(&p.affine(-1.0, 1.0)?.log()?)?)
}

/// The clip's forward pass and the stage's loss.
pub fn clip_loss(
    net: &NemoSplatNet,
    clip: &Clip,
    stage: Stage,
    obj: &Objective,
    teacher: Option<&TeacherTargets>,
) -> Result<StepLoss> {
    let heads = Heads {
        gaussian: stage == Stage::Full,
        disentangler: stage != Stage::Geometry,
        media: stage == Stage::Full,
    };
    let out = net.forward_clip(&clip.images, heads)?;
    let w = &obj.weights;
    let mut acc = Acc {
        total: None,
        terms: BTreeMap::new(),
    };
    let (s, h, wd) = clip.depth.dims3()?;
    let depth = out.geometry.depth.reshape((s, h, wd))?;
    if matches!(stage, Stage::Geometry | Stage::Full) {
        let pose = out.geometry.pose_enc()?.reshape((s, 9))?;
        let (t_pose, t_depth, t_conf) = match teacher {
            Some(t) => (&t.pose_enc, &t.depth, &t.conf),
            None => (&clip.pose_enc, &clip.depth, &clip.depth_valid),
        };
        // Every camera-head iteration is supervised, as VGGT trains it.
        let mut lpt = l_pt(&pose, t_pose, w.huber_delta)?;
        let iters = &out.geometry.pose_iterations;
        if iters.len() > 1 {
            for p in &iters[..iters.len() - 1] {
                lpt = (lpt + l_pt(&p.reshape((s, 9))?, t_pose, w.huber_delta)?)?;
            }
            lpt = (lpt / iters.len() as f64)?;
        }
        acc.add("pt", w.pt, lpt)?;
        acc.add(
            "dt",
            w.dt,
            l_dt(
                &depth,
                t_depth,
                t_conf,
                Some(&clip.depth_valid),
                w.huber_delta,
            )?,
        )?;
        acc.add(
            "ssi",
            w.ssi,
            l_ssi(&depth, &clip.depth, Some(&clip.depth_valid))?,
        )?;
    }
    if let Some(d) = &out.disentangler {
        acc.add(
            "dyn",
            w.dyn_mask,
            l_dyn(&d.dynamic_prob, &clip.dynamic, w.dyn_pos_weight_max)?,
        )?;
        acc.add(
            "wat",
            w.wat_mask,
            l_wat(&d.water_prob, &clip.water, obj.w_bound)?,
        )?;
        acc.add(
            "sem",
            w.sem,
            l_sem(&d.embedding, obj.class_text, &clip.classes, None)?,
        )?;
    }
    if stage == Stage::Full {
        render_terms(&out, clip, &depth, obj, &mut acc)?;
    }
    let total = acc
        .total
        .ok_or_else(|| TrainError::Invalid("the stage has no loss term with a weight".into()))?;
    acc.terms.insert("total".into(), scalar(&total)?);
    Ok(StepLoss {
        total,
        terms: acc.terms,
    })
}

/// Targets from a teacher network (a StreamVGGT checkpoint through our geometry network), in
/// the clip's normalised units.
#[derive(Debug)]
pub struct TeacherTargets {
    pub pose_enc: Tensor,
    pub depth: Tensor,
    pub conf: Tensor,
}

/// Runs the teacher on the clip (no gradient) and rescales its depth and translations to the
/// clip's unit mean depth (the teacher's own scale is arbitrary).
pub fn teacher_targets(
    teacher: &nemosplat_model::GeometryNet,
    clip: &Clip,
) -> Result<TeacherTargets> {
    let o = teacher.forward_batch(&clip.images)?;
    let (s, h, w) = clip.depth.dims3()?;
    let depth = o.depth.reshape((s, h, w))?.detach();
    let mean = scalar(&depth.mul(&clip.depth_valid)?.sum_all()?)?
        / scalar(&clip.depth_valid.sum_all()?)?.max(1.0);
    let k = 1.0 / mean.max(1e-6);
    let pose = o.pose_enc()?.reshape((s, 9))?.detach();
    let t = (pose.narrow(1, 0, 3)? * k)?;
    let pose = Tensor::cat(&[t, pose.narrow(1, 3, 6)?], 1)?;
    Ok(TeacherTargets {
        pose_enc: pose,
        depth: (depth * k)?,
        conf: o.depth_conf.reshape((s, h, w))?.detach(),
    })
}

/// Camera rays `[hh * wh, 3]` (z = 1) of the half grid at full-resolution pixel `(2x, 2y)` of
/// intrinsics `k = [fx, fy, cx, cy]`, no half-pixel offset (AnySplat's unprojection: the same
/// points as `scene::unproject` with `PixelCentre::Integer` at the half grid and `k / 2`).
pub fn half_grid_rays(k: [f32; 4], hh: usize, wh: usize) -> Result<Tensor> {
    let mut rays = Vec::with_capacity(3 * hh * wh);
    for y in 0..hh {
        for x in 0..wh {
            rays.push(((2 * x) as f32 - k[2]) / k[0]);
            rays.push(((2 * y) as f32 - k[3]) / k[1]);
            rays.push(1.0);
        }
    }
    Ok(Tensor::from_vec(rays, (hh * wh, 3), &Device::Cpu)?)
}

/// One frame's Gaussians as differentiable tensors, in the rasterizer's layout.
#[derive(Clone, Debug)]
pub struct FrameGaussians {
    /// `[N, 3]` in the first camera's frame.
    pub means: Tensor,
    /// `[N, 4]` unit, `(w, x, y, z)`.
    pub quats_wxyz: Tensor,
    /// `[N, 3]`.
    pub log_scales: Tensor,
    /// `[N]` in (0, 1) (the training renders multiply them by the partition's keep weights).
    pub opacities: Tensor,
    /// `[N, 1, 3]` degree-0 colour.
    pub sh_dc: Tensor,
}

/// AnySplat's unprojection and activation on tensors (what `scene::unproject` and
/// `GaussianSet::activate` do on slices at inference; `tests/activation_parity.rs` holds the two
/// equal): `raw: [N, C]` Gaussian-head channels, `depth: [N, 1]`, `rays: [N, 3]`,
/// `cam_from_first` = `[R | t]` of this frame. Opacity exponent 0 (inference's), scales
/// `min(0.001 softplus, 0.3)` as logs, colour the degree-0 coefficient (SH mask 1).
pub fn frame_gaussians(
    raw: &Tensor,
    depth: &Tensor,
    rays: &Tensor,
    cam_from_first: &[[f32; 4]; 4],
) -> Result<FrameGaussians> {
    let dev = Device::Cpu;
    let c = raw.dim(1)?;
    let k_sh = (c - 8) / 3; // SH coefficients per channel
    let p_cam = rays.broadcast_mul(depth)?;
    // p_first = R^T (p_cam - t) with cam_j_from_first = [R | t].
    let m = cam_from_first;
    let r = Tensor::from_vec(
        (0..3)
            .flat_map(|a| (0..3).map(move |b| m[a][b]))
            .collect::<Vec<f32>>(),
        (3, 3),
        &dev,
    )?;
    let t = Tensor::from_vec(vec![m[0][3], m[1][3], m[2][3]], (1, 3), &dev)?;
    let q = raw.narrow(1, 4, 4)?; // xyzw
    let qn = (q.sqr()?.sum_keepdim(1)?.sqrt()? + 1e-8)?;
    let q = q.broadcast_div(&qn)?;
    let softplus = nemosplat_model::heads::media_head::softplus(&raw.narrow(1, 1, 3)?)?;
    let dc: Vec<Tensor> = (0..3)
        .map(|ch| raw.narrow(1, 8 + ch * k_sh, 1))
        .collect::<candle_core::Result<_>>()?;
    Ok(FrameGaussians {
        means: p_cam.broadcast_sub(&t)?.matmul(&r)?,
        quats_wxyz: Tensor::cat(&[q.narrow(1, 3, 1)?, q.narrow(1, 0, 3)?], 1)?,
        log_scales: (softplus * 0.001)?.clamp(1e-7, 0.3)?.log()?,
        opacities: nemosplat_model::nn::ops::sigmoid(&raw.narrow(1, 0, 1)?.squeeze(1)?)?,
        sh_dc: Tensor::cat(&dc, 1)?.unsqueeze(1)?,
    })
}

/// `L_phys-render`, `L_dc` and the water terms for every frame of the clip.
fn render_terms(
    out: &ClipOutput,
    clip: &Clip,
    depth: &Tensor,
    obj: &Objective,
    acc: &mut Acc,
) -> Result<()> {
    let w = &obj.weights;
    let (s, h, wd) = depth.dims3()?;
    let (hh, wh) = (h.div_ceil(2), wd.div_ceil(2));
    let missing = |what: &str| TrainError::Invalid(format!("the rendering terms need the {what}"));
    let raw_g = out
        .raw_gaussians
        .as_ref()
        .ok_or_else(|| missing("Gaussian head"))?;
    let dis = out
        .disentangler
        .as_ref()
        .ok_or_else(|| missing("disentangler"))?;
    // No media head (the baked-water ablation): the render is compared with I_raw directly.
    let media = out.media.as_ref();
    let c = raw_g.dim(2)?;
    // [S, H, W, C] raw channels, then the half grid.
    let raw = raw_g.reshape((s, c, h, wd))?.permute((0, 2, 3, 1))?;
    let raw = half(&raw)?.reshape((s, hh * wh, c))?;
    let d_half = half(depth)?; // [S, hh, wh]
    let p_dyn = half(&dis.dynamic_prob)?.detach();
    let p_wat = half(&dis.water_prob)?.detach();
    let k = clip
        .cameras
        .first()
        .ok_or_else(|| missing("clip's cameras"))?
        .k();
    let dev = Device::Cpu;
    let rays = half_grid_rays(k, hh, wh)?;
    let mut means = Vec::with_capacity(s);
    let mut quats = Vec::with_capacity(s);
    let mut log_scales = Vec::with_capacity(s);
    let mut opac_p = Vec::with_capacity(s);
    let mut sh = Vec::with_capacity(s);
    for j in 0..s {
        let d = d_half.get(j)?.reshape((hh * wh, 1))?;
        let g = frame_gaussians(&raw.get(j)?, &d, &rays, &clip.cameras[j].cam_from_world)?;
        means.push(g.means);
        quats.push(g.quats_wxyz);
        log_scales.push(g.log_scales);
        opac_p.push(g.opacities);
        sh.push(g.sh_dc);
    }
    let means_all = Tensor::cat(&means, 0)?;
    let quats_all = Tensor::cat(&quats, 0)?;
    let scales_all = Tensor::cat(&log_scales, 0)?;
    let sh_all = Tensor::cat(&sh, 0)?;
    // The lens of the half-resolution render; each frame's pose is a tensor input.
    let identity = std::array::from_fn(|i| std::array::from_fn(|j| f64::from(u8::from(i == j))));
    let mut lens =
        nemosplat_splat::Camera::<f32>::from_parts(wh, hh, k.map(|v| f64::from(v / 2.0)), identity);
    lens.far = 1e4;
    let settings = RenderSettings::<f32>::default();
    let bg = Tensor::zeros(3, DType::F32, &dev)?;
    // Open water lies this far (normalised units): e^{-beta * far} is 0 for any trained beta.
    let far = 100.0f64;
    // The media head's maps on the half grid, with its per-frame B_inf.
    let water_model = match media {
        Some(m) => Some((half(&m.beta_d)?, half(&m.beta_b)?, &m.b_inf)),
        None => None,
    };
    let i_raw = half(&clip.i_raw)?;
    let water_gt = half(&clip.water)?;
    let mut obs = Vec::with_capacity(s);
    let (mut dc_sum, mut j_sum) = (None::<Tensor>, None::<Tensor>);
    let add = |acc: &mut Option<Tensor>, t: Tensor| -> Result<()> {
        *acc = Some(match acc.take() {
            None => t,
            Some(a) => (a + t)?,
        });
        Ok(())
    };
    for i in 0..s {
        let mut ops = Vec::with_capacity(s);
        for j in 0..s {
            // Open water carries no Gaussians where the formation model paints it (B_inf);
            // with baked water the Gaussians must paint it themselves.
            let not_water = match media {
                Some(_) => p_wat.get(j)?.affine(-1.0, 1.0)?,
                None => p_wat.get(j)?.ones_like()?,
            };
            let keep = if i == j {
                not_water
            } else {
                p_dyn.get(j)?.affine(-1.0, 1.0)?.mul(&not_water)?
            };
            ops.push(opac_p[j].mul(&keep.flatten_all()?)?);
        }
        let opac_logits = logit(&Tensor::cat(&ops, 0)?)?;
        let m = clip.cameras[i].cam_from_world;
        let cam = Tensor::from_vec(
            m.iter()
                .flat_map(|r| r.iter().copied())
                .collect::<Vec<f32>>(),
            (4, 4),
            &dev,
        )?;
        let r = rasterize(
            &means_all,
            &quats_all,
            &scales_all,
            &opac_logits,
            &sh_all,
            &bg,
            &cam,
            &lens,
            &settings,
        )?;
        let j_gs = r.rgb.clamp(0.0, 1.0)?; // [hh, wh, 3]
        let d_form = (r.depth.clone() + (r.alpha.affine(-1.0, 1.0)? * far)?)?;
        // L_dc on surface pixels the Gaussians cover.
        let cover = r
            .alpha
            .ge(0.5)?
            .to_dtype(DType::F32)?
            .mul(&water_gt.get(i)?.affine(-1.0, 1.0)?)?;
        let ex = r.depth.div(&r.alpha.clamp(1e-6, 1.0)?)?;
        add(&mut dc_sum, l_dc(&d_half.get(i)?, &ex, Some(&cover))?)?;
        let Some((beta_d, beta_b, b_inf_all)) = &water_model else {
            obs.push(j_gs);
            continue;
        };
        let b_inf = b_inf_all.get(i)?;
        let bd = beta_d.get(i)?;
        let bb = beta_b.get(i)?;
        obs.push(nemosplat_medium::formation::form_tensor(
            &j_gs, &d_form, &bd, &bb, &b_inf,
        )?);
        add(
            &mut j_sum,
            l_j(
                &i_raw.get(i)?,
                &j_gs,
                &d_half.get(i)?.unsqueeze(2)?,
                &bd,
                &bb,
                &b_inf,
                obj.t_min,
            )?,
        )?;
    }
    let obs = Tensor::stack(&obs, 0)?;
    acc.add(
        "phys",
        w.phys,
        l_phys_render(&i_raw, &obs, obj.lpips, w.lpips)?,
    )?;
    let per = |t: Option<Tensor>| -> Result<Tensor> {
        t.map(|t| (t / s as f64).map_err(TrainError::from))
            .unwrap_or_else(|| Err(TrainError::Invalid("empty clip".into())))
    };
    acc.add("dc", w.dc, per(dc_sum)?)?;
    let Some(media) = media else {
        return Ok(());
    };
    acc.add("j", w.water * w.j, per(j_sum)?)?;
    // L_Binf on the far water of each frame (the ground-truth water mask's pixels).
    let mut binf = None;
    for i in 0..s {
        let far_mask = water_gt.get(i)?;
        add(
            &mut binf,
            l_binf(&media.b_inf.get(i)?, &i_raw.get(i)?, &far_mask)?,
        )?;
    }
    acc.add("b_inf", w.water * w.b_inf, per(binf)?)?;
    acc.add("jerlov", w.water * w.jerlov, l_jerlov(&media.beta_d)?)?;
    let tv = (l_tv(&media.beta_d)? + l_tv(&media.beta_b)?)?;
    acc.add("tv", w.water * w.tv, tv)?;
    Ok(())
}
