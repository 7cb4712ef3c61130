//! Photometric pose tracking before the refinement, for when the network's cameras barely move
//! (the shipped `small` model's pose head gives trajectories about 1 % of the true length, so
//! a scene fitted from them is one average image). As in COLMAP-free 3DGS (Fu et al., CVPR
//! 2024), frames are taken in order: frame `b`'s pose is found relative to the frame `a` before
//! it, first by direct image alignment of `a`'s recording, placed in 3-D by the network's depth
//! (whose relative accuracy is much better than its poses'), onto `b`'s ([`super::direct`]:
//! Gauss-Newton over a pyramid, from no motion or the last step's motion, constant velocity),
//! then, only with `polish_steps > 0` (off by default: it made the poses and the views worse,
//! `RefineConfig::polish_steps`), polished through the rasterizer: `a` lifted to one small
//! Gaussian per pixel, rendered into `b`, `b`'s pose alone fitted to `b`'s recording
//! ([`super::fit_pose`], L1 + D-SSIM). The
//! hazy recording is compared with the hazy recording (no medium): between neighbouring frames
//! the water changes little. Then the static set is rebuilt from every fitted frame's depth and
//! restored colour in the tracked poses, and each frame's dynamic set is carried rigidly with
//! its camera.

use super::direct::{self, DepthWarp, Pyramid};
use super::{
    evaluate, fit_pose, level_size, mul4, MediumRefine, Prepared, RefineConfig, SceneParams,
};
use crate::Result;
use nemosplat_data::poses::{invert_rigid, quat_wxyz_of, rigid_from_quat};
use nemosplat_splat::quat::{rotmat_from_unit_wxyz, wxyz_from_rotmat};
use nemosplat_splat::sh::SH_C0;
use nemosplat_splat::Gaussians;

/// Whether and how the cameras are tracked before the refinement.
///
/// [`Self::Direct`] by default since the refined medium starts from the recorded open water
/// and uncovered surfaces stay surfaces (2026-12-21, `docs/BENCHMARKS.md`): before that the
/// holes of the scene rebuilt in the tracked poses were filled with a too-dark veiling light
/// and written as open water, and the Coral orbits rendered worse tracked than untracked.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum PoseTracking {
    /// Direct image alignment ([`super::direct`]) with a fitted depth-range exponent, then the
    /// rasterizer's polish; follows large motions (module doc).
    #[default]
    Direct,
    /// The rasterizer's pose gradient alone from no motion or constant velocity (30 Adam steps
    /// a frame cover about 2 degrees: slow paths only).
    Photometric,
    /// The network's poses and static set are the start.
    Off,
}

/// Pyramid levels of the direct alignment (half the working size, then halved: 160, 80, 40
/// pixels wide at the default working size) and its iterations a level.
const DIRECT_LEVELS: usize = 3;
const DIRECT_ITERS: usize = 20;
/// Pixels whose dynamic probability is above this are left out of the alignment; at 0.3 a
/// little of the border around a moving animal goes too.
const DYNAMIC_PROB: f32 = 0.3;

const IDENTITY: [[f64; 4]; 4] = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// Transmission below which a colour is not restored further (as `restored/`).
const T_MIN: f32 = 0.05;

