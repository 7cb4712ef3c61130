//! Test-time refinement (issue 14): the feed-forward 4D scene, its medium and its cameras
//! optimised against the recorded frames through our gsplat-exact rasterizer and the formation
//! model, as SeaSplat and WaterSplatting fit theirs from COLMAP, but starting from the network's
//! scene. Per step one fitted frame `i` is rendered from `G_static ∪ G_dyn,i` (paper, Problem
//! Formulation), composed with its water ([`objective::compose`], coverage form) and compared
//! with the recording ([`objective::frame_loss`]: `0.8 L1 + 0.2 D-SSIM` and the scale-invariant
//! depth prior `L_dc`); the rasterizer's backward gives every Gaussian's gradient, the camera's
//! tracking Jacobian (SE(3), left increments) and, from the screen-space gradients, the focal
//! length's ([`focal_grad`]); the medium's come from [`medium_field`]. Adam with 3DGS's
//! learning rates, SH raised from degree 0 to 3 over the first half, adaptive density control
//! (clone, split, prune; a cap on the count), coarse-to-fine resolution.
//!
//! Before it, when asked (`track`), the cameras are tracked frame to frame and the static set is
//! rebuilt in the tracked poses ([`track`]): the shipped network's cameras barely move. Then
//! the split is revised from multi-view consistency ([`split`], [`SplitUpdate`]): pixels the
//! network calls static that the neighbouring frames contradict get dynamic Gaussians. A
//! temporal smoothness prior between neighbouring frames' dynamic sets ([`temporal`]) is there,
//! off by default (measured, `RefineConfig::temporal`).
//!
//! Held-out frames ([`Holdout`]) are never fitted: only their own pose is, against their
//! pixels, with the scene frozen ([`fit_pose`]). What it does not do (yet): LPIPS in the loss,
//! L_J (with the formation model inside the rendering loss it restates that loss for fixed
//! geometry).

pub mod adam;
pub mod budget;
pub mod direct;
pub mod medium_field;
pub mod medium_init;
pub mod objective;
mod split;
pub mod temporal;
pub mod track;

use crate::outputs::Reconstruction;
use crate::{PipelineError, Result};
use adam::Adam;
use medium_field::MediumField;
use nemosplat_splat::{render, render_backward, Camera, Cotangents, Gaussians, RenderSettings};
use objective::{frame_loss, MediumView, ObjectiveWeights, Rendered};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::time::Instant;
pub use track::PoseTracking;

/// Which cameras are refined.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraRefine {
    /// Every fitted frame's pose (but the first, the gauge) and the shared focal length.
    #[default]
    PosesAndFocal,
    /// The network's cameras stay (ablation "without camera refinement").
    Off,
}

/// Whether the water is modelled.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MediumRefine {
    /// The formation model with the refined medium.
    #[default]
    Physical,
    /// Plain 3DGS on the hazy frames: no medium, the Gaussians hold the water (ablation).
    Off,
}

/// Where the refined medium starts.
///
/// The default, measured on boulder_201, coral_201 and deepsea_201 (`docs/BENCHMARKS.md`,
/// 2026-12-21): with `B_inf` from the open water the refined water mask holds 84-87 % of the
/// open water (0.1-84 % from the network's start), the novel views gain 0.01-0.13 dB and LPIPS
/// falls on all three; the full estimate restores better before the refinement (15.0-21.2 dB
/// against the network medium's 13.3-16.7) but 2-3 dB worse after it, so its betas are not the
/// default.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum MediumInit {
    /// `B_inf` estimated from the open water ([`medium_init`], step 1), the betas the network's.
    #[default]
    VeilingLight,
    /// `B_inf` and both betas estimated from the fitted frames and the depth the scene follows
    /// ([`medium_init`]).
    Estimated,
    /// The network's medium maps (their per-frame means).
    Network,
}

/// Whether, and which way, the static / dynamic split is revised from multi-view consistency
/// ([`split`]). In every mode but `Off` the written dynamic masks fuse the refined scene's
/// dynamic coverage with the network's probability ([`fuse_evidence`]).
///
/// `ToDynamic` by default since 2026-12-22: on the six held-out sequences (`docs/BENCHMARKS.md`)
/// it took LPIPS from 0.106 to 0.088 (lower on all six), the novel views from 32.69 to 32.75 dB
/// and the mask IoU from 0.567 to 0.573. Moving dynamic Gaussians to the static set lowered
/// boulder_201's IoU from 0.795 to 0.565 and changed its novel views by less than 0.03 dB.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum SplitUpdate {
    /// Dynamic Gaussians that neighbouring frames see where and as they are join the static
    /// set.
    #[serde(alias = "consistency")]
    #[cfg_attr(feature = "clap", value(alias = "on"))]
    ToStatic,
    /// Pixels the network calls static that neighbouring frames contradict (they see the place
    /// and record another colour there) get dynamic Gaussians of their own frame.
    #[default]
    ToDynamic,
    /// Both, to-static first.
    Both,
    /// The network's split and masks stay.
    Off,
}

/// Held-out frames: index `i` with `i % every == every / 2` (`every >= 2`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Holdout {
    pub every: usize,
}

impl Holdout {
    /// Checks `every >= 2`.
    pub fn new(every: usize) -> Result<Self> {
        if every < 2 {
            return Err(PipelineError::Invalid(format!(
                "--holdout-every {every}: must be at least 2 (every K-th frame is held out)"
            )));
        }
        Ok(Holdout { every })
    }

    /// Whether frame `i` is held out.
    pub fn holds_out(&self, i: usize) -> bool {
        i % self.every == self.every / 2
    }
}

