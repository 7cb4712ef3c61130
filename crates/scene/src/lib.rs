//! `nemosplat-scene`: from per-pixel predictions to the 4D scene of the paper's Problem
//! Formulation — per-pixel Gaussians unprojected from depth and pose ([`unproject`]), activated
//! as AnySplat's `UnifiedGaussianAdapter` ([`gaussian`]), split by the dynamic mask into one
//! static set and per-frame dynamic sets ([`partition`]), the static set fused across frames
//! by voxels ([`voxel`], AnySplat's `voxelizaton_with_fusion`), the 4D scene that renders any
//! frame or novel pose with or without water ([`scene4d`]), and the colours that minimise the
//! rendering loss for fixed geometry ([`fit`], the oracle's appearance). Plain Rust over `f32` slices; the
//! numbers follow `shared/fixtures/anysplat/README.md`.
//!
//! What it does not do: predict anything (that is `nemosplat-model`), or train.

use nemosplat_splat::ShapeError;
pub mod fit;
pub mod gaussian;
pub mod partition;
pub mod scene4d;
pub mod unproject;
pub mod voxel;

/// Errors of the scene crate.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error(transparent)]
    Shape(#[from] nemosplat_splat::ShapeError),
    #[error("{0}")]
    Invalid(String),
    #[error("rasterizer: {0}")]
    Splat(#[from] nemosplat_splat::SplatError),
    #[error("medium: {0}")]
    Medium(#[from] nemosplat_medium::MediumError),
    #[error("{path}: {msg}")]
    File { path: String, msg: String },
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, SceneError>;

pub(crate) fn check_len(what: &'static str, got: usize, want: usize) -> Result<()> {
    Ok(ShapeError::check_len(what, got, want)?)
}
