//! The geometry estimator, exact to StreamVGGT (`shared/fixtures/streamvggt/README.md`): its
//! configuration, the DINOv2 tokenizer, the streaming aggregator (frame and global attention,
//! batch-causal or KV-cached), the camera head and pose encoding, the DPT depth head, the
//! estimator that joins them (`geometry`) and the input preprocessing.

pub mod aggregator;
pub mod camera_head;
pub mod config;
pub mod dpt;
pub mod geometry;
pub mod pose;
pub mod preprocess;
pub mod tokenizer;
