//! NemoSplat's heads on the geometry estimator's shared tokens (paper, Method): AnySplat's
//! Gaussian head, the promptable dynamic disentangler with its logit fusion, and the media head
//! (beta_D, beta_B, B_inf).

pub mod disentangler;
pub mod gaussian_head;
pub mod media_head;