/// One isotropic Gaussian per `stride`-th pixel of a `w x h` frame with depth `depth: [h, w]`
/// (pixels with depth `<= 0`, open water, are skipped) and colour `rgb: [h, w, 3]`, placed by
/// the camera `cam_from_world` with focal lengths and principal point `k` at that size. Each
/// covers its `stride x stride` footprint; SH degree 0.
#[allow(clippy::too_many_arguments)]
pub fn lift_frame(
    rgb: &[f32],
    depth: &[f32],
    (w, h): (usize, usize),
    k: [f64; 4],
    cam_from_world: &[[f64; 4]; 4],
    stride: usize,
    opacity_logit: f32,
) -> Gaussians<f32> {
    let world_from_cam = invert_rigid(cam_from_world);
    let [fx, fy, cx, cy] = k;
    let mut g = Gaussians::empty(0);
    let stride = stride.max(1);
    for v in (stride / 2..h).step_by(stride) {
        for u in (stride / 2..w).step_by(stride) {
            let p = v * w + u;
            let z = f64::from(depth[p]);
            if !(z > 0.0 && z.is_finite()) {
                continue;
            }
            let pc = [
                (u as f64 + 0.5 - cx) / fx * z,
                (v as f64 + 0.5 - cy) / fy * z,
                z,
            ];
            for r in 0..3 {
                let m = &world_from_cam[r];
                g.means
                    .push((m[0] * pc[0] + m[1] * pc[1] + m[2] * pc[2] + m[3]) as f32);
            }
            g.quats_wxyz.extend([1.0, 0.0, 0.0, 0.0]);
            // A standard deviation of half the footprint: neighbours overlap at 1 sigma.
            let s = (0.5 * stride as f64 * z / fx.min(fy)).max(1e-9).ln() as f32;
            g.log_scales.extend([s; 3]);
            g.opacity_logits.push(opacity_logit);
            for c in 0..3 {
                g.sh.push(((rgb[3 * p + c] - 0.5) as f64 / SH_C0) as f32);
            }
        }
    }
    g
}

/// `rgb` with the water removed by the formation model inverted per pixel,
/// `J = (I - B_inf (1 - exp(-beta_B z))) / max(exp(-beta_D z), T_MIN)` clamped to `[0, 1]`.
fn restore(
    rgb: &[f32],
    depth: &[f32],
    beta_d: &[f32],
    beta_b: &[f32],
    b_inf: [f32; 3],
) -> Vec<f32> {
    let mut out = rgb.to_vec();
    for (p, &z) in depth.iter().enumerate() {
        if z <= 0.0 {
            continue;
        }
        for c in 0..3 {
            let i = 3 * p + c;
            let back = b_inf[c] * (1.0 - (-beta_b[i] * z).exp());
            let t = (-beta_d[i] * z).exp().max(T_MIN);
            out[i] = ((rgb[i] - back) / t).clamp(0.0, 1.0);
        }
    }
    out
}

/// Focal lengths and principal point of frame `i` at `w` pixels wide.
fn intrinsics_at(p: &SceneParams, i: usize, w: usize) -> [f64; 4] {
    let s = w as f64 / p.input_size.0 as f64;
    let (cx, cy) = p.centres[i];
    [p.fx * s, p.fy * s, cx * s, cy * s]
}

