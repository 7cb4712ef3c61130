//! `nemosplat bench model`: forward time per frame and peak memory of the geometry estimator
//! (random weights) for the named configurations at their reference resolution, in batch and
//! streaming mode, and the streaming memory at 10, 50 and 200 frames with and without the
//! bounded cache. Prints a Markdown table; `--json` for machines.

use crate::alloc;
use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};
use clap::Args;
use nemosplat_model::{CachePolicy, CameraStream, GeometryConfig, GeometryNet, RandomInit};
use nemosplat_splat::bench::median;
use std::time::Instant;

/// Arguments of `nemosplat bench model`.
#[derive(Debug, Args)]
pub struct BenchModelArgs {
    /// Configurations to time.
    #[arg(long, value_delimiter = ',', default_value = "tiny,small,full")]
    pub configs: Vec<String>,
    /// Frames of the batch run.
    #[arg(long, default_value_t = 4)]
    pub batch_frames: usize,
    /// Timed streaming steps (after one warm-up step).
    #[arg(long, default_value_t = 3)]
    pub steps: usize,
    /// Sequence lengths of the memory runs.
    #[arg(long, value_delimiter = ',', default_value = "10,50,200")]
    pub memory_frames: Vec<usize>,
    /// Recent frames kept by the bounded cache (plus frame 0).
    #[arg(long, default_value_t = 16)]
    pub window: usize,
    /// Longest memory run actually streamed for a configuration, in seconds of estimated time;
    /// longer ones are computed from the measured bytes per cached frame (marked "computed").
    #[arg(long, default_value_t = 120.0)]
    pub max_stream_s: f64,
    /// Print JSON instead of the table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, serde::Serialize)]
struct MemRow {
    frames: usize,
    policy: String,
    cache_mib: f64,
    peak_mib: f64,
    measured: bool,
}

#[derive(Debug, serde::Serialize)]
struct Row {
    config: String,
    params: usize,
    input: String,
    batch_s_per_frame: f64,
    batch_peak_mib: f64,
    stream_s_per_frame: f64,
    stream_peak_mib: f64,
    cache_mib_per_frame: f64,
    memory: Vec<MemRow>,
}

fn mib(b: usize) -> f64 {
    b as f64 / (1024.0 * 1024.0)
}

/// The reference input of a configuration: its width and a 4:3 height (multiple of 14).
fn input_hw(cfg: &GeometryConfig) -> (usize, usize) {
    let w = cfg.input_width;
    let h = ((w as f64 * 0.75 / cfg.patch_size as f64).round() as usize).max(1) * cfg.patch_size;
    (h, w)
}

fn frames(s: usize, h: usize, w: usize) -> Result<Tensor> {
    let n = s * 3 * h * w;
    let v: Vec<f32> = (0..n)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0)
        .collect();
    Ok(Tensor::from_vec(v, (1, s, 3, h, w), &Device::Cpu)?)
}

