//! Training NemoSplat (paper, Sec. Method and Implementation Details).
//!
//! What is here: [`losses`], every training objective of the paper on candle tensors, built from
//! differentiable composed ops only (candle's fused softmax / layer-norm / sigmoid drop
//! gradients), with their weights in one serde config ([`losses::LossWeights`]).
//!
//! What is not (yet): the two-stage schedule, the optimiser, checkpoints and the `train`
//! command; no model weights are trained or shipped by this crate so far.

pub mod data;
pub mod losses;
pub mod optim;
pub mod params;
pub mod step;
pub mod trainer;

/// Errors of the training library.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{what}: expected {expected}, got {got}")]
    Shape {
        what: &'static str,
        expected: String,
        got: String,
    },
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
