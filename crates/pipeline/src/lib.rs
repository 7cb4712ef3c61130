//! `nemosplat-pipeline`: what `nemosplat reconstruct` does between reading frames and writing
//! files — per-pixel Gaussians, the static / dynamic partition, voxel fusion of the static set
//! and the 4D scene (`nemosplat-scene`), from the network's predictions or, in oracle mode,
//! from a synthetic ground-truth folder's poses, depth, masks and medium ([`oracle`]), so the
//! part after the network is checked exactly and independently of learned weights.
//!
//! What it does not do: run the network itself (`nemosplat-model`) or train.

pub mod assemble;
pub mod holdout;
pub mod load;
pub mod network;
pub mod oracle;
pub mod outputs;
pub mod refine;
pub mod refinement;
pub mod scoring;

/// Errors of the pipeline.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Data(#[from] nemosplat_data::DataError),
    #[error(transparent)]
    Scene(#[from] nemosplat_scene::SceneError),
    #[error(transparent)]
    Splat(#[from] nemosplat_splat::SplatError),
    #[error(transparent)]
    Eval(#[from] nemosplat_eval::EvalError),
    #[error("medium: {0}")]
    Medium(#[from] nemosplat_medium::MediumError),
    #[error("{0}")]
    Invalid(String),
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, PipelineError>;