/// Settings of the refinement; every weight is documented where it is used.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RefineConfig {
    /// Optimisation steps (one frame each). 1400 since 2026-12-22 (1050 from 2026-12-21, 700
    /// before): on the six held-out sequences (`reconstruct --refine`, split update
    /// `to_dynamic`) 1050 / 1400 steps gave novel views 32.75 / 33.00 dB, LPIPS 0.088 / 0.078
    /// (the copy's 0.080), J_GS 17.39 / 17.56 dB, mask IoU 0.573 / 0.574; after the faster
    /// objective and updates of that day 1400 steps cost what 1050 did before them
    /// (`docs/BENCHMARKS.md`).
    pub steps: usize,
    /// Stop after this many seconds even if steps remain.
    pub time_limit_s: Option<f64>,
    pub seed: u64,
    /// Frames are fitted at most this wide (the outputs keep the input size).
    pub max_width: usize,
    /// Fraction of the steps at half the working resolution (a half-size step costs about a
    /// third of a full one: 700 steps with half of them coarse cost ~17 % more than 500 with 30 %
    /// and gave coral_201 +0.29 dB, boulder_201 +0.07 dB of novel views, `docs/BENCHMARKS.md`).
    pub coarse_fraction: f64,
    /// D-SSIM's share of the rendering loss (3DGS: 0.2).
    pub dssim: f64,
    /// Weight of the scale-invariant log-depth prior to the network's depth.
    pub depth_prior: f64,
    /// `L_TV` on the medium's residual grid and `L_Jerlov` on the attenuation.
    pub tv: f64,
    pub jerlov: f64,
    /// Weight of the gray-world prior on the water-free render ([`objective`]).
    pub gray_world: f64,
    /// Weight of the open-water prior (coverage of hazy surfaces, [`objective`]).
    pub open_water: f64,
    /// Multiplier of 3DGS's learning rates for the Gaussians' colours, opacities, scales and
    /// rotations: 3DGS tunes them for 30k steps, a refinement has a few hundred, in which a
    /// Gaussian seen in a third of the frames is stepped ~170 times. 4 measured on coral_201
    /// with direct tracking: novel views 27.77 -> 28.98 dB, LPIPS 0.408 -> 0.383, restored J
    /// 13.8 -> 14.3 dB (`docs/BENCHMARKS.md`).
    pub lr_scale: f64,
    /// A further factor on the dynamic Gaussians' rates (all of them, means included): each
    /// frame's dynamic set is stepped only when its frame is drawn, about `steps / frames`
    /// times (29 at the defaults for 48 frames), where the static set is stepped every step.
    /// 3, measured at 700 steps on boulder_201 (`reconstruct --refine`): novel views 32.54 -> 33.06 dB, LPIPS
    /// 0.122 -> 0.116, J_GS 18.00 -> 18.13 dB (`docs/BENCHMARKS.md`).
    pub dynamic_lr_scale: f64,
    /// Weight `lambda` of the temporal smoothness prior between neighbouring fitted frames'
    /// dynamic sets ([`temporal`]); 0 turns it off, the default: at 1.0 (`refine` of the
    /// feed-forward, split update off, 2026-12-22) coral_201's novel views went 31.69 -> 31.61
    /// dB, LPIPS 0.192 -> 0.195, boulder_201's 36.26 -> 35.87 dB, 0.051 -> 0.054: a held-out view
    /// shows its nearest fitted frame's dynamic set, which the prior fits less to that frame.
    /// At 0.1 (split update `to_dynamic`) within 0.05 dB and 0.002 LPIPS of 0 on both.
    pub temporal: f64,
    /// The prior's link radius as a fraction of the scene scale (the median surface depth).
    pub temporal_radius: f64,
    /// Highest SH degree, reached step by step over the first half.
    pub sh_degree: usize,
    /// Adaptive density control: from, until (fractions of the steps), every (steps).
    pub densify_from: f64,
    pub densify_until: f64,
    pub densify_every: usize,
    /// Mean screen-space gradient (gsplat's NDC-scaled units) above which a Gaussian is cloned
    /// (small) or split (large). 3DGS's 0.0002 grew coral_201's static set from 28k to 32k in
    /// 1400 steps; 0.0001 grows it to 54k, what its fine coral branches need (LPIPS 0.185 ->
    /// 0.171 at 1400 steps).
    pub densify_grad: f32,
    /// At most this many static Gaussians (densification stops there).
    pub max_gaussians: usize,
    /// The feed-forward static set is merged to at most this many Gaussians before the
    /// refinement ([`budget`]): what sets the time per step.
    pub init_gaussians: usize,
    /// Gaussians below this opacity are pruned (3DGS: 0.005).
    pub prune_opacity: f32,
    /// Every this many steps the opacities are reset to at most 0.01 (3DGS: 3000; 0 = never:
    /// our schedules are a few thousand steps, too short to recover from a reset).
    pub opacity_reset_every: usize,
    /// Pixels whose refined coverage stays below this are open water.
    pub water_alpha: f32,
    pub camera: CameraRefine,
    pub medium: MediumRefine,
    pub medium_init: MediumInit,
    pub split: SplitUpdate,
    /// Pose steps for each held-out frame.
    pub holdout_pose_steps: usize,
    /// Pose tracking before the optimisation ([`track`]); skipped when the cameras
    /// are not refined.
    pub track: PoseTracking,
    /// Pose steps through the rasterizer for each frame tracked `photometric`.
    pub track_steps: usize,
    /// Pose steps through the rasterizer after each `direct` alignment (the previous frame
    /// lifted to a Gaussian a pixel and rendered into the next; kept where it renders better).
    /// 0: none. 30 until 2026-12-21: on boulder_201 (`refine` of the feed-forward) dropping
    /// the polish took novel views 33.26 -> 35.64 dB, LPIPS 0.113 -> 0.061, ATE 0.105 -> 0.061,
    /// and the tracking 59 -> 8 s; on coral_201 30.28 -> 31.24 dB, ATE 0.61 -> 0.55
    /// (`docs/BENCHMARKS.md`; a likely cause: the lifted frame rendered from the new pose has
    /// holes and stretched splats at its silhouettes, which the polish fits the pose to).
    pub polish_steps: usize,
}

impl Default for RefineConfig {
    fn default() -> Self {
        RefineConfig {
            steps: 1400,
            time_limit_s: None,
            seed: 0,
            max_width: 320,
            coarse_fraction: 0.5,
            dssim: 0.2,
            depth_prior: 0.05,
            tv: 0.01,
            jerlov: 1.0,
            gray_world: 1.0,
            open_water: 0.1,
            lr_scale: 4.0,
            dynamic_lr_scale: 3.0,
            temporal: 0.0,
            temporal_radius: 0.05,
            sh_degree: 3,
            densify_from: 0.1,
            densify_until: 0.6,
            densify_every: 100,
            densify_grad: 0.0001,
            max_gaussians: 200_000,
            init_gaussians: 60_000,
            prune_opacity: 0.005,
            opacity_reset_every: 0,
            water_alpha: 0.5,
            camera: CameraRefine::PosesAndFocal,
            medium: MediumRefine::Physical,
            medium_init: MediumInit::VeilingLight,
            split: SplitUpdate::ToDynamic,
            holdout_pose_steps: 60,
            track: PoseTracking::Direct,
            track_steps: 30,
            polish_steps: 0,
        }
    }
}

impl RefineConfig {
    /// Refuses settings a run cannot use, before anything is computed or written.
    pub fn check(&self) -> Result<()> {
        let bad = |m: String| Err(PipelineError::Invalid(m));
        if self.steps == 0 {
            return bad("--refine-steps 0: the refinement needs at least one step".into());
        }
        if let Some(t) = self.time_limit_s {
            if !(t.is_finite() && t > 0.0) {
                return bad(format!(
                    "--refine-time {t}: must be a positive number of seconds"
                ));
            }
        }
        if self.max_width < 16 {
            return bad(format!("max_width {} is below 16 pixels", self.max_width));
        }
        if !(self.lr_scale.is_finite() && self.lr_scale > 0.0) {
            return bad(format!("lr_scale {} must be positive", self.lr_scale));
        }
        if !(self.dynamic_lr_scale.is_finite() && self.dynamic_lr_scale > 0.0) {
            return bad(format!(
                "dynamic_lr_scale {} must be positive",
                self.dynamic_lr_scale
            ));
        }
        if !(self.temporal.is_finite() && self.temporal >= 0.0) {
            return bad(format!(
                "temporal {} must be zero or positive",
                self.temporal
            ));
        }
        if self.sh_degree > 4 {
            return bad(format!("sh_degree {} is above 4", self.sh_degree));
        }
        for (name, v) in [
            ("coarse_fraction", self.coarse_fraction),
            ("dssim", self.dssim),
            ("densify_from", self.densify_from),
            ("densify_until", self.densify_until),
            ("temporal_radius", self.temporal_radius),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return bad(format!("{name} = {v} must be in [0, 1]"));
            }
        }
        Ok(())
    }
}

/// What the refinement reports: the loss curve, phase times, counts.
#[derive(Clone, Debug, Default, Serialize)]
pub struct RefineReport {
    /// `(step, loss, l1, ssim)` every few steps.
    pub curve: Vec<(usize, f64, f64, f64)>,
    pub steps_done: usize,
    /// `(phase, seconds)`.
    pub timings_s: Vec<(String, f64)>,
    pub static_before: usize,
    pub static_after: usize,
    /// Dynamic Gaussians moved to the static set by the split update.
    pub moved_to_static: usize,
    /// Dynamic Gaussians the split update made for pixels the static scene cannot explain.
    pub made_dynamic: usize,
    pub focal_before: f64,
    pub focal_after: f64,
    pub working_size: (usize, usize),
}

/// Area-average resize of an `[H, W, C]` image (every source pixel counted with its overlap).
pub fn resize_area(img: &[f32], w: usize, h: usize, c: usize, ow: usize, oh: usize) -> Vec<f32> {
    if (w, h) == (ow, oh) {
        return img.to_vec();
    }
    let (sx, sy) = (w as f64 / ow as f64, h as f64 / oh as f64);
    let mut out = vec![0f32; c * ow * oh];
    for y in 0..oh {
        let (y0, y1) = (y as f64 * sy, (y + 1) as f64 * sy);
        for x in 0..ow {
            let (x0, x1) = (x as f64 * sx, (x + 1) as f64 * sx);
            let mut acc = vec![0f64; c];
            let mut wsum = 0.0;
            for yy in (y0.floor() as usize)..(y1.ceil() as usize).min(h) {
                let wy = (y1.min(yy as f64 + 1.0) - y0.max(yy as f64)).max(0.0);
                for xx in (x0.floor() as usize)..(x1.ceil() as usize).min(w) {
                    let wx = (x1.min(xx as f64 + 1.0) - x0.max(xx as f64)).max(0.0);
                    let wt = wx * wy;
                    wsum += wt;
                    for k in 0..c {
                        acc[k] += wt * f64::from(img[c * (yy * w + xx) + k]);
                    }
                }
            }
            for k in 0..c {
                out[c * (y * ow + x) + k] = (acc[k] / wsum.max(1e-12)) as f32;
            }
        }
    }
    out
}

