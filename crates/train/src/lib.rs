//! Training NemoSplat (paper, Sec. Method and Implementation Details).
//!
//! What is here: [`losses`], every training objective of the paper on candle tensors, built from
//! differentiable composed ops only (candle's fused softmax / layer-norm / sigmoid drop
//! gradients), with their weights in one serde config ([`losses::LossWeights`]).
//!
//! Also: clips from dataset sequences ([`data`]), the staged schedule and its steps
//! ([`trainer`], [`step`]), AdamW with open state ([`optim`]), parameter groups and LoRA
//! ([`params`]); checkpoints with exact resume and the LoRA-merged export.
//!
//! What it does not do: inference (`nemosplat-pipeline`), or the test-time refinement, which
//! optimises one scene rather than the network (`nemosplat_pipeline::refinement`).

pub mod clips;
pub mod losses;
pub mod objective;
pub mod optim;
pub mod params;
pub mod trainer;

/// Errors of the training library.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Shape(#[from] nemosplat_splat::ShapeError),
    #[error("{0}")]
    Invalid(String),
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Medium(#[from] nemosplat_medium::MediumError),
    #[error(transparent)]
    Eval(#[from] nemosplat_eval::EvalError),
    #[error(transparent)]
    Model(#[from] nemosplat_model::ModelError),
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, TrainError>;
