//! The disentangler's confidence-aware logit fusion (paper, Promptable Dynamic Disentangler).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use nemosplat_model::disentangler::{fuse_logits, FusionConfig};

#[test]
fn no_prompt_is_p_dyn_and_the_semantic_score_moves_it_both_ways() {
    let cfg = FusionConfig::default();
    let p = [0.0, 1e-9, 0.1, 0.5, 0.9, 1.0 - 1e-9, 1.0];
    assert_eq!(
        fuse_logits(&p, None, &cfg),
        p.to_vec(),
        "no prompt: P_dyn exactly"
    );
    let above = fuse_logits(&p, Some(&[0.9; 7]), &cfg);
    let below = fuse_logits(&p, Some(&[0.1; 7]), &cfg);
    let at = fuse_logits(&p[2..5], Some(&[cfg.tau_s; 3]), &cfg);
    for i in 2..5 {
        assert!(
            above[i] > p[i],
            "score above tau_s raises {} -> {}",
            p[i],
            above[i]
        );
        assert!(
            below[i] < p[i],
            "score below tau_s lowers {} -> {}",
            p[i],
            below[i]
        );
        assert!(
            (at[i - 2] - p[i]).abs() < 1e-6,
            "score at tau_s keeps {}",
            p[i]
        );
    }
    for v in above.iter().chain(&below) {
        assert!(
            v.is_finite() && (0.0..=1.0).contains(v),
            "saturated inputs stay finite: {v}"
        );
    }
    // The size of the move: gamma (s - tau_s) in log-odds.
    let q = fuse_logits(&[0.5], Some(&[1.0]), &cfg)[0];
    assert!(
        (q - 1.0 / (1.0 + (-cfg.gamma * 0.5f32).exp())).abs() < 1e-6,
        "log-odds shift"
    );
}