/// `a ∪ b` (same SH degree).
pub fn concat(a: &Gaussians<f32>, b: &Gaussians<f32>) -> Gaussians<f32> {
    let mut g = a.clone();
    g.means.extend_from_slice(&b.means);
    g.quats_wxyz.extend_from_slice(&b.quats_wxyz);
    g.log_scales.extend_from_slice(&b.log_scales);
    g.opacity_logits.extend_from_slice(&b.opacity_logits);
    g.sh.extend_from_slice(&b.sh);
    g
}

/// d loss / d (fx, fy) from a render's projections and screen-space gradients (classic mode):
/// the centre `m = f x / z + c` moves by `(m - c) / f`, and the 2D covariance without its
/// low-pass `Σ' = F M F` (`F = diag(fx, fy)`) changes as `dΣ'_ab / dfx = Σ'_ab (δ_ax + δ_bx) /
/// fx`, reaching the conic through `d conic = -conic dΣ conic`.
pub fn focal_grad(
    r: &nemosplat_splat::Render<f32>,
    screen: &[nemosplat_splat::ScreenGrad<f32>],
    cam: &Camera<f32>,
    eps2d: f32,
) -> (f64, f64) {
    let (mut gx, mut gy) = (0.0f64, 0.0f64);
    for (p, s) in r.projected.iter().zip(screen) {
        if !p.visible() {
            continue;
        }
        let (fx, fy) = (f64::from(cam.fx), f64::from(cam.fy));
        gx += f64::from(s.mean2d[0]) * (f64::from(p.mean2d[0]) - f64::from(cam.cx)) / fx;
        gy += f64::from(s.mean2d[1]) * (f64::from(p.mean2d[1]) - f64::from(cam.cy)) / fy;
        let [a, b, c] = p.conic.map(f64::from);
        let det = a * c - b * b;
        if det.abs() < 1e-30 {
            continue;
        }
        // Σ = conic^{-1}, then the low-pass taken off.
        let (sxx, sxy, syy) = (
            c / det - f64::from(eps2d),
            -b / det,
            a / det - f64::from(eps2d),
        );
        // G: the gradient as a symmetric matrix (gsplat's v_conic counts b once).
        let [va, vb, vc] = s.conic.map(f64::from);
        let g = [[va, 0.5 * vb], [0.5 * vb, vc]];
        let q = [[a, b], [b, c]];
        // H = conic G conic.
        let mut qg = [[0.0; 2]; 2];
        let mut hm = [[0.0; 2]; 2];
        for i in 0..2 {
            for j in 0..2 {
                qg[i][j] = (0..2).map(|k| q[i][k] * g[k][j]).sum();
            }
        }
        for i in 0..2 {
            for j in 0..2 {
                hm[i][j] = (0..2).map(|k| qg[i][k] * q[k][j]).sum();
            }
        }
        gx -= (hm[0][0] * 2.0 * sxx + 2.0 * hm[0][1] * sxy) / fx;
        gy -= (hm[1][1] * 2.0 * syy + 2.0 * hm[0][1] * sxy) / fy;
    }
    (gx, gy)
}

/// `Exp(xi) * m` for a left increment `xi = (t, omega)` (rotation by Rodrigues, translation
/// first order, as the tracking Jacobian is).
pub fn apply_left(m: &[[f64; 4]; 4], xi: [f64; 6]) -> [[f64; 4]; 4] {
    let w = [xi[3], xi[4], xi[5]];
    let th = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
    let k = [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]];
    let (a, b) = if th < 1e-12 {
        (1.0, 0.5)
    } else {
        (th.sin() / th, (1.0 - th.cos()) / (th * th))
    };
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            let kk: f64 = (0..3).map(|l| k[i][l] * k[l][j]).sum();
            r[i][j] = if i == j { 1.0 } else { 0.0 } + a * k[i][j] + b * kk;
        }
    }
    let mut out = [[0.0; 4]; 4];
    out[3][3] = 1.0;
    for i in 0..3 {
        for j in 0..4 {
            out[i][j] =
                (0..3).map(|l| r[i][l] * m[l][j]).sum::<f64>() + if j == 3 { xi[i] } else { 0.0 };
        }
    }
    out
}

/// Adam state of a Gaussian set, one per parameter array.
#[derive(Clone, Debug)]
struct GaussAdam {
    means: Adam,
    quats: Adam,
    scales: Adam,
    opac: Adam,
    sh: Adam,
    /// Accumulated NDC-scaled screen gradient norms and counts (densification).
    grad_acc: Vec<f32>,
    grad_n: Vec<u32>,
}

impl GaussAdam {
    fn new(g: &Gaussians<f32>) -> Self {
        let n = g.len();
        GaussAdam {
            means: Adam::new(3 * n),
            quats: Adam::new(4 * n),
            scales: Adam::new(3 * n),
            opac: Adam::new(n),
            sh: Adam::new(g.sh.len()),
            grad_acc: vec![0.0; n],
            grad_n: vec![0; n],
        }
    }
}

/// Learning rates (3DGS's, the position's scaled by the scene extent and decayed).
#[derive(Clone, Copy, Debug)]
struct Rates {
    means: f32,
    quats: f32,
    scales: f32,
    opac: f32,
    sh_dc: f32,
    sh_rest: f32,
}

impl Rates {
    /// Every rate times `k`.
    fn scaled(&self, k: f32) -> Self {
        Rates {
            means: self.means * k,
            quats: self.quats * k,
            scales: self.scales * k,
            opac: self.opac * k,
            sh_dc: self.sh_dc * k,
            sh_rest: self.sh_rest * k,
        }
    }
}

/// Updates the Gaussians `g` from gradients `gr` of the entries `range` of a concatenated set.
#[allow(clippy::too_many_arguments)]
fn step_gaussians(
    g: &mut Gaussians<f32>,
    st: &mut GaussAdam,
    gr: &nemosplat_splat::Gradients<f32>,
    offset: usize,
    rates: &Rates,
    active_degree: usize,
    ndc: (f32, f32),
) {
    let n = g.len();
    if n == 0 {
        return;
    }
    let k = g.num_coeffs();
    st.means.step(
        &mut g.means,
        &gr.means[3 * offset..3 * (offset + n)],
        rates.means,
    );
    st.quats.step(
        &mut g.quats_wxyz,
        &gr.quats_wxyz[4 * offset..4 * (offset + n)],
        rates.quats,
    );
    st.scales.step(
        &mut g.log_scales,
        &gr.log_scales[3 * offset..3 * (offset + n)],
        rates.scales,
    );
    st.opac.step(
        &mut g.opacity_logits,
        &gr.opacity_logits[offset..offset + n],
        rates.opac,
    );
    let ka = nemosplat_splat::num_sh_coeffs(active_degree);
    // SH above the active degree stays put; the rest learns at 1/20 of the DC rate (3DGS).
    let gsh = &gr.sh[3 * k * offset..3 * k * (offset + n)];
    let (dc, rest) = (rates.sh_dc, rates.sh_rest);
    let row_rates: Vec<f32> = (0..3 * k)
        .map(|i| match i / 3 {
            j if j >= ka => 0.0,
            0 => dc,
            _ => rest,
        })
        .collect();
    st.sh.step_rows(&mut g.sh, gsh, &row_rates);
    for i in 0..n {
        let s = &gr.screen[offset + i];
        let gx = s.mean2d[0] * ndc.0;
        let gy = s.mean2d[1] * ndc.1;
        let norm = (gx * gx + gy * gy).sqrt();
        if norm > 0.0 {
            st.grad_acc[i] += norm;
            st.grad_n[i] += 1;
        }
    }
}

