//! Errors of the `model` crate; checkpoint errors name the key (and the file).

/// Errors of the network, its configuration and its checkpoints.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A candle error (shape mismatch inside an op, missing tensor...).
    #[error("{0}")]
    Candle(#[from] candle_core::Error),
    /// A checkpoint does not match the configuration.
    #[error("checkpoint {path}: {msg}")]
    Checkpoint { path: String, msg: String },
    /// An input tensor has the wrong rank or size.
    #[error(transparent)]
    Shape(#[from] nemosplat_splat::ShapeError),
    /// Anything else that is invalid (configuration, arguments).
    #[error("{0}")]
    Invalid(String),
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, ModelError>;
