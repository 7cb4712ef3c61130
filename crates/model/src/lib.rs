//! `nemosplat-model`: the NemoSplat network in candle: the Geometry Estimator (paper,
//! Geometry Estimator), a StreamVGGT-compatible streaming transformer — DINOv2 tokenizer with
//! registers, alternating frame / causal global attention with qk-norm and 2D RoPE, the
//! iterative camera head and the DPT depth head — exact to the reference on the
//! `shared/fixtures/streamvggt` cases, loading StreamVGGT checkpoints by their key names, in batch
//! or streaming mode with a bounded key/value cache.
//!
//! Every op on the forward path has a backward in candle (composed LayerNorm, softmax and RoPE;
//! resizes as interpolation matrices), so the network can be trained.
//!
//! Beside it: the Gaussian head (AnySplat-exact, [`gaussian_head`]), the Promptable Dynamic
//! Disentangler with the logit fusion ([`disentangler`]), the media head ([`media_head`]), the
//! text encoders (MiniLM and CLIP, [`text`]), the whole network ([`nemosplat`]), checkpoints by
//! key path ([`checkpoint`]) and LoRA ([`lora`]).
//!
//! What it does not do: the point and track heads of StreamVGGT (not needed; their keys are
//! skipped), training (`nemosplat-train`), turning predictions into a scene (`nemosplat-scene`).

pub mod aggregator;
pub mod block;
pub mod camera_head;
pub mod checkpoint;
pub mod config;
pub mod disentangler;
pub mod dpt;
pub mod error;
pub mod gaussian_head;
pub mod geometry;
pub mod interp;
pub mod lora;
pub mod media_head;
pub mod nemosplat;
pub mod ops;
pub mod pose;
pub mod preprocess;
pub mod resolve;
pub mod text;
pub mod tokenizer;

pub use aggregator::CachePolicy;
pub use camera_head::CameraStream;
pub use checkpoint::{Checkpoint, Composite, RandomInit, ShapeRecorder, Source, Vb};
pub use config::GeometryConfig;
pub use error::{ModelError, Result};
pub use geometry::{GeometryNet, GeometryOutput, GeometryStream};
