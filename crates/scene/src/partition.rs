//! The static / dynamic partition (paper, Problem Formulation): a pixel's Gaussian is dynamic
//! when its dynamic probability is at least `tau`, static otherwise; pixels of open water carry
//! no surface and get no Gaussian (the medium's veiling light renders them).

use crate::{check_len, Result};
use serde::{Deserialize, Serialize};

/// The default gating threshold `tau` (the paper leaves it unstated; 0.5 is the Bayes threshold
/// of a calibrated probability).
pub const DEFAULT_TAU: f32 = 0.5;

/// What a pixel's Gaussian becomes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PixelRole {
    Static,
    Dynamic,
    /// Open water: no Gaussian.
    Water,
}

/// `tau` must lie in `(0, 1]`: 0 would make every pixel dynamic, above 1 none.
pub fn check_tau(tau: f32) -> Result<()> {
    if tau > 0.0 && tau <= 1.0 {
        Ok(())
    } else {
        Err(crate::SceneError::Invalid(format!(
            "the dynamic-mask threshold tau = {tau} is outside (0, 1]"
        )))
    }
}

/// Roles of the pixels of one frame: `dynamic_prob: [H*W]`, `water: [H*W]` (true on open water).
pub fn roles(dynamic_prob: &[f32], water: &[bool], tau: f32) -> Result<Vec<PixelRole>> {
    check_len("water mask", water.len(), dynamic_prob.len())?;
    check_tau(tau)?;
    Ok(dynamic_prob
        .iter()
        .zip(water)
        .map(|(&p, &w)| {
            if w {
                PixelRole::Water
            } else if p >= tau {
                PixelRole::Dynamic
            } else {
                PixelRole::Static
            }
        })
        .collect())
}

/// Indices of the pixels with `role`.
pub fn select(roles: &[PixelRole], role: PixelRole) -> Vec<usize> {
    roles
        .iter()
        .enumerate()
        .filter(|(_, &r)| r == role)
        .map(|(i, _)| i)
        .collect()
}
