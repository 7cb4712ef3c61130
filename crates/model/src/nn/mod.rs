//! The network's building blocks, composed from candle primitives that have a backward pass:
//! linear layers with their LoRA adapter (`ops`), LayerNorm, softmax, attention and MLPs
//! (`ops`), transformer blocks with RoPE and the key/value cache (`block`), and the bilinear
//! and bicubic resizing of PyTorch's `F.interpolate` (`interp`), and an inference-only
//! implicit-GEMM convolution with candle's as its reference (`conv`).

pub mod block;
pub mod conv;
pub mod interp;
pub mod ops;
