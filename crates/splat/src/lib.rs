//! `nemosplat-splat`: Gaussian primitives, the pinhole camera, spherical harmonics, and a CPU tile
//! rasterizer exact to gsplat 1.5.3 (forward and backward, framework-free over slices, parallel
//! with rayon), with its candle autograd adapter and the INRIA PLY / antimatter15 `.splat` formats.
//!
//! NemoSplat renders its pristine radiance J_GS,i by rasterizing the union of the static and the
//! frame's dynamic Gaussians (paper, Problem Formulation; the paper uses gsplat). The conventions
//! followed here are those of `shared/fixtures/raster/README.md`.
//!
//! What it does not do: the water (see the `medium` crate), scene partition and fusion (`scene`),
//! GPU execution, densification or any optimiser of its own.

pub mod atomic_write;
pub mod autograd;
pub mod bench;
pub mod camera;
pub mod error;
pub mod gaussians;
pub mod ply;
pub mod project;
pub mod quat;
pub mod raster;
pub mod reference;
pub mod render;
pub mod scalar;
pub mod sh;
pub mod simd;
pub mod splat_format;

pub use camera::{Camera, Intrinsics};
pub use error::{Result, ShapeError, SplatError};
pub use gaussians::{num_sh_coeffs, Gaussians};
pub use project::{CullReason, Projected, RasterizeMode, ScreenGrad};
pub use raster::CompositeWeights;
pub use render::{render, render_backward, Cotangents, Gradients, Render, RenderSettings};
pub use scalar::{Mat3, Mat4, Real};