/// Tracks the fitted frames' poses in order (module doc), `steps` pose steps a frame, then
/// rebuilds the static set (about `cfg.init_gaussians` Gaussians) and carries the dynamic sets.
/// The first fitted frame keeps its pose (the gauge).
pub(super) fn track(
    pp: &mut Prepared,
    fitted: &[usize],
    steps: usize,
    cfg: &RefineConfig,
) -> Result<()> {
    let direct = cfg.track == PoseTracking::Direct;
    if fitted.len() < 2 {
        return Ok(());
    }
    // Tracked at half the working size, coarse steps at a quarter: four times cheaper than at
    // the working size, and a frame-to-frame motion is a few pixels there.
    let half = level_size(pp.work, 1);
    let quarter = level_size(half, 1);
    // The network's depth range corrected first (`direct::DepthWarp`), for everything after:
    // the tracking, the rebuilt set, the depth prior.
    if direct {
        let gamma = depth_exponent(&pyramids(pp, fitted, half), pp.extent);
        warp_depths(pp, pp.extent, gamma);
    }
    let pyramids = if direct {
        pyramids(pp, fitted, half)
    } else {
        Vec::new()
    };
    // Per frame: (recording, depth), each at half and a quarter of the working size.
    type Levels = ([Vec<f32>; 2], [Vec<f32>; 2]);
    let levels: Vec<Levels> = pp
        .frames
        .iter()
        .map(|f| {
            let q = |v: &[f32], c: usize| {
                super::resize_area(v, half.0, half.1, c, quarter.0, quarter.1)
            };
            (
                [f.target[1].clone(), q(&f.target[1], 3)],
                [f.prior[1].clone(), q(&f.prior[1], 1)],
            )
        })
        .collect();
    let mut cfg_t = cfg.clone();
    cfg_t.medium = MediumRefine::Off;
    cfg_t.depth_prior = 0.0;
    for &i in fitted {
        pp.params.poses[i] = orthonormal(&pp.params.poses[i]);
    }
    let old_poses = pp.params.poses.clone();
    let as_is = DepthWarp::fixed(pp.extent, 1.0);
    let mut velocity: Option<[[f64; 4]; 4]> = None;
    let fit_steps = if direct { cfg.polish_steps } else { steps };
    let mut steps_len: Vec<f64> = Vec::new();
    for (n, pair) in fitted.windows(2).enumerate() {
        let (a, b) = (pair[0], pair[1]);
        let fa = &pp.frames[a];
        // Frame a at half the working size, every pixel: what b is fitted against through the
        // rasterizer (not needed by the direct alignment alone).
        let k = intrinsics_at(&pp.params, a, half.0);
        let local = if fit_steps > 0 || !direct {
            lift_frame(
                &fa.target[1],
                &fa.prior[1],
                half,
                k,
                &pp.params.poses[a],
                1,
                4.0,
            )
        } else {
            Gaussians::empty(0)
        };
        let mut probe = SceneParams {
            static_g: local,
            dynamic: vec![Gaussians::empty(0)],
            poses: vec![pp.params.poses[a]],
            fx: pp.params.fx,
            fy: pp.params.fy,
            centres: vec![pp.params.centres[b]],
            medium: pp.params.medium.clone(),
            input_size: pp.params.input_size,
        };
        let (tb, pb) = &levels[b];
        let loss_at = |probe: &SceneParams, level: usize| -> Result<f64> {
            let size = level_size(half, level);
            let e = evaluate(probe, 0, 0, 0, size, &tb[level], &pb[level], &cfg_t)?;
            Ok(e.fl.loss)
        };
        // The start: no motion, or the last step's motion again (constant velocity), whichever
        // matches b better (one bad step must not be extrapolated): in the direct alignment's
        // cost at its coarsest level for `Direct`, in the render at half size for
        // `Photometric`. `Direct` then aligns from there. With `Photometric` the rasterizer's
        // pose gradient fits from there (`track_steps`); with `Direct` it polishes the
        // alignment only when `polish_steps > 0` (kept if it renders b better).
        let mut start = IDENTITY;
        if let Some(v) = velocity {
            let better = if direct {
                let (pa, pb) = (&pyramids[n], &pyramids[n + 1]);
                let coarsest = pa.levels.len() - 1;
                direct::cost(pa, pb, coarsest, &v, &as_is)
                    < direct::cost(pa, pb, coarsest, &start, &as_is)
            } else {
                probe.poses[0] = pp.params.poses[a];
                let still = loss_at(&probe, 1)?;
                probe.poses[0] = mul4(&v, &pp.params.poses[a]);
                loss_at(&probe, 1)? < still
            };
            if better {
                start = v;
            }
        }
        let aligned = direct
            .then(|| direct::align(&pyramids[n], &pyramids[n + 1], start, as_is, DIRECT_ITERS));
        let moved = match aligned {
            Some(al) if al.cost_after <= al.cost_before => al.b_from_a,
            _ => start,
        };
        probe.poses[0] = mul4(&moved, &pp.params.poses[a]);
        let pose = if fit_steps == 0 {
            probe.poses[0]
        } else {
            polish(&mut probe, &loss_at, |p| {
                fit_pose(p, 0, 0, 0, half, tb, pb, fit_steps, pp.extent, &cfg_t)
            })?
            .0
        };
        pp.params.poses[b] = orthonormal(&pose);
        // b_from_a: the motion of this step, assumed again for the next unless it is far
        // longer than the steps so far (then no motion is assumed).
        let motion = mul4(&pp.params.poses[b], &invert_rigid(&pp.params.poses[a]));
        let len = (motion[0][3].powi(2) + motion[1][3].powi(2) + motion[2][3].powi(2)).sqrt();
        let typical = super::median(steps_len.clone());
        velocity = if steps_len.len() >= 3 && len > 3.0 * typical {
            None
        } else {
            steps_len.push(len);
            Some(motion)
        };
        tracing::debug!(
            a,
            b,
            direct_before = aligned.map(|al| al.cost_before),
            direct_after = aligned.map(|al| al.cost_after),
            inside = aligned.map(|al| al.inside),
            len,
            "tracked"
        );
    }
    // Held-out frames: between their tracked neighbours (fit_holdout_poses refines them).
    for i in 0..pp.params.poses.len() {
        if fitted.contains(&i) {
            continue;
        }
        let prev = fitted.iter().rev().find(|&&f| f < i).copied();
        let next = fitted.iter().find(|&&f| f > i).copied();
        pp.network_poses[i] = match (prev, next) {
            (Some(a), Some(b)) => crate::outputs::interpolate_pose(
                &pp.params.poses[a],
                &pp.params.poses[b],
                (i - a) as f64 / (b - a) as f64,
            ),
            (Some(a), None) | (None, Some(a)) => pp.params.poses[a],
            (None, None) => pp.network_poses[i],
        };
    }
    rebuild_static(pp, fitted, cfg);
    carry_dynamic(&mut pp.params, &old_poses);
    Ok(())
}