/// Clone, split and prune (3DGS adaptive density control) the static set `g`.
fn densify(
    g: &mut Gaussians<f32>,
    st: &mut GaussAdam,
    cfg: &RefineConfig,
    extent: f32,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> (usize, usize, usize) {
    use rand::Rng;
    let n = g.len();
    let k3 = 3 * g.num_coeffs();
    let room = cfg.max_gaussians.saturating_sub(n);
    let mut keep = Vec::with_capacity(n);
    let mut add = Gaussians::empty(g.sh_degree);
    let (mut cloned, mut split, mut pruned) = (0, 0, 0);
    for i in 0..n {
        let op = 1.0 / (1.0 + (-g.opacity_logits[i]).exp());
        if op < cfg.prune_opacity {
            pruned += 1;
            continue;
        }
        let mean_grad = if st.grad_n[i] > 0 {
            st.grad_acc[i] / st.grad_n[i] as f32
        } else {
            0.0
        };
        let smax = (0..3)
            .map(|a| g.log_scales[3 * i + a].exp())
            .fold(0.0, f32::max);
        if mean_grad > cfg.densify_grad && cloned + 2 * split < room {
            let push = |add: &mut Gaussians<f32>, m: [f32; 3], ls: [f32; 3]| {
                add.means.extend_from_slice(&m);
                add.quats_wxyz
                    .extend_from_slice(&g.quats_wxyz[4 * i..4 * i + 4]);
                add.log_scales.extend_from_slice(&ls);
                add.opacity_logits.push(g.opacity_logits[i]);
                add.sh.extend_from_slice(&g.sh[k3 * i..k3 * i + k3]);
            };
            let m = [g.means[3 * i], g.means[3 * i + 1], g.means[3 * i + 2]];
            let ls = [
                g.log_scales[3 * i],
                g.log_scales[3 * i + 1],
                g.log_scales[3 * i + 2],
            ];
            if smax <= 0.01 * extent {
                keep.push(i);
                push(&mut add, m, ls);
                cloned += 1;
            } else {
                // Split into two, sampled from the Gaussian (axis-aligned approximation of
                // its extent), each 1.6 times smaller.
                for _ in 0..2 {
                    let mut mm = m;
                    for a in 0..3 {
                        let s = ls[a].exp();
                        mm[a] += s * (rng.gen::<f32>() * 2.0 - 1.0);
                    }
                    push(&mut add, mm, ls.map(|v| v - 1.6f32.ln()));
                }
                split += 1;
            }
        } else {
            keep.push(i);
        }
    }
    let pick = |v: &[f32], per: usize| -> Vec<f32> {
        keep.iter()
            .flat_map(|&i| v[per * i..per * i + per].iter().copied())
            .collect()
    };
    let mut out = Gaussians::empty(g.sh_degree);
    out.means = pick(&g.means, 3);
    out.quats_wxyz = pick(&g.quats_wxyz, 4);
    out.log_scales = pick(&g.log_scales, 3);
    out.opacity_logits = pick(&g.opacity_logits, 1);
    out.sh = pick(&g.sh, k3);
    let added = add.len();
    *g = concat(&out, &add);
    st.means.reindex(&keep, 3, added);
    st.quats.reindex(&keep, 4, added);
    st.scales.reindex(&keep, 3, added);
    st.opac.reindex(&keep, 1, added);
    st.sh.reindex(&keep, k3, added);
    st.grad_acc = vec![0.0; g.len()];
    st.grad_n = vec![0; g.len()];
    (cloned, split, pruned)
}

thread_local! {
    /// Seconds spent per phase of a step: render, loss, backward, updates.
    static STEP_TIMES: std::cell::RefCell<[f64; 4]> = const { std::cell::RefCell::new([0.0; 4]) };
}

/// One frame's fixed data at the working resolution.
#[derive(Clone, Debug)]
struct FrameData {
    /// Recorded frame `[h, w, 3]` at full and half working resolution.
    target: [Vec<f32>; 2],
    /// The network's depth, `<= 0` on open water, same two levels.
    prior: [Vec<f32>; 2],
}

/// The state being optimised.
#[derive(Clone, Debug)]
pub struct SceneParams {
    pub static_g: Gaussians<f32>,
    pub dynamic: Vec<Gaussians<f32>>,
    pub poses: Vec<[[f64; 4]; 4]>,
    /// Shared focal lengths at the input size.
    pub fx: f64,
    pub fy: f64,
    /// Per-frame principal points at the input size.
    pub centres: Vec<(f64, f64)>,
    pub medium: MediumField,
    pub input_size: (usize, usize),
}

impl SceneParams {
    /// Frame `i`'s camera at `w x h` (a scaled copy of the input size).
    pub fn camera(&self, i: usize, w: usize, h: usize) -> Camera<f32> {
        let s = w as f64 / self.input_size.0 as f64;
        let (cx, cy) = self.centres[i];
        Camera::from_parts(
            w,
            h,
            [self.fx * s, self.fy * s, cx * s, cy * s],
            self.poses[i],
        )
    }
}

/// One frame evaluated: the rendered set, its camera, the render, the loss with its gradients
/// and the per-pixel betas used.
struct Evaluated {
    g: Gaussians<f32>,
    cam: Camera<f32>,
    r: nemosplat_splat::Render<f32>,
    fl: objective::FrameLoss<f32>,
    beta: (Vec<f32>, Vec<f32>),
}

fn level_size(work: (usize, usize), level: usize) -> (usize, usize) {
    if level == 0 {
        work
    } else {
        ((work.0 / 2).max(8), (work.1 / 2).max(8))
    }
}

/// One frame's loss and gradients with the current parameters; `dyn_of`: whose dynamic set
/// joins the static one (a held-out frame borrows its nearest fitted frame's).
fn evaluate(
    p: &SceneParams,
    i: usize,
    dyn_of: usize,
    medium_of: usize,
    size: (usize, usize),
    target: &[f32],
    prior: &[f32],
    cfg: &RefineConfig,
) -> Result<Evaluated> {
    let (w, h) = size;
    let t0 = Instant::now();
    let g = concat(&p.static_g, &p.dynamic[dyn_of]);
    let cam = p.camera(i, w, h);
    let r = render(&g, &cam, &RenderSettings::default())?;
    STEP_TIMES.with(|t| t.borrow_mut()[0] += t0.elapsed().as_secs_f64());
    let t1 = Instant::now();
    let (bd, bb, b) = match cfg.medium {
        MediumRefine::Physical => {
            let (bd, bb) = p.medium.maps(medium_of, w, h);
            (bd, bb, p.medium.b_inf(medium_of))
        }
        MediumRefine::Off => (vec![0.0; 3 * w * h], vec![0.0; 3 * w * h], [0.0; 3]),
    };
    let rv = Rendered {
        width: w,
        height: h,
        rgb: &r.rgb,
        alpha: &r.alpha,
        depth_expected: &r.depth_expected,
    };
    let mv = MediumView {
        beta_d: &bd,
        beta_b: &bb,
        b_inf: b,
    };
    let wts = ObjectiveWeights {
        dssim: cfg.dssim,
        depth: cfg.depth_prior,
        gray_world: match cfg.medium {
            // Without a medium the render holds the water, which is not gray.
            MediumRefine::Physical => cfg.gray_world,
            MediumRefine::Off => 0.0,
        },
        open_water: match cfg.medium {
            MediumRefine::Physical => cfg.open_water,
            MediumRefine::Off => 0.0,
        },
    };
    let fl = frame_loss(&rv, &mv, target, prior, &wts);
    STEP_TIMES.with(|t| t.borrow_mut()[1] += t1.elapsed().as_secs_f64());
    Ok(Evaluated {
        g,
        cam,
        r,
        fl,
        beta: (bd, bb),
    })
}

/// Optimises the pose of frame `i` alone against `target` with everything else frozen
/// (a held-out frame): `steps` Adam steps on its left increment.
#[allow(clippy::too_many_arguments)]
pub fn fit_pose(
    p: &mut SceneParams,
    i: usize,
    dyn_of: usize,
    medium_of: usize,
    work: (usize, usize),
    targets: &[Vec<f32>; 2],
    priors: &[Vec<f32>; 2],
    steps: usize,
    extent: f64,
    cfg: &RefineConfig,
) -> Result<()> {
    let mut st = Adam::new(6);
    let mut cfg_p = cfg.clone();
    cfg_p.depth_prior = 0.0;
    for s in 0..steps {
        // Coarse to fine: the first half at half the working size (a wider basin).
        let level = usize::from(2 * s < steps);
        let size = level_size(work, level);
        let Evaluated { g, cam, r, fl, .. } = evaluate(
            p,
            i,
            dyn_of,
            medium_of,
            size,
            &targets[level],
            &priors[level],
            &cfg_p,
        )?;
        let cot = Cotangents {
            rgb: Some(&fl.d_rgb),
            alpha: Some(&fl.d_alpha),
            depth: None,
            depth_expected: Some(&fl.d_depth_expected),
        };
        let gr = render_backward(&g, &cam, &RenderSettings::default(), &r, &cot)?;
        let mut xi = [0f32; 6];
        let gxi: Vec<f32> = gr.xi_left.to_vec();
        let lr = 2e-3 * (1.0 - 0.9 * s as f32 / steps as f32);
        st.step(&mut xi, &gxi, lr);
        let t = extent as f32;
        let d = [xi[0] * t, xi[1] * t, xi[2] * t, xi[3], xi[4], xi[5]].map(f64::from);
        p.poses[i] = apply_left(&p.poses[i], d);
    }
    Ok(())
}

/// The frames the refinement fits (all but the held-out ones).
pub fn fitted_frames(n: usize, holdout: Option<Holdout>) -> Vec<usize> {
    (0..n)
        .filter(|&i| holdout.is_none_or(|h| !h.holds_out(i)))
        .collect()
}

/// The fitted frame nearest to `i` in index (the earlier one on a tie).
pub fn nearest_fitted(fitted: &[usize], i: usize) -> usize {
    let mut best = fitted[0];
    for &f in fitted {
        if f.abs_diff(i) < best.abs_diff(i) {
            best = f;
        }
    }
    best
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v.get(v.len() / 2).copied().unwrap_or(1.0)
}

/// Everything the optimisation reads, prepared once.
struct Prepared {
    params: SceneParams,
    /// The network's poses (the held-out frames start from them).
    network_poses: Vec<[[f64; 4]; 4]>,
    frames: Vec<FrameData>,
    /// Network probabilities `[H, W]` at the input size (for the fused masks).
    net_prob: Vec<Vec<f32>>,
    work: (usize, usize),
    /// Scene scale: the median surface depth of the network.
    extent: f64,
}

fn prepare(rec: &Reconstruction, recorded: &[Vec<f32>], cfg: &RefineConfig) -> Result<Prepared> {
    let n = rec.frames.len();
    let (w, h) = (rec.width, rec.height);
    if recorded.len() != n || recorded.iter().any(|r| r.len() != 3 * w * h) {
        return Err(PipelineError::Invalid(format!(
            "refinement: {} recorded frames for {n} reconstructed frames of {w}x{h}",
            recorded.len()
        )));
    }
    let ww = w.min(cfg.max_width);
    let wh = ((h as f64 * ww as f64 / w as f64).round() as usize).max(8);
    let work = (ww, wh);
    let half = level_size(work, 1);
    let mut maps = Vec::with_capacity(n);
    let mut frames = Vec::with_capacity(n);
    let mut net_prob = Vec::with_capacity(n);
    let mut depths = Vec::new();
    for (i, f) in rec.frames.iter().enumerate() {
        let m = f.maps.load(w, h)?;
        let prior_full: Vec<f32> = m
            .depth
            .iter()
            .zip(&m.water)
            .map(|(&d, &wt)| if wt { 0.0 } else { d })
            .collect();
        depths.extend(
            prior_full
                .iter()
                .filter(|&&d| d > 0.0)
                .step_by(97)
                .map(|&d| f64::from(d)),
        );
        let at = |v: &[f32], c: usize, s: (usize, usize)| resize_area(v, w, h, c, s.0, s.1);
        frames.push(FrameData {
            target: [at(&recorded[i], 3, work), at(&recorded[i], 3, half)],
            prior: [at(&prior_full, 1, work), at(&prior_full, 1, half)],
        });
        net_prob.push(m.dynamic_prob.clone());
        maps.push((m.medium.beta_d, m.medium.beta_b, m.medium.b_inf));
    }
    let medium = MediumField::from_maps(&maps, (6, 8));
    let fx = median(rec.frames.iter().map(|f| f.intrinsics.fx).collect());
    let fy = median(rec.frames.iter().map(|f| f.intrinsics.fy).collect());
    let params = SceneParams {
        static_g: budget::merge_to_budget(rec.scene.static_set(), cfg.init_gaussians)
            .to_splat()
            .with_sh_degree(cfg.sh_degree),
        dynamic: rec
            .scene
            .dynamic
            .iter()
            .zip(&rec.frames)
            .map(|(d, f)| {
                let mut g = d.to_splat().with_sh_degree(cfg.sh_degree);
                let k = f.intrinsics;
                let cam = Camera::from_parts(w, h, [k.fx, k.fy, k.cx, k.cy], f.cam_from_world);
                floor_to_footprint(&mut g, &cam, DYNAMIC_MIN_FOOTPRINT_PX);
                g
            })
            .collect(),
        poses: rec.frames.iter().map(|f| f.cam_from_world).collect(),
        fx,
        fy,
        centres: rec
            .frames
            .iter()
            .map(|f| (f.intrinsics.cx, f.intrinsics.cy))
            .collect(),
        medium,
        input_size: (w, h),
    };
    Ok(Prepared {
        network_poses: params.poses.clone(),
        params,
        frames,
        net_prob,
        work,
        extent: median(depths).max(1e-6),
    })
}

/// The medium's start estimated from the fitted frames ([`medium_init`]): every frame's
/// `B_inf` (a held-out frame takes its nearest fitted frame's) and, for
/// [`MediumInit::Estimated`], its betas with the residual grids zeroed (only that mode pays
/// for the depth bins). Keeps the network's medium where the frames give no estimate.
fn initialise_medium(pp: &mut Prepared, fitted: &[usize], mode: MediumInit) {
    let views: Vec<medium_init::FrameView<'_>> = fitted
        .iter()
        .map(|&i| medium_init::FrameView {
            rgb: &pp.frames[i].target[0],
            depth: &pp.frames[i].prior[0],
        })
        .collect();
    let net_b: Vec<[f32; 3]> = fitted.iter().map(|&i| pp.params.medium.b_inf(i)).collect();
    let (b_inf, betas) = match mode {
        MediumInit::Estimated => match medium_init::estimate(&views, &net_b) {
            Some(e) => {
                tracing::info!(beta_d = ?e.beta_d, beta_b = ?e.beta_b, "estimated medium");
                (e.b_inf, Some((e.beta_d, e.beta_b)))
            }
            None => {
                tracing::warn!(
                    "too few surface pixels to estimate the medium: the network's stays"
                );
                return;
            }
        },
        _ => match medium_init::veiling_lights(&views, &net_b) {
            Some(v) => (v.per_frame, None),
            None => return,
        },
    };
    let m = &mut pp.params.medium;
    for (k, &i) in fitted.iter().enumerate() {
        if let Some(b) = b_inf[k] {
            m.b_inf[3 * i..3 * i + 3].copy_from_slice(&b);
        }
    }
    for i in 0..pp.frames.len() {
        let near = nearest_fitted(fitted, i);
        if near != i {
            let b = m.b_inf(near);
            m.b_inf[3 * i..3 * i + 3].copy_from_slice(&b);
        }
        if let Some((bd, bb)) = betas {
            for c in 0..3 {
                m.log_beta_d[3 * i + c] = bd[c].ln();
                m.log_beta_b[3 * i + c] = bb[c].ln();
            }
        }
    }
    if betas.is_some() {
        m.res_d.fill(0.0);
        m.res_b.fill(0.0);
    }
}

/// Smallest standard deviation of a dynamic Gaussian, in pixels of its own frame at the input
/// size. The network's per-pixel dynamic Gaussians are about 0.3 px wide: from their own pose
/// they tile the frame, from any other (a held-out frame, a novel view) they alias into a
/// dotted grid (seen on boulder_201's turtle and deepsea_201's jellyfish); Mip-Splatting's 3D
/// filter at the sampling rate of the frame that saw them.
pub const DYNAMIC_MIN_FOOTPRINT_PX: f64 = 0.5;

/// Raises every axis of `g` whose standard deviation is below `px` pixels of `cam` at the
/// Gaussian's depth to that size.
pub fn floor_to_footprint(g: &mut Gaussians<f32>, cam: &Camera<f32>, px: f64) {
    let v = &cam.cam_from_world;
    for i in 0..g.len() {
        let x = [g.means[3 * i], g.means[3 * i + 1], g.means[3 * i + 2]];
        let z = v[2][0] * x[0] + v[2][1] * x[1] + v[2][2] * x[2] + v[2][3];
        if z <= 0.0 {
            continue;
        }
        let floor = (px * f64::from(z) / f64::from(cam.fx)).ln() as f32;
        for a in 0..3 {
            let ls = &mut g.log_scales[3 * i + a];
            *ls = ls.max(floor);
        }
    }
}

/// Per-frame pose and focal optimiser state.
struct CameraAdam {
    poses: Vec<Adam>,
    focal: Adam,
}

/// Runs the optimisation on prepared data; returns the report.
fn optimise(
    pp: &mut Prepared,
    fitted: &[usize],
    cfg: &RefineConfig,
    progress: &mut dyn FnMut(usize, usize, f64),
) -> Result<RefineReport> {
    let t0 = Instant::now();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut report = RefineReport {
        static_before: pp.params.static_g.len(),
        focal_before: pp.params.fx,
        working_size: pp.work,
        ..Default::default()
    };
    if matches!(cfg.split, SplitUpdate::ToStatic | SplitUpdate::Both) {
        report.moved_to_static = split::dynamic_to_static(pp, fitted);
    }
    if matches!(cfg.split, SplitUpdate::ToDynamic | SplitUpdate::Both) {
        report.made_dynamic = split::unexplained_to_dynamic(pp, fitted);
    }
    if cfg.split != SplitUpdate::Off {
        report.timings_s.push((
            "refinement: split update".into(),
            t0.elapsed().as_secs_f64(),
        ));
    }
    let t_opt = Instant::now();
    let p = &mut pp.params;
    let mut st_static = GaussAdam::new(&p.static_g);
    let mut st_dyn: Vec<GaussAdam> = p.dynamic.iter().map(GaussAdam::new).collect();
    let mut med_adam = [
        Adam::new(p.medium.log_beta_d.len()),
        Adam::new(p.medium.log_beta_b.len()),
        Adam::new(p.medium.b_inf.len()),
        Adam::new(p.medium.res_d.len()),
        Adam::new(p.medium.res_b.len()),
    ];
    let mut cams = CameraAdam {
        poses: (0..p.poses.len()).map(|_| Adam::new(6)).collect(),
        focal: Adam::new(1),
    };
    let extent = pp.extent as f32;
    let gauge = fitted[0];
    let mut order: Vec<usize> = Vec::new();
    let total = cfg.steps;
    let sh_ramp = (total / 2).max(1);
    for step in 0..total {
        if cfg
            .time_limit_s
            .is_some_and(|t| t0.elapsed().as_secs_f64() >= t)
        {
            break;
        }
        if order.is_empty() {
            order = fitted.to_vec();
            order.shuffle(&mut rng);
        }
        let i = order.pop().unwrap_or(gauge);
        let level = usize::from((step as f64) < cfg.coarse_fraction * total as f64);
        let size = level_size(pp.work, level);
        let frac = step as f32 / total as f32;
        let active = (cfg.sh_degree * step / sh_ramp).min(cfg.sh_degree);
        let fd = &pp.frames[i];
        let Evaluated {
            g,
            cam,
            r,
            fl,
            beta: (bd, bb),
        } = evaluate(p, i, i, i, size, &fd.target[level], &fd.prior[level], cfg)?;
        let cot = Cotangents {
            rgb: Some(&fl.d_rgb),
            alpha: Some(&fl.d_alpha),
            depth: None,
            depth_expected: Some(&fl.d_depth_expected),
        };
        let tb = Instant::now();
        let mut gr = render_backward(&g, &cam, &RenderSettings::default(), &r, &cot)?;
        let tu = Instant::now();
        STEP_TIMES.with(|t| t.borrow_mut()[2] += (tu - tb).as_secs_f64());
        let ns = p.static_g.len();
        if cfg.temporal > 0.0 {
            add_temporal_prior(&mut gr, ns, p, fitted, i, cfg, extent);
        }
        let lr = cfg.lr_scale as f32;
        let rates = Rates {
            means: 1.6e-4 * extent * (0.01f32).powf(frac),
            quats: 1e-3 * lr,
            scales: 5e-3 * lr,
            opac: 2.5e-2 * lr,
            sh_dc: 2.5e-3 * lr,
            sh_rest: 2.5e-3 / 20.0 * lr,
        };
        let ndc = (0.5 * size.0 as f32, 0.5 * size.1 as f32);
        step_gaussians(&mut p.static_g, &mut st_static, &gr, 0, &rates, active, ndc);
        step_gaussians(
            &mut p.dynamic[i],
            &mut st_dyn[i],
            &gr,
            ns,
            &rates.scaled(cfg.dynamic_lr_scale as f32),
            active,
            ndc,
        );
        if cfg.medium == MediumRefine::Physical {
            let mut mg = p.medium.zero_grad();
            p.medium.backward(
                i,
                size.0,
                size.1,
                (&bd, &bb),
                (&fl.d_beta_d, &fl.d_beta_b),
                fl.d_b_inf,
                &mut mg,
            );
            p.medium
                .regularise(i, cfg.tv as f32, cfg.jerlov as f32, &mut mg);
            let m = &mut p.medium;
            med_adam[0].step(&mut m.log_beta_d, &mg.log_beta_d, 5e-3);
            med_adam[1].step(&mut m.log_beta_b, &mg.log_beta_b, 5e-3);
            med_adam[2].step(&mut m.b_inf, &mg.b_inf, 2e-3);
            med_adam[3].step(&mut m.res_d, &mg.res_d, 5e-3);
            med_adam[4].step(&mut m.res_b, &mg.res_b, 5e-3);
            m.b_inf.iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0));
        }
        if cfg.camera == CameraRefine::PosesAndFocal {
            let lr = 1e-3 * (1.0 - 0.9 * frac);
            if i != gauge {
                let mut xi = [0f32; 6];
                cams.poses[i].step(&mut xi, &gr.xi_left, lr);
                let d = [
                    xi[0] * extent,
                    xi[1] * extent,
                    xi[2] * extent,
                    xi[3],
                    xi[4],
                    xi[5],
                ]
                .map(f64::from);
                p.poses[i] = apply_left(&p.poses[i], d);
            }
            let (gx, gy) = focal_grad(&r, &gr.screen, &cam, 0.3);
            let g_log = (f64::from(cam.fx) * gx + f64::from(cam.fy) * gy) as f32;
            let mut phi = [0f32];
            cams.focal.step(&mut phi, &[g_log], 0.2 * lr);
            let k = f64::from(phi[0]).exp();
            p.fx *= k;
            p.fy *= k;
        }
        let in_window = (step as f64) >= cfg.densify_from * total as f64
            && (step as f64) < cfg.densify_until * total as f64;
        if in_window && step > 0 && cfg.densify_every > 0 && step % cfg.densify_every == 0 {
            let (c, s, pr) = densify(&mut p.static_g, &mut st_static, cfg, extent, &mut rng);
            tracing::debug!(
                step,
                cloned = c,
                split = s,
                pruned = pr,
                n = p.static_g.len(),
                "densify"
            );
        }
        if cfg.opacity_reset_every > 0 && step > 0 && step % cfg.opacity_reset_every == 0 {
            let cap = (0.01f32 / 0.99).ln();
            p.static_g
                .opacity_logits
                .iter_mut()
                .for_each(|v| *v = v.min(cap));
        }
        STEP_TIMES.with(|t| t.borrow_mut()[3] += tu.elapsed().as_secs_f64());
        if step % 10 == 0 || step + 1 == total {
            report.curve.push((step, fl.loss, fl.l1, fl.ssim));
        }
        report.steps_done = step + 1;
        if step % 100 == 0 {
            tracing::info!(
                step,
                loss = fl.loss,
                static_gaussians = p.static_g.len(),
                seconds = t0.elapsed().as_secs_f64(),
                "refinement"
            );
        }
        progress(step + 1, total, fl.loss);
    }
    report.static_after = p.static_g.len();
    let st = STEP_TIMES.with(|t| std::mem::take(&mut *t.borrow_mut()));
    for (name, v) in ["render", "loss", "backward", "updates"].iter().zip(st) {
        report
            .timings_s
            .push((format!("refinement steps: {name}"), v));
    }
    report.focal_after = p.fx;
    report.timings_s.push((
        "refinement: optimisation".into(),
        t_opt.elapsed().as_secs_f64(),
    ));
    Ok(report)
}

