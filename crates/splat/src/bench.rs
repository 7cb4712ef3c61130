//! The rasterizer's benchmark (what `nemosplat bench render` prints): a deterministic random
//! scene and camera, and the median forward, forward+backward and compositing-weight timings,
//! visible Gaussians, tile intersections and the peak heap of one scene size.
//!
//! The scene: N Gaussians uniformly inside the view frustum at depth 2 to 10, angular size
//! (sigma / z) log-uniform in [0.0008, 0.008] (0.4 to 4 px sigma at 640x480, twice that at
//! 1280x720), random rotations, opacity sigmoid(U(-2, 3)), SH degree 3, camera with focal 0.8 *
//! width.

use crate::{render, render_backward, Camera, Cotangents, Gaussians, RenderSettings, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

/// A heap high-water meter (the binary's counting allocator).
pub trait PeakMeter {
    /// Starts a new high-water mark.
    fn reset(&self);
    /// Bytes at the high-water mark since the last reset.
    fn peak(&self) -> usize;
}

/// [`scene`] with its harmonics cut to `degree` (at most 3).
pub fn scene_of_degree(n: usize, seed: u64, degree: usize) -> Gaussians<f32> {
    let mut g = scene(n, seed);
    let k = crate::num_sh_coeffs(degree.min(3));
    g.sh =
        g.sh.chunks_exact(48)
            .flat_map(|s| s[..3 * k].to_vec())
            .collect();
    g.sh_degree = degree.min(3);
    g
}

/// Random benchmark scene (see the module doc).
pub fn scene(n: usize, seed: u64) -> Gaussians<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut g = Gaussians::empty(3);
    g.means.reserve(3 * n);
    g.sh.reserve(48 * n);
    let (tx, ty) = (0.625f32, 0.47f32);
    for _ in 0..n {
        let z: f32 = rng.gen_range(2.0..10.0);
        g.means
            .extend([rng.gen_range(-tx..tx) * z, rng.gen_range(-ty..ty) * z, z]);
        for _ in 0..4 {
            g.quats_wxyz.push(rng.gen_range(-1.0f32..1.0));
        }
        let ang = rng.gen_range(0.0008f32.ln()..0.008f32.ln()).exp();
        for _ in 0..3 {
            g.log_scales
                .push((ang * z * rng.gen_range(0.5f32..1.5)).ln());
        }
        g.opacity_logits.push(rng.gen_range(-2.0..3.0));
        for k in 0..16 {
            let s = if k == 0 { 1.0 } else { 0.15 };
            for _ in 0..3 {
                g.sh.push(rng.gen_range(-s..s));
            }
        }
    }
    g
}

/// The benchmark camera: identity pose, focal 0.8 * width, centred principal point.
pub fn camera(w: usize, h: usize) -> Camera<f32> {
    Camera::looking_forward(w, h, 0.8 * w as f32)
}

/// Median (the upper one for an even count; NaN for none).
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    v[v.len() / 2]
}

/// One measured cell of the table.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Row {
    pub gaussians: usize,
    pub width: usize,
    pub height: usize,
    pub visible: usize,
    pub intersections: usize,
    pub forward_ms: f64,
    pub forward_backward_ms: f64,
    pub gaussians_per_s: f64,
    /// Median of `Render::composite_weights`.
    pub weights_ms: f64,
    pub peak_forward_mib: f64,
    pub peak_forward_backward_mib: f64,
    /// Medians of the forward phases: project, bin, rasterize, compose.
    pub phases_ms: [f64; 4],
    /// Medians of the backward phases: tile sweeps, per-splat merge, parameter chain rule.
    pub backward_phases_ms: [f64; 3],
}

/// Times `n` Gaussians at `w x h`: one warm-up, then `repeats` runs of each measurement.
pub fn measure(n: usize, w: usize, h: usize, repeats: usize, meter: &dyn PeakMeter) -> Result<Row> {
    let mib = |b: usize| b as f64 / (1024.0 * 1024.0);
    let cam = camera(w, h);
    let g = scene(n, 1);
    let s = RenderSettings::<f32>::default();
    let cot_rgb = vec![0.3f32; 3 * w * h];
    let cot_a = vec![-0.1f32; w * h];
    let cot_d = vec![0.01f32; w * h];
    let cot = Cotangents {
        rgb: Some(&cot_rgb),
        alpha: Some(&cot_a),
        depth: Some(&cot_d),
        depth_expected: None,
    };
    // Warm-up, then timed runs; peak heap includes the scene and the cotangent images.
    let r = render(&g, &cam, &s)?;
    let (visible, isect) = (r.num_visible(), r.num_intersections());
    drop(r);
    let mut fwd = Vec::new();
    let mut phases: [Vec<f64>; 4] = Default::default();
    meter.reset();
    for _ in 0..repeats {
        let t = Instant::now();
        let r = render(&g, &cam, &s)?;
        fwd.push(t.elapsed().as_secs_f64() * 1e3);
        let tm = r.timings;
        for (v, x) in phases
            .iter_mut()
            .zip([tm.project_ms, tm.bin_ms, tm.raster_ms, tm.compose_ms])
        {
            v.push(x);
        }
        drop(r);
    }
    let phases = phases.map(median);
    let peak_f = meter.peak();
    let mut fb = Vec::new();
    let mut bphases: [Vec<f64>; 3] = Default::default();
    meter.reset();
    for _ in 0..repeats {
        let t = Instant::now();
        let r = render(&g, &cam, &s)?;
        let gr = render_backward(&g, &cam, &s, &r, &cot)?;
        fb.push(t.elapsed().as_secs_f64() * 1e3);
        let tm = gr.timings;
        for (v, x) in bphases
            .iter_mut()
            .zip([tm.raster_ms, tm.merge_ms, tm.params_ms])
        {
            v.push(x);
        }
        drop((r, gr));
    }
    let peak_fb = meter.peak();
    // The per-pixel compositing weights (the oracle's colour fit reads them once per
    // frame), after a forward pass.
    let r = render(&g, &cam, &s)?;
    let mut cw = Vec::new();
    for _ in 0..repeats {
        let t = Instant::now();
        let w = r.composite_weights();
        cw.push(t.elapsed().as_secs_f64() * 1e3);
        drop(w);
    }
    drop(r);
    let f = median(fwd);
    Ok(Row {
        gaussians: n,
        width: w,
        height: h,
        visible,
        intersections: isect,
        forward_ms: f,
        forward_backward_ms: median(fb),
        weights_ms: median(cw),
        gaussians_per_s: n as f64 / (f / 1e3),
        peak_forward_mib: mib(peak_f),
        peak_forward_backward_mib: mib(peak_fb),
        phases_ms: phases,
        backward_phases_ms: bphases.map(median),
    })
}

/// Splats over the tile of [`tile_kernel_ns_per_block`].
pub const TILE_KERNEL_SPLATS: usize = 500;

/// The forward tile kernel alone: nanoseconds per evaluated 8-pixel block (sigma, exp and
/// compositing) at the current SIMD level, median of `repeats` calls over one 16x16 tile that
/// [`TILE_KERNEL_SPLATS`] splats cover (see `raster::time_tile_kernel`), and the blocks of one
/// call.
pub fn tile_kernel_ns_per_block(repeats: usize) -> (f64, usize) {
    let (blocks, secs) = crate::raster::time_tile_kernel(TILE_KERNEL_SPLATS, repeats);
    (secs * 1e9 / blocks as f64, blocks)
}