fn bench_one(a: &BenchModelArgs, name: &str) -> Result<Row> {
    let Some(cfg) = GeometryConfig::preset(name) else {
        bail!("unknown configuration {name:?} (tiny, small, full)");
    };
    let src = RandomInit {
        seed: 1,
        dtype: DType::F32,
        device: Device::Cpu,
    };
    let t0 = Instant::now();
    let net = GeometryNet::from_source(&src, &cfg)?;
    let params = {
        let rec = nemosplat_model::ShapeRecorder::default();
        GeometryNet::from_source(&rec, &cfg)?;
        let k = rec.keys.into_inner();
        k.values().map(|s| s.iter().product::<usize>()).sum()
    };
    tracing::info!(
        config = name,
        params,
        init_s = t0.elapsed().as_secs_f64(),
        "random weights"
    );
    let (h, w) = input_hw(&cfg);
    let s = a.batch_frames.max(1);
    let images = frames(s, h, w)?;
    alloc::reset_peak();
    let base = alloc::current();
    let t = Instant::now();
    let out = net.forward_batch(&images)?;
    let batch_s = t.elapsed().as_secs_f64() / s as f64;
    drop(out);
    let batch_peak = alloc::peak().saturating_sub(base);

    let img = |i: usize| -> Result<Tensor> { Ok(images.get(0)?.narrow(0, i % s, 1)?) };
    let mut st = net.stream(CameraStream::PerIteration, CachePolicy::Unbounded);
    net.stream_step(&img(0)?, &mut st)?;
    let per_frame_cache = st.cache_bytes();
    alloc::reset_peak();
    let base = alloc::current();
    let mut times = Vec::new();
    for i in 0..a.steps.max(1) {
        let t = Instant::now();
        net.stream_step(&img(i + 1)?, &mut st)?;
        times.push(t.elapsed().as_secs_f64());
    }
    let stream_s = median(times);
    let stream_peak = alloc::peak().saturating_sub(base);
    drop(st);

    let mut memory = Vec::new();
    for &n in &a.memory_frames {
        for policy in [
            CachePolicy::Unbounded,
            CachePolicy::Window { recent: a.window },
        ] {
            let label = match policy {
                CachePolicy::Unbounded => "unbounded".to_string(),
                CachePolicy::Window { recent } => format!("frame 0 + {recent}"),
            };
            let kept = match policy {
                CachePolicy::Unbounded => n,
                CachePolicy::Window { recent } => n.min(1 + recent),
            };
            if stream_s * n as f64 > a.max_stream_s {
                memory.push(MemRow {
                    frames: n,
                    policy: label,
                    cache_mib: mib(per_frame_cache * kept),
                    peak_mib: f64::NAN,
                    measured: false,
                });
                continue;
            }
            let mut st = net.stream(CameraStream::PerIteration, policy);
            alloc::reset_peak();
            let base = alloc::current();
            for i in 0..n {
                net.stream_step(&img(i)?, &mut st)?;
            }
            memory.push(MemRow {
                frames: n,
                policy: label,
                cache_mib: mib(st.cache_bytes()),
                peak_mib: mib(alloc::peak().saturating_sub(base)),
                measured: true,
            });
        }
    }
    Ok(Row {
        config: name.to_string(),
        params,
        input: format!("{w}x{h}"),
        batch_s_per_frame: batch_s,
        batch_peak_mib: mib(batch_peak),
        stream_s_per_frame: stream_s,
        stream_peak_mib: mib(stream_peak),
        cache_mib_per_frame: mib(per_frame_cache),
        memory,
    })
}

/// Runs the benchmark and prints the table.
pub fn run(a: &BenchModelArgs) -> Result<()> {
    let mut rows = Vec::new();
    for c in &a.configs {
        rows.push(bench_one(a, c)?);
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!("{}", nemosplat_splat::simd::machine_line());
    println!(
        "geometry estimator, random weights, f32, {} threads; batch of {} frames, median of {} streaming steps",
        rayon::current_num_threads(),
        a.batch_frames,
        a.steps
    );
    println!("| config | params | input | batch s/frame | batch peak MiB | stream s/frame | stream peak MiB | cache MiB/frame |");
    println!("|---|---:|---|---:|---:|---:|---:|---:|");
    for r in &rows {
        println!(
            "| {} | {:.1} M | {} | {:.4} | {:.0} | {:.4} | {:.0} | {:.2} |",
            r.config,
            r.params as f64 / 1e6,
            r.input,
            r.batch_s_per_frame,
            r.batch_peak_mib,
            r.stream_s_per_frame,
            r.stream_peak_mib,
            r.cache_mib_per_frame
        );
    }
    println!();
    println!("| config | frames | cache | cache MiB | peak heap MiB (streaming run) |");
    println!("|---|---:|---|---:|---:|");
    for r in &rows {
        for m in &r.memory {
            let peak = if m.measured {
                format!("{:.0}", m.peak_mib)
            } else {
                "computed, not run".into()
            };
            println!(
                "| {} | {} | {} | {:.1} | {} |",
                r.config, m.frames, m.policy, m.cache_mib, peak
            );
        }
    }
    Ok(())
}