/// Adds the temporal prior's gradient ([`temporal`]) of fitted frame `i`'s dynamic set, against
/// the previous and next fitted frames' sets, to `gr` (a render of the static set, `ns`
/// Gaussians, followed by frame `i`'s dynamic set).
fn add_temporal_prior(
    gr: &mut nemosplat_splat::Gradients<f32>,
    ns: usize,
    p: &SceneParams,
    fitted: &[usize],
    i: usize,
    cfg: &RefineConfig,
    extent: f32,
) {
    let Some(pos) = fitted.iter().position(|&f| f == i) else {
        return;
    };
    let neighbours: Vec<&Gaussians<f32>> = [pos.checked_sub(1), Some(pos + 1)]
        .into_iter()
        .flatten()
        .filter_map(|q| fitted.get(q))
        .map(|&j| &p.dynamic[j])
        .collect();
    let own = &p.dynamic[i];
    let radius = cfg.temporal_radius * f64::from(extent);
    let tp = temporal::temporal_prior(own, &neighbours, radius, cfg.temporal);
    let k3 = 3 * own.num_coeffs();
    for a in 0..own.len() {
        let gi = ns + a;
        for d in 0..3 {
            gr.means[3 * gi + d] += tp.grad.means[3 * a + d];
            gr.log_scales[3 * gi + d] += tp.grad.log_scales[3 * a + d];
            gr.sh[k3 * gi + d] += tp.grad.sh_dc[3 * a + d];
        }
        gr.opacity_logits[gi] += tp.grad.opacity_logits[a];
    }
    tracing::trace!(
        frame = i,
        loss = tp.loss,
        links = tp.links,
        "temporal prior"
    );
}

