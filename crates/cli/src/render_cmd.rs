//! `nemosplat render`: rasterize a PLY or `.splat` scene from a `camera.json` to PNG / safetensors.

use anyhow::{bail, Context, Result};
use clap::Args;
use nemosplat_splat::atomic_write::write_atomic;
use nemosplat_splat::{render, Camera, Gaussians, RasterizeMode, Render, RenderSettings};
use std::path::{Path, PathBuf};

/// Arguments of `nemosplat render`.
#[derive(Debug, Args)]
pub struct RenderArgs {
    /// Scene file: INRIA 3DGS `.ply`, antimatter15 `.splat` or Niantic `.spz` (version 3).
    #[arg(long)]
    pub scene: PathBuf,
    /// Camera JSON: {"width","height","fx","fy","cx","cy","cam_from_world": 4x4 row-major, "near"?, "far"?}.
    #[arg(long)]
    pub camera: PathBuf,
    /// Output colour image (8-bit PNG, values clamped to [0, 1]).
    #[arg(long)]
    pub out: PathBuf,
    /// Optional 16-bit PNG of the expected depth times `--depth-scale` (0 where nothing was hit).
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// Depth PNG units per scene unit (1000: millimetres for a scene in metres).
    #[arg(long, default_value_t = 1000.0)]
    pub depth_scale: f64,
    /// Optional float32 safetensors with `rgb [H,W,3]`, `alpha [H,W]`, `depth [H,W]` (accumulated)
    /// and `depth_expected [H,W]`.
    #[arg(long)]
    pub raw: Option<PathBuf>,
    /// Rasterize mode.
    #[arg(long, default_value = "classic", value_parser = parse_mode)]
    pub mode: RasterizeMode,
    /// Background colour `r,g,b` in [0, 1].
    #[arg(long, default_value = "0,0,0", value_parser = parse_rgb)]
    pub background: [f32; 3],
    /// Tile size in pixels (changes speed only).
    #[arg(long, default_value_t = 16)]
    pub tile_size: usize,
}

fn parse_mode(s: &str) -> Result<RasterizeMode, String> {
    s.parse()
}

fn parse_rgb(s: &str) -> Result<[f32; 3], String> {
    let v: Vec<f32> = s
        .split(',')
        .map(|t| {
            t.trim()
                .parse::<f32>()
                .map_err(|_| format!("`{t}` is not a number"))
        })
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [r, g, b] if v.iter().all(|x| x.is_finite()) => Ok([*r, *g, *b]),
        _ => Err(format!("expected three finite numbers r,g,b, got `{s}`")),
    }
}

/// Reads a scene by extension (`.ply`, `.splat`, `.spz`).
pub fn read_scene(path: &Path) -> Result<Gaussians<f32>> {
    Ok(nemosplat_splat::read_scene(path)?)
}

/// PNG bytes of an 8-bit RGB image from `[H, W, 3]` floats.
pub fn rgb_png(rgb: &[f32], w: usize, h: usize) -> Result<Vec<u8>> {
    Ok(nemosplat_data::io::encode_rgb_png(rgb, w, h)?)
}

/// PNG bytes of a 16-bit grey image of `values * scale` (clamped to 0..65535).
pub fn depth_png(values: &[f32], w: usize, h: usize, scale: f64) -> Result<Vec<u8>> {
    let px: Vec<u16> = values
        .iter()
        .map(|&d| (d as f64 * scale).round().clamp(0.0, 65535.0) as u16)
        .collect();
    let img: image::ImageBuffer<image::Luma<u16>, Vec<u16>> =
        image::ImageBuffer::from_raw(w as u32, h as u32, px).context("depth buffer size")?;
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)?;
    Ok(out)
}

/// safetensors bytes holding float32 `rgb`, `alpha`, `depth`, `depth_expected`.
pub fn raw_safetensors(r: &Render<f32>) -> Result<Vec<u8>> {
    use safetensors::tensor::{Dtype, TensorView};
    let (h, w) = (r.height, r.width);
    let le = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let bufs = [
        ("rgb", le(&r.rgb), vec![h, w, 3]),
        ("alpha", le(&r.alpha), vec![h, w]),
        ("depth", le(&r.depth), vec![h, w]),
        ("depth_expected", le(&r.depth_expected), vec![h, w]),
    ];
    let views: Vec<(&str, TensorView<'_>)> = bufs
        .iter()
        .map(|(n, b, s)| Ok((*n, TensorView::new(Dtype::F32, s.clone(), b)?)))
        .collect::<Result<_>>()?;
    Ok(safetensors::serialize(views, None)?)
}

/// Runs `nemosplat render`.
pub fn run(a: &RenderArgs) -> Result<()> {
    // Everything is read and checked before any output is touched.
    let g = read_scene(&a.scene)?;
    let cam = Camera::<f64>::read(&a.camera)?.cast::<f32>();
    if !(a.depth_scale.is_finite() && a.depth_scale > 0.0) {
        bail!("--depth-scale must be a positive number");
    }
    let settings = RenderSettings {
        mode: a.mode,
        background: a.background,
        tile_size: a.tile_size,
        ..Default::default()
    };
    let t0 = std::time::Instant::now();
    let r =
        render(&g, &cam, &settings).with_context(|| format!("rendering {}", a.scene.display()))?;
    tracing::info!(
        gaussians = g.len(),
        visible = r.num_visible(),
        ms = t0.elapsed().as_secs_f64() * 1e3,
        "rendered {}x{}",
        cam.width,
        cam.height
    );
    let png = rgb_png(&r.rgb, cam.width, cam.height)?;
    let depth = match &a.depth {
        Some(_) => Some(depth_png(
            &r.depth_expected,
            cam.width,
            cam.height,
            a.depth_scale,
        )?),
        None => None,
    };
    let raw = match &a.raw {
        Some(_) => Some(raw_safetensors(&r)?),
        None => None,
    };
    write_atomic(&a.out, &png)?;
    if let (Some(p), Some(b)) = (&a.depth, depth) {
        write_atomic(p, &b)?;
    }
    if let (Some(p), Some(b)) = (&a.raw, raw) {
        write_atomic(p, &b)?;
    }
    println!(
        "rendered {} Gaussians ({} visible) at {}x{} -> {}",
        g.len(),
        r.num_visible(),
        cam.width,
        cam.height,
        a.out.display()
    );
    Ok(())
}