/// `m` with its rotation block put back on SO(3) (through its unit quaternion), the
/// translation kept. Each tracked pose is the last one times a motion found from the last one's
/// inverse (`invert_rigid`, a transpose): a rotation a little off SO(3) makes the next step's
/// further off, and the error grows by a constant factor a frame. On boulder_201 the 1e-9 of
/// the poses read from text reached 0.07 (Frobenius norm of `R R^T - I`) at frame 36 and 0.44
/// at frame 38; from frame 39 on every step came out four times too long (the motions computed
/// through the wrong inverses), and the last frames' static set, lifted through sheared cameras,
/// rendered as a blur (ATE 0.51, novel views 29.97 dB; 0.105 and 32.68 dB fixed).
fn orthonormal(m: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    // A near-rotation's quaternion always has a direction; the pose as it is otherwise.
    rigid_from_quat(quat_wxyz_of(m), [m[0][3], m[1][3], m[2][3]]).unwrap_or(*m)
}

/// `probe`'s pose polished by `fit` and the loss `loss_at` (level 0) then; the pose as it was
/// when the polish did not lower the loss or left a non-finite pose.
fn polish(
    probe: &mut SceneParams,
    loss_at: &impl Fn(&SceneParams, usize) -> Result<f64>,
    fit: impl FnOnce(&mut SceneParams) -> Result<()>,
) -> Result<([[f64; 4]; 4], f64)> {
    let start = probe.poses[0];
    let before = loss_at(probe, 0)?;
    fit(probe)?;
    let after = loss_at(probe, 0)?;
    let finite = probe.poses[0].iter().flatten().all(|x| x.is_finite());
    Ok(if finite && after <= before {
        (probe.poses[0], after)
    } else {
        (start, before)
    })
}

/// The fitted frames' pyramids for the direct alignment, from half the working size down,
/// without the pixels the network calls dynamic: a large fish moving its own way pulls the
/// camera's motion with it (coral_201 frame 12: 1.2 degrees found of 7.9 with the true depth
/// and no mask, 5.6 with the mask).
fn pyramids(pp: &Prepared, fitted: &[usize], half: (usize, usize)) -> Vec<Pyramid> {
    let (in_w, in_h) = pp.params.input_size;
    fitted
        .iter()
        .map(|&i| {
            let f = &pp.frames[i];
            let k = intrinsics_at(&pp.params, i, half.0);
            let prob = super::resize_area(&pp.net_prob[i], in_w, in_h, 1, half.0, half.1);
            let depth: Vec<f32> = f.prior[1]
                .iter()
                .zip(&prob)
                .map(|(&z, &q)| if q > DYNAMIC_PROB { 0.0 } else { z })
                .collect();
            Pyramid::new(&f.target[1], &depth, half, k, DIRECT_LEVELS)
        })
        .collect()
}