/// Fits each held-out frame's pose alone (scene frozen) with the medium and dynamic set of its
/// nearest fitted frame.
fn fit_holdout_poses(
    pp: &mut Prepared,
    fitted: &[usize],
    holdout: Holdout,
    cfg: &RefineConfig,
) -> Result<()> {
    let n = pp.params.poses.len();
    for i in (0..n).filter(|&i| holdout.holds_out(i)) {
        let near = nearest_fitted(fitted, i);
        // The network's pose relative to its nearest fitted frame, carried onto that frame's
        // refined pose: V_i = V_i,net V_near,net^-1 V_near,refined.
        let rel = mul4(
            &pp.network_poses[i],
            &nemosplat_data::poses::invert_rigid(&pp.network_poses[near]),
        );
        let transfer = mul4(&rel, &pp.params.poses[near]);
        // Between two fitted frames, their refined poses interpolated is the other candidate;
        // the start is whichever renders the frame better (half size, the frozen scene).
        let prev = fitted.iter().rev().find(|&&f| f < i).copied();
        let next = fitted.iter().find(|&&f| f > i).copied();
        let mut starts = vec![transfer];
        if let (Some(a), Some(b)) = (prev, next) {
            let t = (i - a) as f64 / (b - a) as f64;
            starts.push(crate::outputs::interpolate_pose(
                &pp.params.poses[a],
                &pp.params.poses[b],
                t,
            ));
        }
        let fd = pp.frames[i].clone();
        let half = level_size(pp.work, 1);
        let mut best = (f64::INFINITY, transfer);
        for v in starts {
            pp.params.poses[i] = v;
            let Evaluated { fl, .. } = evaluate(
                &pp.params,
                i,
                near,
                near,
                half,
                &fd.target[1],
                &fd.prior[1],
                cfg,
            )?;
            if fl.loss < best.0 {
                best = (fl.loss, v);
            }
        }
        pp.params.poses[i] = best.1;
        fit_pose(
            &mut pp.params,
            i,
            near,
            near,
            pp.work,
            &fd.target,
            &fd.prior,
            cfg.holdout_pose_steps,
            pp.extent,
            cfg,
        )?;
    }
    Ok(())
}

