//! Errors of the `data` crate: every variant names the file or folder and what was wrong with it.

use std::path::PathBuf;

/// Errors of the dataset reader and writer, the frame sources and the generator.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// An I/O error on a named file.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A file exists but its content is wrong (corrupt, wrong shape, unparsable line...).
    #[error("{path}: {msg}")]
    Format { path: PathBuf, msg: String },
    /// Invalid arguments or inconsistent inputs that are not tied to one file.
    #[error("{0}")]
    Invalid(String),
    /// The system ffmpeg failed or is missing.
    #[error("ffmpeg on {path}: {msg}")]
    Ffmpeg { path: PathBuf, msg: String },
    /// An error of the rasterizer while synthesising.
    #[error("rasterizer: {0}")]
    Splat(#[from] nemosplat_splat::SplatError),
    /// An error of the medium model.
    #[error("medium: {0}")]
    Medium(#[from] nemosplat_medium::MediumError),
}

impl DataError {
    pub(crate) fn format(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        DataError::Format {
            path: path.into(),
            msg: msg.into(),
        }
    }
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.into(),
            source,
        }
    }
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, DataError>;
