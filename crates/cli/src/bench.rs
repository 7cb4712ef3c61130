//! `nemosplat bench render`: forward and forward+backward timings of the CPU rasterizer on random
//! scenes, with medians, throughput and peak memory, printed as a Markdown table.
//!
//! The scene: N Gaussians uniformly inside the view frustum at depth 2 to 10, angular size
//! (sigma / z) log-uniform in [0.0008, 0.008] (0.4 to 4 px sigma at 640x480, twice that at 1280x720),
//! random rotations, opacity sigmoid(U(-2, 3)), SH degree 3, camera with focal 0.8 * width.

use crate::alloc;
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use nemosplat_splat::{render, render_backward, Camera, Cotangents, Gaussians, RenderSettings};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

/// What to benchmark.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// The CPU rasterizer.
    Render(BenchRenderArgs),
    /// Write the benchmark scene (and a camera for it) so other tools can render the same input.
    Scene(BenchSceneArgs),
    /// The geometry estimator (random weights): time per frame and memory.
    Model(crate::bench_model::BenchModelArgs),
    /// The guided-filter mask refinement of `reconstruct`, per frame.
    Refine(BenchRefineArgs),
}

/// Arguments of `nemosplat bench refine`.
#[derive(Debug, Args)]
pub struct BenchRefineArgs {
    /// Frame sizes WxH.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "320x240,1280x720,1920x1080"
    )]
    pub sizes: Vec<String>,
    /// Window radius as a fraction of the width (reconstruct's default).
    #[arg(long, default_value_t = 0.1)]
    pub radius: f32,
    /// Timed repetitions per size (after one warm-up).
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
}

/// `nemosplat bench refine`: median time and peak heap of the guided filter on a random frame
/// and probability, and, at sizes up to 320x240, of the direct-sum reference it is tested
/// against.
fn bench_refine(a: &BenchRefineArgs) -> Result<()> {
    use nemosplat_pipeline::refine::{guided_filter, guided_filter_reference};
    println!("{}", nemosplat_splat::simd::machine_line());
    println!(
        "nemosplat bench refine: guided filter (colour guide), radius {} of the width, eps 1e-5; {} timed runs per size (median), {} rayon threads",
        a.radius,
        a.repeats,
        rayon::current_num_threads()
    );
    println!();
    println!("| frame | radius px | fast ms | peak heap MiB | bytes / pixel | reference ms |");
    println!("|---|---:|---:|---:|---:|---:|");
    for size in &a.sizes {
        let (w, h) = parse_size(size)?;
        let r = ((a.radius * w as f32).round() as usize).max(1);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let guide: Vec<f32> = (0..w * h * 3).map(|_| rng.gen::<f32>()).collect();
        let p: Vec<f32> = (0..w * h).map(|_| rng.gen::<f32>()).collect();
        guided_filter(&guide, &p, w, h, r, 1e-5)?;
        let mut t = Vec::new();
        let before = alloc::current();
        alloc::reset_peak();
        for _ in 0..a.repeats {
            let t0 = Instant::now();
            let q = guided_filter(&guide, &p, w, h, r, 1e-5)?;
            t.push(t0.elapsed().as_secs_f64() * 1e3);
            drop(q);
        }
        let peak = alloc::peak().saturating_sub(before);
        let reference = if w * h <= 320 * 240 {
            let t0 = Instant::now();
            guided_filter_reference(&guide, &p, w, h, r, 1e-5)?;
            format!("{:.0}", t0.elapsed().as_secs_f64() * 1e3)
        } else {
            "-".into()
        };
        println!(
            "| {w}x{h} | {r} | {:.1} | {:.1} | {:.0} | {reference} |",
            median(t),
            peak as f64 / (1024.0 * 1024.0),
            peak as f64 / (w * h) as f64
        );
    }
    Ok(())
}

