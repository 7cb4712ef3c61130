//! `nemosplat-medium`: the underwater image formation model of NemoSplat (paper, Problem
//! Formulation, Eq. underwater_formation, after Sea-thru), its inverse (restoration) and the water
//! losses of the Media-Aware Gaussian Predictor section (L_Binf, L_J, L_Jerlov, L_TV).
//!
//! ```text
//! I_obs = J * exp(-beta_D * D) + B_inf * (1 - exp(-beta_B * D))
//! J     = (I - B_inf * (1 - exp(-beta_B * D))) / max(exp(-beta_D * D), t_min)
//! ```
//!
//! Layout: images and coefficients are `[H, W, 3]` (channel innermost, RGB), depth `[H, W]`,
//! `B_inf` one RGB triple per frame. Everything exists twice: on candle tensors (any float dtype,
//! differentiable with candle's own ops, for training) and as a plain-Rust twin over `f32` slices
//! (for the synthetic generator and for restoration at inference); tests keep the two equal.
//!
//! **Units.** The depth the network predicts has no metric scale, so only the products
//! `beta_D * D` and `beta_B * D` are identifiable: `beta` is expressed per unit of whatever depth
//! map accompanies it (per metre for metric ground truth, per network depth unit otherwise).
//! Scaling depth by `1/s` and both betas by `s` leaves every image and every loss unchanged; a
//! test checks exactly that.
//!
//! What it does not do: estimate the medium (that is the media head in `model`), or render
//! Gaussians (`splat`).

pub mod formation;
pub mod losses;

pub use formation::{
    form, form_tensor, restore, restore_tensor, transmission_ok, Medium, DEFAULT_T_MIN,
};
pub use losses::{far_water_mask, l_binf, l_j, l_jerlov, l_tv, MediumLossWeights};

/// Errors of the medium model: shapes that do not fit together, or candle errors.
#[derive(Debug, thiserror::Error)]
pub enum MediumError {
    #[error(transparent)]
    Shape(#[from] nemosplat_splat::ShapeError),
    #[error("invalid parameter: {0}")]
    Invalid(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, MediumError>;