/// `a * b` of 4x4 matrices.
fn mul4(a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    let mut m = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            m[i][j] = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

/// Scales widened so that the Gaussians, fitted at `1 / s` of the input size, render at the
/// input size as they did when fitted: the rasterizer's low-pass of 0.3 px^2 at the working
/// size is `0.3 s^2` px^2 at the input size, of which the input-size render adds 0.3 itself;
/// the rest, `0.3 (s^2 - 1) (z / f)^2`, joins every axis's variance in 3D (Mip-Splatting's 3D
/// filter, with `z` the Gaussian's median depth over the cameras `cams` that have it in front).
fn widen_for_input_size(g: &mut Gaussians<f32>, cams: &[Camera<f32>], s: f64) {
    if s <= 1.0 + 1e-9 || cams.is_empty() {
        return;
    }
    for i in 0..g.len() {
        let x = [g.means[3 * i], g.means[3 * i + 1], g.means[3 * i + 2]];
        let mut zf: Vec<f64> = cams
            .iter()
            .filter_map(|c| {
                let v = &c.cam_from_world;
                let z = v[2][0] * x[0] + v[2][1] * x[1] + v[2][2] * x[2] + v[2][3];
                (z > 0.0).then(|| f64::from(z) / f64::from(c.fx))
            })
            .collect();
        if zf.is_empty() {
            continue;
        }
        zf.sort_by(|a, b| a.total_cmp(b));
        let r = zf[zf.len() / 2];
        let add = 0.3 * (s * s - 1.0) * r * r;
        for a in 0..3 {
            let ls = &mut g.log_scales[3 * i + a];
            let var = (2.0 * f64::from(*ls)).exp() + add;
            *ls = (0.5 * var.ln()) as f32;
        }
    }
}

/// `logit(P) = logit(P_net) + gamma (P_ev - 1/2)`, the paper's logit fusion with the refined
/// scene's dynamic coverage `P_ev` in place of the semantic score (`gamma = 8`: coverage 1 or 0
/// moves the log-odds by +-4).
pub fn fuse_evidence(p_net: f32, p_ev: f32) -> f32 {
    const GAMMA: f32 = 8.0;
    let p = p_net.clamp(1e-6, 1.0 - 1e-6);
    let l = (p / (1.0 - p)).ln() + GAMMA * (p_ev.clamp(0.0, 1.0) - 0.5);
    1.0 / (1.0 + (-l).exp())
}

/// Writes the refined parameters back into the reconstruction: Gaussians, cameras, media, and
/// per frame the maps the refined scene gives (depth, water from its coverage, the fused
/// dynamic probability, the recording restored with the refined water).
fn write_back(
    rec: &mut Reconstruction,
    pp: &Prepared,
    recorded: &[Vec<f32>],
    fitted: &[usize],
    cfg: &RefineConfig,
    refined_scene: bool,
) -> Result<()> {
    use nemosplat_scene::gaussian::GaussianSet;
    let (w, h) = (rec.width, rec.height);
    let mut params = pp.params.clone();
    let s = w as f64 / pp.work.0 as f64;
    if refined_scene {
        let cams: Vec<Camera<f32>> = fitted.iter().map(|&i| params.camera(i, w, h)).collect();
        widen_for_input_size(&mut params.static_g, &cams, s);
        for (i, d) in params.dynamic.iter_mut().enumerate() {
            let own = [pp.params.camera(i, w, h)];
            widen_for_input_size(d, &own, s);
        }
    }
    let p = &params;
    if refined_scene {
        rec.scene.set_static(GaussianSet::from_splat(&p.static_g));
        rec.scene.dynamic = p.dynamic.iter().map(GaussianSet::from_splat).collect();
        rec.scene.composite = nemosplat_scene::scene4d::Composite::Coverage;
    }
    for i in 0..rec.frames.len() {
        if !refined_scene && fitted.contains(&i) {
            continue;
        }
        let cam = if refined_scene {
            p.camera(i, w, h)
        } else {
            // Only the pose was fitted: the frame keeps the network's intrinsics.
            let k = rec.frames[i].intrinsics;
            Camera::from_parts(w, h, [k.fx, k.fy, k.cx, k.cy], p.poses[i])
        };
        rec.scene.frames[i].camera = cam.clone();
        let f = &mut rec.frames[i];
        f.cam_from_world = p.poses[i];
        f.intrinsics = nemosplat_data::format::Intrinsics {
            fx: f64::from(cam.fx),
            fy: f64::from(cam.fy),
            cx: f64::from(cam.cx),
            cy: f64::from(cam.cy),
        };
        if !refined_scene {
            continue;
        }
        let near = nearest_fitted(fitted, i);
        let g = concat(&p.static_g, &p.dynamic[near]);
        let r = render(&g, &cam, &RenderSettings::default())?;
        let mut maps = f.maps.load(w, h)?;
        let (bd, bb) = match cfg.medium {
            MediumRefine::Physical => p.medium.maps(near, w, h),
            MediumRefine::Off => (vec![0.0; 3 * w * h], vec![0.0; 3 * w * h]),
        };
        maps.medium.beta_d = bd;
        maps.medium.beta_b = bb;
        maps.medium.b_inf = match cfg.medium {
            MediumRefine::Physical => p.medium.b_inf(near),
            MediumRefine::Off => [0.0; 3],
        };
        // Coverage is read where the Gaussians were fitted (the working size, un-widened) and
        // brought to the input size: at the input size the gaps between splats fitted smaller
        // would read as open water.
        let (ww, wh) = pp.work;
        let cam_w = pp.params.camera(i, ww, wh);
        let coverage = |g: &Gaussians<f32>| -> Result<Vec<f32>> {
            let rw = render(g, &cam_w, &RenderSettings::default())?;
            Ok(resize_area(&rw.alpha, ww, wh, 1, w, h))
        };
        let alpha = coverage(&concat(&pp.params.static_g, &pp.params.dynamic[near]))?;
        let prior = resize_area(&pp.frames[i].prior[0], ww, wh, 1, w, h);
        let open = open_water(
            &alpha,
            &prior,
            &recorded[i],
            maps.medium.b_inf,
            cfg.water_alpha,
        );
        maps.depth = (0..w * h)
            .map(|q| {
                if open[q] {
                    rec.scene.water_depth
                } else if alpha[q] < cfg.water_alpha {
                    // A surface the refined scene does not cover: the network's depth.
                    prior[q]
                } else {
                    r.depth_expected[q]
                }
            })
            .collect();
        maps.water = open;
        if cfg.split != SplitUpdate::Off {
            let dyn_alpha = coverage(&pp.params.dynamic[near])?;
            maps.dynamic_prob = pp.net_prob[i]
                .iter()
                .zip(&dyn_alpha)
                .map(|(&pn, &pe)| fuse_evidence(pn, pe))
                .collect();
        }
        maps.restored = Some(crate::network::restored_frame(
            &recorded[i],
            &maps.depth,
            &maps.medium,
            &maps.water,
        )?);
        f.b_inf = maps.medium.b_inf;
        f.maps = match (&f.maps, &rec.spill) {
            (crate::outputs::MapsStore::Spilled(path), _) => {
                crate::outputs::MapsStore::spill(&maps, path)?
            }
            _ => crate::outputs::MapsStore::Memory(Box::new(maps)),
        };
    }
    Ok(())
}

/// Mean absolute difference from `B_inf` (over the channels) below which an uncovered pixel's
/// recording is the veiling light: a ray that meets no surface records `B_inf`, so an uncovered
/// pixel that differs more holds a surface the refined scene missed (measured with direct
/// tracking on coral_201: at 0.03 every open-water pixel passes and 44 % of the surfaces the
/// rebuilt scene leaves uncovered, 15 % on boulder_201).
pub const WATER_COLOUR_TOLERANCE: f32 = 0.03;

/// The refined water mask, `[H, W]`: where the refined scene's coverage `alpha` stays below
/// `water_alpha` and either the network saw no surface (`prior <= 0`) or the recording `rgb`
/// looks like the veiling light `b_inf` ([`WATER_COLOUR_TOLERANCE`]).
pub fn open_water(
    alpha: &[f32],
    prior: &[f32],
    rgb: &[f32],
    b_inf: [f32; 3],
    water_alpha: f32,
) -> Vec<bool> {
    alpha
        .iter()
        .zip(prior)
        .zip(rgb.chunks_exact(3))
        .map(|((&a, &d), px)| {
            let off = (0..3).map(|c| (px[c] - b_inf[c]).abs()).sum::<f32>() / 3.0;
            a < water_alpha && (d <= 0.0 || off < WATER_COLOUR_TOLERANCE)
        })
        .collect()
}

/// The contact sheet's frames as the feed-forward scene renders them (`I_obs`, `J_GS`).
fn feed_forward_thumbs(rec: &Reconstruction) -> Result<Vec<(usize, [Vec<f32>; 2])>> {
    use nemosplat_scene::scene4d::{Content, Water};
    let mut out = Vec::new();
    for i in crate::outputs::contact_frames(rec.frames.len()) {
        let m = rec.frames[i].maps.load(rec.width, rec.height)?.medium;
        let r = rec.scene.render(
            &rec.scene.frames[i].camera,
            Content::WithDynamicOf(i),
            Water::With,
            Some(&m),
        )?;
        out.push((i, [r.observed.unwrap_or_default(), r.clean]));
    }
    Ok(out)
}

/// The test-time refinement of `rec` against its recorded frames (`[H, W, 3]` each, the
/// reconstruction's size), held-out frames left out of every fit but their own pose.
/// `progress(step, steps, loss)`.
pub fn refine(
    rec: &mut Reconstruction,
    recorded: &[Vec<f32>],
    holdout: Option<Holdout>,
    cfg: &RefineConfig,
    mut progress: impl FnMut(usize, usize, f64),
) -> Result<RefineReport> {
    cfg.check()?;
    let t0 = Instant::now();
    let fitted = fitted_frames(rec.frames.len(), holdout);
    if fitted.is_empty() {
        return Err(PipelineError::Invalid(
            "refinement: no frame left to fit".into(),
        ));
    }
    let mut pp = prepare(rec, recorded, cfg)?;
    rec.feed_forward_thumbs = feed_forward_thumbs(rec)?;
    let t_prep = t0.elapsed().as_secs_f64();
    let tt = Instant::now();
    if cfg.track != PoseTracking::Off && cfg.camera == CameraRefine::PosesAndFocal {
        track::track(&mut pp, &fitted, cfg.track_steps, cfg)?;
    }
    let t_track = tt.elapsed().as_secs_f64();
    if cfg.medium == MediumRefine::Physical && cfg.medium_init != MediumInit::Network {
        initialise_medium(&mut pp, &fitted, cfg.medium_init);
    }
    // The tracking's renders are its own phase, not the optimisation's steps.
    STEP_TIMES.with(|t| *t.borrow_mut() = [0.0; 4]);
    let mut report = optimise(&mut pp, &fitted, cfg, &mut progress)?;
    let t1 = Instant::now();
    if let Some(hd) = holdout {
        fit_holdout_poses(&mut pp, &fitted, hd, cfg)?;
    }
    let t_hold = t1.elapsed().as_secs_f64();
    let t2 = Instant::now();
    write_back(rec, &pp, recorded, &fitted, cfg, true)?;
    report
        .timings_s
        .insert(0, ("refinement: pose tracking".into(), t_track));
    report
        .timings_s
        .insert(0, ("refinement: preparation".into(), t_prep));
    report
        .timings_s
        .push(("refinement: held-out poses".into(), t_hold));
    report.timings_s.push((
        "refinement: refined maps".into(),
        t2.elapsed().as_secs_f64(),
    ));
    Ok(report)
}

/// Without refinement: only the held-out frames' poses are fitted (scene frozen, the network's
/// pose as the start), so held-out scores compare feed-forward and refined alike.
pub fn fit_holdout_only(
    rec: &mut Reconstruction,
    recorded: &[Vec<f32>],
    holdout: Holdout,
    cfg: &RefineConfig,
) -> Result<()> {
    let fitted = fitted_frames(rec.frames.len(), Some(holdout));
    if fitted.is_empty() {
        return Err(PipelineError::Invalid(
            "held-out frames: no frame left to fit".into(),
        ));
    }
    let mut pp = prepare(rec, recorded, cfg)?;
    fit_holdout_poses(&mut pp, &fitted, holdout, cfg)?;
    write_back(rec, &pp, recorded, &fitted, cfg, false)
}