/// Arguments of `nemosplat bench scene`.
#[derive(Debug, Args)]
pub struct BenchSceneArgs {
    /// Number of Gaussians.
    #[arg(long, default_value_t = 100_000)]
    pub n: usize,
    /// Output PLY (INRIA layout, SH degree 3).
    #[arg(long)]
    pub out: std::path::PathBuf,
    /// Also write the matching `camera.json` here.
    #[arg(long)]
    pub camera: Option<std::path::PathBuf>,
    /// Image size WxH of that camera.
    #[arg(long, default_value = "640x480")]
    pub size: String,
    /// Random seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

fn parse_size(size: &str) -> Result<(usize, usize)> {
    size.split_once('x')
        .and_then(|(w, h)| Some((w.parse::<usize>().ok()?, h.parse::<usize>().ok()?)))
        .filter(|&(w, h)| w > 0 && h > 0)
        .with_context(|| format!("bad size `{size}` (expected WxH)"))
}

/// The benchmark camera: identity pose, focal 0.8 * width, centred principal point.
pub fn bench_camera(w: usize, h: usize) -> Camera<f32> {
    Camera::looking_forward(w, h, 0.8 * w as f32)
}

fn write_scene(a: &BenchSceneArgs) -> Result<()> {
    let (w, h) = parse_size(&a.size)?;
    let g = bench_scene(a.n, a.seed);
    nemosplat_splat::ply::write_ply(
        &a.out,
        &g,
        nemosplat_splat::ply::PlyFormat::BinaryLittleEndian,
    )?;
    if let Some(p) = &a.camera {
        let c = bench_camera(w, h);
        let file = nemosplat_splat::CameraFile {
            width: w,
            height: h,
            fx: c.fx as f64,
            fy: c.fy as f64,
            cx: c.cx as f64,
            cy: c.cy as f64,
            cam_from_world: nemosplat_splat::real::cast4(&c.cam_from_world),
            near: c.near as f64,
            far: c.far as f64,
        };
        nemosplat_splat::io_util::write_atomic(p, &serde_json::to_vec_pretty(&file)?)?;
    }
    println!("wrote {} Gaussians to {}", a.n, a.out.display());
    Ok(())
}

/// Arguments of `nemosplat bench render`.
#[derive(Debug, Args)]
pub struct BenchRenderArgs {
    /// Gaussian counts.
    #[arg(long, value_delimiter = ',', default_value = "10000,100000,1000000")]
    pub counts: Vec<usize>,
    /// Resolutions WxH.
    #[arg(long, value_delimiter = ',', default_value = "640x480,1280x720")]
    pub sizes: Vec<String>,
    /// Timed repetitions per measurement (after one warm-up).
    #[arg(long, default_value_t = 7)]
    pub repeats: usize,
    /// Also write the table as JSON here.
    #[arg(long)]
    pub json: Option<std::path::PathBuf>,
}

/// Random benchmark scene (see the module doc).
pub fn bench_scene(n: usize, seed: u64) -> Gaussians<f32> {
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

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    v[v.len() / 2]
}

#[derive(Debug, serde::Serialize)]
struct Row {
    gaussians: usize,
    width: usize,
    height: usize,
    visible: usize,
    intersections: usize,
    forward_ms: f64,
    forward_backward_ms: f64,
    gaussians_per_s: f64,
    /// Median of `Render::composite_weights`.
    weights_ms: f64,
    peak_forward_mib: f64,
    peak_forward_backward_mib: f64,
    /// Medians of the forward phases: project, bin, rasterize, compose.
    phases_ms: [f64; 4],
}

/// Runs the benchmark and prints the table.
pub fn run(cmd: &BenchCommand) -> Result<()> {
    let a = match cmd {
        BenchCommand::Render(a) => a,
        BenchCommand::Scene(s) => return write_scene(s),
        BenchCommand::Model(m) => return crate::bench_model::run(m),
        BenchCommand::Refine(r) => return bench_refine(r),
    };
    let threads = rayon::current_num_threads();
    let mut rows = Vec::new();
    let mib = |b: usize| b as f64 / (1024.0 * 1024.0);
    for size in &a.sizes {
        let (w, h) = parse_size(size)?;
        let cam = bench_camera(w, h);
        for &n in &a.counts {
            let g = bench_scene(n, 1);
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
            alloc::reset_peak();
            for _ in 0..a.repeats {
                let t = Instant::now();
                let r = render(&g, &cam, &s)?;
                fwd.push(t.elapsed().as_secs_f64() * 1e3);
                let tm = r.timings;
                for (v, x) in
                    phases
                        .iter_mut()
                        .zip([tm.project_ms, tm.bin_ms, tm.raster_ms, tm.compose_ms])
                {
                    v.push(x);
                }
                drop(r);
            }
            let phases = phases.map(median);
            let peak_f = alloc::peak();
            let mut fb = Vec::new();
            alloc::reset_peak();
            for _ in 0..a.repeats {
                let t = Instant::now();
                let r = render(&g, &cam, &s)?;
                let gr = render_backward(&g, &cam, &s, &r, &cot)?;
                fb.push(t.elapsed().as_secs_f64() * 1e3);
                drop((r, gr));
            }
            let peak_fb = alloc::peak();
            // The per-pixel compositing weights (the oracle's colour fit reads them once per
            // frame), after a forward pass.
            let r = render(&g, &cam, &s)?;
            let mut cw = Vec::new();
            for _ in 0..a.repeats {
                let t = Instant::now();
                let w = r.composite_weights();
                cw.push(t.elapsed().as_secs_f64() * 1e3);
                drop(w);
            }
            drop(r);
            let f = median(fwd);
            let row = Row {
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
            };
            tracing::info!(?row, "measured");
            rows.push(row);
        }
    }
    println!("{}", nemosplat_splat::simd::machine_line());
    println!(
        "nemosplat bench render: {} rayon threads, kernels: forward {:?}, backward {:?}; {} timed runs per cell (median), SH degree 3",
        threads,
        nemosplat_splat::simd::level(),
        nemosplat_splat::simd::level().min(nemosplat_splat::simd::Level::Avx2),
        a.repeats
    );
    println!();
    println!("| Gaussians | image | visible | tile isects | forward ms | fwd+bwd ms | fwd+bwd / fwd | weights ms | Gaussians/s (fwd) | peak heap fwd MiB | peak heap fwd+bwd MiB |");
    println!("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for r in &rows {
        println!(
            "| {} | {}x{} | {} | {} | {:.1} | {:.1} | {:.2} | {:.1} | {:.2e} | {:.0} | {:.0} |",
            r.gaussians,
            r.width,
            r.height,
            r.visible,
            r.intersections,
            r.forward_ms,
            r.forward_backward_ms,
            r.forward_backward_ms / r.forward_ms,
            r.weights_ms,
            r.gaussians_per_s,
            r.peak_forward_mib,
            r.peak_forward_backward_mib
        );
    }
    println!();
    println!("Forward phases (median ms): project / bin+sort / rasterize / compose");
    println!();
    println!("| Gaussians | image | project | bin | rasterize | compose |");
    println!("|---:|---|---:|---:|---:|---:|");
    for r in &rows {
        let p = r.phases_ms;
        println!(
            "| {} | {}x{} | {:.1} | {:.1} | {:.1} | {:.1} |",
            r.gaussians, r.width, r.height, p[0], p[1], p[2], p[3]
        );
    }
    if let Some(hwm) = alloc::rss_high_water() {
        println!();
        println!("process RSS high-water mark: {:.0} MiB", mib(hwm));
    }
    if let Some(p) = &a.json {
        let s = serde_json::to_vec_pretty(&rows)?;
        nemosplat_splat::io_util::write_atomic(p, &s)?;
    }
    Ok(())
}
