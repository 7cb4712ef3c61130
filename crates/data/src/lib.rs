//! `nemosplat-data`: frame and video input, the NemoSplat dataset format and the synthetic
//! underwater sequence generator.
//!
//! - [`format`]: the sequence folder of docs/DATASET.md ([`Sequence`] reads it,
//!   [`SequenceWriter`] writes it all-or-nothing);
//! - [`input`]: what `reconstruct` reads: a sequence, a folder of images (with COLMAP poses when
//!   present) or a video decoded by the system ffmpeg;
//! - [`poses`]: TUM and COLMAP text poses; [`io`]: PNG / 16-bit PNG / safetensors files;
//! - [`synth`]: `nemosplat synth`, deterministic sequences with exact ground truth (paper,
//!   Experiments: the synthetic BoulderShore, Coral and Deepsea sequences).
//!
//! What it does not do: training-time batching and augmentation (`train`), metrics (`eval`).

pub mod error;
pub mod format;
pub mod input;
pub mod io;
pub mod poses;
pub mod synth;

pub use error::{DataError, Result};
pub use format::{Layer, MaskKind, Overwrite, Sequence, SequenceMeta, SequenceWriter};
pub use input::{FrameSelect, Input};
pub use synth::{synthesise, Preset, SynthConfig, SynthReport};
