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
    /// Batch runs: the first warms up (allocator, caches), the others are timed (median); 1
    /// times a single cold run (what `full`, at 70 s a batch, can afford).
    #[arg(long, default_value_t = 3)]
    pub batch_runs: usize,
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
    /// Also write, per configuration, `DIR/CONFIG.safetensors` (the random weights under their
    /// checkpoint keys, `input.images`, the batch outputs `batch.*` and the streamed frames'
    /// outputs `stream.K.*`) and `DIR/CONFIG.json` (the configuration and these settings): what
    /// the PyTorch twin (`scripts/bench_pytorch/`) loads and checks itself against.
    #[arg(long)]
    pub export: Option<std::path::PathBuf>,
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
    let recording = nemosplat_model::Recording::new(&src);
    let net = GeometryNet::from_source(&recording, &cfg)?;
    let weights = recording.tensors.into_inner();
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
    let runs = a.batch_runs.max(1);
    if runs > 1 {
        drop(net.forward_batch(&images)?);
    }
    alloc::reset_peak();
    let base = alloc::current();
    let mut times = Vec::new();
    let mut out = None;
    for _ in 0..runs.saturating_sub(1).max(1) {
        drop(out.take());
        let t = Instant::now();
        out = Some(net.forward_batch(&images)?);
        times.push(t.elapsed().as_secs_f64() / s as f64);
    }
    let batch_s = median(times);
    let batch_peak = alloc::peak().saturating_sub(base);
    let out = out.ok_or_else(|| anyhow::anyhow!("no batch run"))?;
    let mut export = Export::new(a.export.is_some(), weights, &images);
    export.outputs("batch", &out)?;
    drop(out);

    let img = |i: usize| -> Result<Tensor> { Ok(images.get(0)?.narrow(0, i % s, 1)?) };
    let mut st = net.stream(CameraStream::PerIteration, CachePolicy::Unbounded);
    export.outputs("stream.0", &net.stream_step(&img(0)?, &mut st)?)?;
    let per_frame_cache = st.cache_bytes();
    alloc::reset_peak();
    let base = alloc::current();
    let mut times = Vec::new();
    for i in 0..a.steps.max(1) {
        let t = Instant::now();
        let out = net.stream_step(&img(i + 1)?, &mut st)?;
        times.push(t.elapsed().as_secs_f64());
        export.outputs(&format!("stream.{}", i + 1), &out)?;
    }
    let stream_s = median(times);
    let stream_peak = alloc::peak().saturating_sub(base);
    drop(st);
    if let Some(dir) = &a.export {
        export.write(dir, &cfg, a)?;
    }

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

/// What `--export` writes for one configuration (empty when it is off, so the timed runs
/// allocate nothing for it).
struct Export {
    tensors: std::collections::HashMap<String, Tensor>,
    on: bool,
}

impl Export {
    fn new(
        on: bool,
        weights: std::collections::BTreeMap<String, Tensor>,
        images: &Tensor,
    ) -> Export {
        let mut tensors = std::collections::HashMap::new();
        if on {
            tensors.extend(weights);
            tensors.insert("input.images".into(), images.clone());
        }
        Export { tensors, on }
    }

    /// The camera encoding of the last iteration, depth and confidence under `prefix.`.
    fn outputs(&mut self, prefix: &str, out: &nemosplat_model::GeometryOutput) -> Result<()> {
        if self.on {
            for (k, t) in [
                ("pose_enc", out.pose_enc()?),
                ("depth", &out.depth),
                ("depth_conf", &out.depth_conf),
            ] {
                self.tensors.insert(format!("{prefix}.{k}"), t.clone());
            }
        }
        Ok(())
    }

    /// `dir/NAME.safetensors` and `dir/NAME.json`, each through a temporary file and a rename.
    fn write(&self, dir: &std::path::Path, cfg: &GeometryConfig, a: &BenchModelArgs) -> Result<()> {
        use anyhow::Context;
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let st = dir.join(format!("{}.safetensors", cfg.name));
        let tmp = dir.join(format!(".{}.safetensors.tmp", cfg.name));
        candle_core::safetensors::save(&self.tensors, &tmp)
            .with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, &st).with_context(|| format!("cannot write {}", st.display()))?;
        let json = serde_json::json!({
            "config": cfg,
            "batch_frames": a.batch_frames.max(1),
            "batch_runs": a.batch_runs.max(1),
            "steps": a.steps.max(1),
            "camera_stream": "per_iteration",
        });
        nemosplat_splat::atomic_write::write_atomic(
            &dir.join(format!("{}.json", cfg.name)),
            serde_json::to_string_pretty(&json)?.as_bytes(),
        )
        .with_context(|| format!("cannot write {}.json in {}", cfg.name, dir.display()))?;
        Ok(())
    }
}

/// Runs the benchmark and prints the table.
pub fn run(a: &BenchModelArgs) -> Result<()> {
    let steal = nemosplat_splat::simd::StealMeter::start();
    let mut rows = Vec::new();
    for c in &a.configs {
        rows.push(bench_one(a, c)?);
    }
    if a.json {
        let doc = serde_json::json!({
            "machine": nemosplat_splat::simd::machine_line(),
            "threads": rayon::current_num_threads(),
            "cpu_steal_share": steal.share(),
            "rows": rows,
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    println!("{}", nemosplat_splat::simd::machine_line());
    println!(
        "geometry estimator, random weights, f32, {} threads; batch of {} frames (median of {} runs after {} warm-up), median of {} streaming steps",
        rayon::current_num_threads(),
        a.batch_frames,
        a.batch_runs.saturating_sub(1).max(1),
        usize::from(a.batch_runs > 1),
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
    println!();
    println!("{}", steal.line());
    Ok(())
}
