//! `nemosplat-splat`: Gaussian primitives, the pinhole camera, spherical harmonics, and a CPU tile
//! rasterizer exact to gsplat 1.5.3 (forward and backward, framework-free over slices, parallel
//! with rayon), with its candle autograd adapter and the INRIA PLY / antimatter15 `.splat` formats.
//!
//! NemoSplat renders its pristine radiance J_GS,i by rasterizing the union of the static and the
//! frame's dynamic Gaussians (paper, Problem Formulation; the paper uses gsplat). The conventions
//! followed here are those of `shared/fixtures/raster/README.md`.
//!
//! What it does not do: the water (see the `medium` crate), scene partition and fusion (`scene`),
//! GPU execution, densification or any optimiser of its own.

pub mod atomic_write;
pub mod autograd;
pub mod bench;
pub mod camera;
pub mod error;
pub mod gaussians;
pub mod ply;
pub mod project;
pub mod quat;
pub mod raster;
pub mod reference;
pub mod render;
pub mod scalar;
pub mod sh;
pub mod simd;
pub mod splat_format;
pub mod spz;

pub use camera::{Camera, Intrinsics};
pub use error::{Result, ShapeError, SplatError};
pub use gaussians::{num_sh_coeffs, Gaussians};
pub use project::{CullReason, Projected, RasterizeMode, ScreenGrad};
pub use raster::CompositeWeights;
pub use render::{
    project, render, render_backward, render_layers, render_projected, render_with_overlay,
    BackwardTimings, Cotangents, Gradients, Images, Render, RenderSettings,
};
pub use scalar::{Mat3, Mat4, Real};

/// The Gaussian scene file formats, told apart by extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SceneFormat {
    /// INRIA PLY (binary little-endian when written), lossless.
    Ply,
    /// antimatter15 `.splat` (degree 0, bytes).
    Splat,
    /// Niantic `.spz` version 3 ([`spz`]).
    Spz,
}

impl SceneFormat {
    /// The format of `path`'s extension, if it is a scene's.
    pub fn of(path: &std::path::Path) -> Option<SceneFormat> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "ply" => Some(SceneFormat::Ply),
            "splat" => Some(SceneFormat::Splat),
            "spz" => Some(SceneFormat::Spz),
            _ => None,
        }
    }
}

/// Reads a scene in the format of its extension (`.ply`, `.splat`, `.spz`).
pub fn read_scene(path: &std::path::Path) -> Result<Gaussians<f32>> {
    match SceneFormat::of(path) {
        Some(SceneFormat::Ply) => ply::read_ply(path),
        Some(SceneFormat::Splat) => splat_format::read_splat(path),
        Some(SceneFormat::Spz) => spz::read_spz(path),
        None => Err(SplatError::File {
            path: path.to_path_buf(),
            msg: "unknown scene format (expected .ply, .splat or .spz)".into(),
        }),
    }
}

/// Writes a scene in the format of its extension, to a temporary file renamed into place.
pub fn write_scene(path: &std::path::Path, g: &Gaussians<f32>) -> Result<()> {
    match SceneFormat::of(path) {
        Some(SceneFormat::Ply) => ply::write_ply(path, g, ply::PlyFormat::BinaryLittleEndian),
        Some(SceneFormat::Splat) => splat_format::write_splat(path, g),
        Some(SceneFormat::Spz) => spz::write_spz(path, g),
        None => Err(SplatError::File {
            path: path.to_path_buf(),
            msg: "unknown scene format (expected .ply, .splat or .spz)".into(),
        }),
    }
}
