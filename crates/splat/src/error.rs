//! Errors of the `splat` crate. Every variant names what was wrong; file errors name the file.

use std::path::PathBuf;

/// An array whose length or shape does not fit: the one shape error of the workspace, which
/// every crate's error enum wraps (`#[error(transparent)] Shape(#[from] ShapeError)`).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("shape mismatch in `{what}`: expected {expected}, got {got}")]
pub struct ShapeError {
    /// The array or input at fault.
    pub what: String,
    /// What it should be (`"[N, 3]"`, `"12 values"`).
    pub expected: String,
    /// What it is.
    pub got: String,
}

impl ShapeError {
    pub fn new(what: impl Into<String>, expected: impl ToString, got: impl ToString) -> Self {
        ShapeError {
            what: what.into(),
            expected: expected.to_string(),
            got: got.to_string(),
        }
    }

    /// `Ok` when `got == want` values, else the error naming both counts.
    pub fn check_len(what: &str, got: usize, want: usize) -> std::result::Result<(), ShapeError> {
        if got == want {
            Ok(())
        } else {
            Err(ShapeError::new(
                what,
                format!("{want} values"),
                format!("{got} values"),
            ))
        }
    }
}

/// Errors returned by the rasterizer, the camera and the file readers and writers.
#[derive(Debug, thiserror::Error)]
pub enum SplatError {
    /// An input array has the wrong length or an inconsistent shape.
    #[error(transparent)]
    Shape(#[from] ShapeError),
    /// An input holds a NaN or infinite value.
    #[error("`{what}` contains a non-finite value at index {index}")]
    NonFinite { what: String, index: usize },
    /// A camera parameter is outside its valid range.
    #[error("invalid camera: {0}")]
    Camera(String),
    /// An unsupported spherical-harmonics degree.
    #[error("unsupported SH degree {0} (0 to 4 are supported)")]
    ShDegree(usize),
    /// A scene or camera file could not be read or parsed.
    #[error("{path}: {msg}")]
    File { path: PathBuf, msg: String },
    /// An I/O error on a named file.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A candle error raised inside the autograd adapter.
    #[error("candle: {0}")]
    Candle(String),
}

impl SplatError {
    pub(crate) fn file(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        SplatError::File {
            path: path.into(),
            msg: msg.into(),
        }
    }
    pub(crate) fn shape(what: &str, expected: impl ToString, got: impl ToString) -> Self {
        SplatError::Shape(ShapeError::new(what, expected, got))
    }
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, SplatError>;
