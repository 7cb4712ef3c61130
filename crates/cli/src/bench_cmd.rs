//! `nemosplat bench render` (speed; `benchmark_cmd` is quality against baselines): forward and forward+backward timings of the CPU rasterizer on random
//! scenes, with medians, throughput and peak memory, printed as a Markdown table.
//!
//! The scene: N Gaussians uniformly inside the view frustum at depth 2 to 10, angular size
//! (sigma / z) log-uniform in [0.0008, 0.008] (0.4 to 4 px sigma at 640x480, twice that at 1280x720),
//! random rotations, opacity sigmoid(U(-2, 3)), SH degree 3, camera with focal 0.8 * width.

use crate::alloc;
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use nemosplat_splat::bench::median;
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
    Model(crate::bench_model_cmd::BenchModelArgs),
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
    let steal = nemosplat_splat::simd::StealMeter::start();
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
    println!();
    println!("{}", steal.line());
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

fn write_scene(a: &BenchSceneArgs) -> Result<()> {
    let (w, h) = parse_size(&a.size)?;
    let g = nemosplat_splat::bench::scene(a.n, a.seed);
    nemosplat_splat::ply::write_ply(
        &a.out,
        &g,
        nemosplat_splat::ply::PlyFormat::BinaryLittleEndian,
    )?;
    if let Some(p) = &a.camera {
        let file = nemosplat_splat::bench::camera(w, h).cast::<f64>();
        nemosplat_splat::atomic_write::write_atomic(p, &serde_json::to_vec_pretty(&file)?)?;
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

/// Runs the benchmark and prints the table.
pub fn run(cmd: &BenchCommand) -> Result<()> {
    let a = match cmd {
        BenchCommand::Render(a) => a,
        BenchCommand::Scene(s) => return write_scene(s),
        BenchCommand::Model(m) => return crate::bench_model_cmd::run(m),
        BenchCommand::Refine(r) => return bench_refine(r),
    };
    let steal = nemosplat_splat::simd::StealMeter::start();
    let threads = rayon::current_num_threads();
    let mut rows = Vec::new();
    let mib = |b: usize| b as f64 / (1024.0 * 1024.0);
    for size in &a.sizes {
        let (w, h) = parse_size(size)?;
        for &n in &a.counts {
            let row = nemosplat_splat::bench::measure(n, w, h, a.repeats, &alloc::Meter)?;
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
    println!();
    println!("Backward phases (median ms): tile sweeps / per-splat merge / parameters and camera");
    println!();
    println!("| Gaussians | image | sweeps | merge | parameters |");
    println!("|---:|---|---:|---:|---:|");
    for r in &rows {
        let p = r.backward_phases_ms;
        println!(
            "| {} | {}x{} | {:.1} | {:.1} | {:.1} |",
            r.gaussians, r.width, r.height, p[0], p[1], p[2]
        );
    }
    let kernel_calls = a.repeats.max(5);
    let (ns, blocks) = nemosplat_splat::bench::tile_kernel_ns_per_block(kernel_calls);
    println!();
    println!(
        "Tile kernel alone (one 16x16 tile covered by {} splats, {} blocks a call, one thread): {:.2} ns per 8-pixel block at {:?} (median of {} calls)",
        nemosplat_splat::bench::TILE_KERNEL_SPLATS,
        blocks,
        ns,
        nemosplat_splat::simd::level(),
        kernel_calls
    );
    if let Some(hwm) = alloc::rss_high_water() {
        println!();
        println!("process RSS high-water mark: {:.0} MiB", mib(hwm));
    }
    println!();
    println!("{}", steal.line());
    if let Some(p) = &a.json {
        let s = serde_json::to_vec_pretty(&rows)?;
        nemosplat_splat::atomic_write::write_atomic(p, &s)?;
    }
    Ok(())
}