/// The exponent that corrects the network's depth range (`direct::DepthWarp`, about `z_ref`):
/// the median over neighbouring fitted frames of the exponent fitted with their motion, from no
/// motion; 1 where no pair lowered its cost.
fn depth_exponent(pyramids: &[Pyramid], z_ref: f64) -> f64 {
    let free = DepthWarp {
        z_ref,
        gamma: 1.0,
        free: true,
    };
    let gammas: Vec<f64> = pyramids
        .windows(2)
        .filter_map(|ab| {
            let got = direct::align(&ab[0], &ab[1], IDENTITY, free, DIRECT_ITERS);
            (got.cost_after < got.cost_before).then_some(got.warp.gamma)
        })
        .collect();
    let gamma = if gammas.is_empty() {
        1.0
    } else {
        super::median(gammas.clone())
    };
    tracing::info!(gamma, pairs = gammas.len(), "depth range exponent");
    gamma
}

/// Every frame's network depth (both levels) warped by `z_ref (z / z_ref)^gamma`.
fn warp_depths(pp: &mut Prepared, z_ref: f64, gamma: f64) {
    let warp = DepthWarp::fixed(z_ref, gamma);
    for f in &mut pp.frames {
        for level in &mut f.prior {
            for z in level.iter_mut() {
                if *z > 0.0 && z.is_finite() {
                    *z = warp.apply(f64::from(*z)) as f32;
                }
            }
        }
    }
}

/// The static set from every fitted frame's depth and restored colour in its tracked pose, at
/// a pixel stride that gives about `cfg.init_gaussians` Gaussians in all.
fn rebuild_static(pp: &mut Prepared, fitted: &[usize], cfg: &RefineConfig) {
    let (w, h) = pp.work;
    let per_frame = (cfg.init_gaussians as f64 / fitted.len() as f64).max(1.0);
    let stride = ((w * h) as f64 / per_frame).sqrt().round().max(1.0) as usize;
    let mut g = Gaussians::empty(0);
    for &i in fitted {
        let f = &pp.frames[i];
        let (bd, bb) = pp.params.medium.maps(i, w, h);
        let j = restore(
            &f.target[0],
            &f.prior[0],
            &bd,
            &bb,
            pp.params.medium.b_inf(i),
        );
        let k = intrinsics_at(&pp.params, i, w);
        // sigmoid(0) = 0.5: the optimisation decides what stays opaque.
        let lifted = lift_frame(&j, &f.prior[0], (w, h), k, &pp.params.poses[i], stride, 0.0);
        g.means.extend(lifted.means);
        g.quats_wxyz.extend(lifted.quats_wxyz);
        g.log_scales.extend(lifted.log_scales);
        g.opacity_logits.extend(lifted.opacity_logits);
        g.sh.extend(lifted.sh);
    }
    let views: Vec<View<'_>> = fitted
        .iter()
        .map(|&i| View {
            cam_from_world: &pp.params.poses[i],
            k: intrinsics_at(&pp.params, i, w),
            depth: &pp.frames[i].prior[0],
        })
        .collect();
    let g = drop_free_space(&g, &views, (w, h));
    pp.params.static_g = g.with_sh_degree(cfg.sh_degree);
}

/// A point nearer than this fraction of a frame's depth there is in that frame's free space.
const FREE_SPACE_MARGIN: f64 = 0.85;

/// A frame as the free-space test sees it: camera, intrinsics `[fx, fy, cx, cy]` and depth
/// `[h, w]` (`<= 0`: no surface) at the size tested.
struct View<'a> {
    cam_from_world: &'a [[f64; 4]; 4],
    k: [f64; 4],
    depth: &'a [f32],
}

