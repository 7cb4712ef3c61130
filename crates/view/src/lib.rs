//! `nemosplat view`: a reconstruction folder served as a web page that plays its 4D scene
//! (the static set plus the dynamic set of the frame at time t) with Spark, a maintained
//! Gaussian splat renderer on three.js, through an approximation of the water (`medium.js`,
//! README "Viewer"), beside the recorded frames and our CPU renders. The page, three.js and
//! Spark are embedded ([`assets`]); [`server`] answers GET on 127.0.0.1 by default.

pub mod assets;
pub mod manifest;
pub mod server;

pub use manifest::{Manifest, Served};
pub use server::Server;

/// What the viewer's library can fail with.
#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    /// The folder or one of its files is not what the viewer needs (the message names it).
    #[error("{0}")]
    Invalid(String),
    /// Listening or reading failed.
    #[error("{0}")]
    Io(String),
}

pub type Result<T> = std::result::Result<T, ViewError>;
