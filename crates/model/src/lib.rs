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
//! Folders follow the network: the building blocks ([`nn`]: Linear with its LoRA adapter,
//! LayerNorm, attention, transformer blocks, resizing), the geometry estimator
//! ([`streamvggt`]), the heads on its tokens ([`heads`]: AnySplat-exact Gaussian head, the
//! Promptable Dynamic Disentangler with the logit fusion, the media head) and the text encoders
//! ([`text`]: MiniLM and CLIP). Beside them: the whole network ([`net`]), checkpoints by key path
//! ([`checkpoint`]), attaching LoRA adapters ([`lora`]) and finding a model ([`resolve`]).
//!
//! What it does not do: the point and track heads of StreamVGGT (not needed; their keys are
//! skipped), training (`nemosplat-train`), turning predictions into a scene (`nemosplat-scene`).

pub mod checkpoint;
pub mod error;
pub mod heads;
pub mod lora;
pub mod net;
pub mod nn;
pub mod resolve;
pub mod streamvggt;
pub mod text;

pub use checkpoint::{Checkpoint, Composite, RandomInit, Recording, ShapeRecorder, Source, Vb};
pub use error::{ModelError, Result};
pub use streamvggt::aggregator::CachePolicy;
pub use streamvggt::camera_head::CameraStream;
pub use streamvggt::config::GeometryConfig;
pub use streamvggt::geometry::{GeometryNet, GeometryOutput, GeometryStream};