/// The Gaussians of `g` that no fitted frame sees through: a point that projects into frame `i`
/// in front of `FREE_SPACE_MARGIN` times the depth frame `i` recorded there lies in space that
/// frame saw to be empty (depth-map fusion's visibility test). Without it, surfaces lifted from
/// one frame float in front of the cameras that moved past them (measured on boulder_201: the
/// later frames rendered as a flat blur).
fn drop_free_space(
    g: &Gaussians<f32>,
    views: &[View<'_>],
    (w, h): (usize, usize),
) -> Gaussians<f32> {
    let keep: Vec<bool> = (0..g.len())
        .map(|j| {
            let x = [0, 1, 2].map(|c| f64::from(g.means[3 * j + c]));
            views.iter().all(|view| {
                let [fx, fy, cx, cy] = view.k;
                let v = view.cam_from_world;
                let pc: [f64; 3] = std::array::from_fn(|r| {
                    v[r][0] * x[0] + v[r][1] * x[1] + v[r][2] * x[2] + v[r][3]
                });
                if pc[2] <= 1e-6 {
                    return true;
                }
                let u = fx * pc[0] / pc[2] + cx;
                let vv = fy * pc[1] / pc[2] + cy;
                if !(u >= 0.0 && vv >= 0.0 && u < w as f64 && vv < h as f64) {
                    return true;
                }
                let d = f64::from(view.depth[vv as usize * w + u as usize]);
                !(d > 0.0 && pc[2] < FREE_SPACE_MARGIN * d)
            })
        })
        .collect();
    let out = g.select(keep.iter().enumerate().filter(|(_, &k)| k).map(|(j, _)| j));
    tracing::info!(
        kept = out.len(),
        of = g.len(),
        "static set rebuilt in the tracked poses"
    );
    out
}

/// Each frame's dynamic set moved with its camera: `new_world_from_old_world =
/// V_new^-1 V_old`, so that the set keeps its place in that frame's view.
fn carry_dynamic(p: &mut SceneParams, old_poses: &[[[f64; 4]; 4]]) {
    for (i, d) in p.dynamic.iter_mut().enumerate() {
        let m = mul4(&invert_rigid(&p.poses[i]), &old_poses[i]);
        let r = [
            [m[0][0], m[0][1], m[0][2]],
            [m[1][0], m[1][1], m[1][2]],
            [m[2][0], m[2][1], m[2][2]],
        ];
        for j in 0..d.len() {
            let x: [f64; 3] = std::array::from_fn(|c| f64::from(d.means[3 * j + c]));
            for row in 0..3 {
                let v = m[row][0] * x[0] + m[row][1] * x[1] + m[row][2] * x[2] + m[row][3];
                d.means[3 * j + row] = v as f32;
            }
            let q: [f64; 4] = std::array::from_fn(|c| f64::from(d.quats_wxyz[4 * j + c]));
            let (q, _) = nemosplat_splat::quat::normalize(q);
            let rg = rotmat_from_unit_wxyz(q);
            let rn: [[f64; 3]; 3] = std::array::from_fn(|a| {
                std::array::from_fn(|b| (0..3).map(|c| r[a][c] * rg[c][b]).sum())
            });
            let qn = wxyz_from_rotmat(&rn);
            for c in 0..4 {
                d.quats_wxyz[4 * j + c] = qn[c] as f32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::super::apply_left;
    use super::*;
    use nemosplat_splat::{render, Camera, RenderSettings};

    const ID: [[f64; 4]; 4] = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];

    /// A frame lifted by its own depth renders back to itself from its own camera.
    #[test]
    fn a_lifted_frame_renders_back_to_itself() -> std::result::Result<(), Box<dyn std::error::Error>>
    {
        let (w, h) = (48, 36);
        let k = [40.0, 40.0, 24.0, 18.0];
        let rgb: Vec<f32> = (0..w * h)
            .flat_map(|p| {
                let (u, v) = ((p % w) as f32 / w as f32, (p / w) as f32 / h as f32);
                [0.2 + 0.6 * u, 0.3 + 0.4 * v, 0.5 + 0.3 * (u - v)]
            })
            .collect();
        let depth: Vec<f32> = (0..w * h).map(|p| 2.0 + (p % w) as f32 * 0.02).collect();
        let pose = [
            [1.0, 0.0, 0.0, 0.1],
            [0.0, 1.0, 0.0, -0.2],
            [0.0, 0.0, 1.0, 0.3],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let g = lift_frame(&rgb, &depth, (w, h), k, &pose, 1, 6.0);
        assert_eq!(g.len(), w * h, "one Gaussian a pixel");
        let cam = Camera::from_parts(w, h, k, pose);
        let r = render(&g, &cam, &RenderSettings::default())?;
        // Away from the border (where fewer neighbours overlap) the colours come back.
        let mut worst = 0.0f32;
        for v in 3..h - 3 {
            for u in 3..w - 3 {
                for c in 0..3 {
                    let p = 3 * (v * w + u) + c;
                    worst = worst.max((r.rgb[p] - rgb[p]).abs());
                }
            }
        }
        assert!(worst < 0.03, "worst colour error {worst}");
        Ok(())
    }

    /// Constant-velocity chaining through `invert_rigid` (a transpose) amplifies a rotation's
    /// distance from SO(3) frame after frame; put back on SO(3) every frame it stays at rounding.
    #[test]
    fn chained_poses_stay_rotations() {
        let off = |m: &[[f64; 4]; 4]| -> f64 {
            (0..3)
                .map(|i| {
                    (0..3)
                        .map(|j| {
                            let d: f64 = (0..3).map(|k| m[i][k] * m[j][k]).sum();
                            (d - if i == j { 1.0 } else { 0.0 }).abs()
                        })
                        .sum::<f64>()
                })
                .sum()
        };
        let chain = |fix: bool| -> f64 {
            let step = apply_left(&ID, [0.01, 0.0, 0.05, 0.002, 0.02, 0.001]);
            let mut prev = ID;
            // The first pose as read from text: 1e-9 off a rotation.
            let mut cur = step;
            cur[0][1] += 1e-9;
            let mut worst = 0.0f64;
            for _ in 0..48 {
                let velocity = mul4(&cur, &invert_rigid(&prev));
                let next = mul4(&velocity, &cur);
                prev = cur;
                cur = if fix { orthonormal(&next) } else { next };
                worst = worst.max(off(&cur));
            }
            worst
        };
        let drifted = chain(false);
        let kept = chain(true);
        assert!(drifted > 1e-4, "the unfixed chain drifts ({drifted})");
        assert!(kept < 1e-12, "the fixed chain stays on SO(3) ({kept})");
        // The projection keeps the translation and barely moves a near-rotation.
        let mut m = apply_left(&ID, [0.3, -0.2, 1.0, 0.1, 0.2, -0.3]);
        let truth = m;
        m[1][2] += 1e-4;
        let o = orthonormal(&m);
        for i in 0..3 {
            assert_eq!(o[i][3], truth[i][3], "translation row {i}");
            for j in 0..3 {
                assert!((o[i][j] - truth[i][j]).abs() < 1e-4, "entry {i} {j}");
            }
        }
    }

    /// A point in front of a surface another frame saw is dropped; one on it or behind it, or
    /// outside that frame's view, is kept.
    #[test]
    fn points_in_a_frames_free_space_are_dropped() {
        let (w, h) = (20, 10);
        let k = [10.0, 10.0, 10.0, 5.0];
        let depth = vec![4.0f32; w * h];
        let views = [View {
            cam_from_world: &ID,
            k,
            depth: &depth,
        }];
        let mut g = Gaussians::empty(0);
        for (x, z) in [(0.0, 2.0), (0.0, 4.0), (0.0, 6.0), (100.0, 2.0)] {
            g.means.extend([x, 0.0, z]);
            g.quats_wxyz.extend([1.0, 0.0, 0.0, 0.0]);
            g.log_scales.extend([-3.0; 3]);
            g.opacity_logits.push(0.0);
            g.sh.extend([0.0; 3]);
        }
        let kept = drop_free_space(&g, &views, (w, h));
        let zs: Vec<f32> = kept.means.chunks(3).map(|m| m[2]).collect();
        assert_eq!(
            zs,
            vec![4.0, 6.0, 2.0],
            "the point at z = 2 in view goes, the rest stay"
        );
    }
}
