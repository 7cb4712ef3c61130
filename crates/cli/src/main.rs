//! `nemosplat`: the command-line tool, thin over the libraries: it parses and prints. One module
//! per subcommand (`demo`, `render`, `quality`, `reconstruct`, `refine`, `convert`, `eval`,
//! `synth`, `benchmark`, `train`, `calibrate`, `bench`); `clap` lists them with `--help`.

mod alloc;
mod bench_cmd;
mod bench_model_cmd;
mod benchmark_cmd;
mod calibrate_cmd;
mod convert_cmd;
mod demo_cmd;
mod eval_cmd;
mod progress;
mod quality_cmd;
mod reconstruct_cmd;
mod refine_cmd;
mod render_cmd;
mod synth_cmd;
mod train_cmd;
mod view_cmd;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[global_allocator]
static GLOBAL: alloc::Counting = alloc::Counting;

/// NemoSplat-rs: feed-forward 4D Gaussian splatting for underwater video.
#[derive(Debug, Parser)]
#[command(name = "nemosplat", version, about)]
struct Cli {
    /// Number of worker threads (default: all cores).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Render a 3DGS scene (.ply or .splat) from a camera to PNG, depth PNG and raw safetensors.
    Render(render_cmd::RenderArgs),
    /// No-reference underwater image quality (UCIQE, UIQM) of one or more images.
    Quality(quality_cmd::QualityArgs),
    /// Reconstruct the 4D scene of a video or image folder (oracle mode: from ground truth).
    Reconstruct(Box<reconstruct_cmd::ReconstructArgs>),
    /// Test-time refinement of a reconstruction against its footage (scene, medium, cameras).
    Refine(Box<refine_cmd::RefineArgs>),
    /// Convert a PyTorch checkpoint (StreamVGGT .pth) to safetensors, without Python.
    Convert(convert_cmd::ConvertArgs),
    /// Score predictions against ground truth (ATE, PSNR, SSIM, LPIPS; metrics.json, table.md).
    Eval(eval_cmd::EvalArgs),
    /// Synthesise an underwater sequence with full ground truth (dataset format).
    Synth(synth_cmd::SynthArgs),
    /// Synthesise an unseen sequence, reconstruct it with the shipped model, score it and
    /// compare with baselines (the README's main command).
    Demo(demo_cmd::DemoArgs),
    /// A trained model's reconstructions against simple baselines (ATE, depth AbsRel, mask
    /// IoU, novel views, restoration): benchmark.md / benchmark.json.
    Benchmark(benchmark_cmd::BenchmarkArgs),
    /// Train the network (staged schedule, checkpoints, exact resume, loss log and curve).
    Train(train_cmd::TrainArgs),
    /// Choose the dynamic-mask threshold tau on validation reconstructions (calibration.md).
    Calibrate(calibrate_cmd::CalibrateArgs),
    /// Serve a reconstruction as a web page: the 4D scene in the browser (Spark), with the
    /// water, the input cameras and the recorded frames.
    View(view_cmd::ViewArgs),
    /// Benchmarks that print a table of medians and peak memory.
    #[command(subcommand)]
    Bench(bench_cmd::BenchCommand),
}

fn main() {
    alloc::keep_freed_pages();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("NEMOSPLAT_LOG")
                .unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    if let Err(e) = run() {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let cli = Cli::parse();
    if let Some(t) = cli.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()?;
    }
    dispatch(&cli.command)
}

/// Runs `nemosplat ARGS...` in this process (what `demo` chains).
pub(crate) fn run_args(args: &[String]) -> Result<()> {
    let cli =
        Cli::try_parse_from(std::iter::once("nemosplat".to_string()).chain(args.iter().cloned()))?;
    dispatch(&cli.command)
}

fn dispatch(command: &Command) -> Result<()> {
    match command {
        Command::Render(a) => render_cmd::run(a),
        Command::Bench(b) => bench_cmd::run(b),
        Command::Quality(q) => quality_cmd::run(q),
        Command::Synth(s) => synth_cmd::run(s),
        Command::Eval(e) => eval_cmd::run(e),
        Command::Convert(c) => convert_cmd::run(c),
        Command::Reconstruct(r) => reconstruct_cmd::run(r),
        Command::Train(t) => train_cmd::run(t),
        Command::Benchmark(b) => benchmark_cmd::run(b),
        Command::Demo(d) => demo_cmd::run(d),
        Command::Calibrate(c) => calibrate_cmd::run(c),
        Command::Refine(r) => refine_cmd::run(r),
        Command::View(v) => view_cmd::run(v),
    }
}
