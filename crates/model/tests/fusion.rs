//! The disentangler's confidence-aware logit fusion (paper, Promptable Dynamic Disentangler).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use nemosplat_model::heads::disentangler::{fuse_logits, FusionConfig};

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

#[test]
fn boundary_weight_is_largest_at_the_border_and_one_inside() {
    use nemosplat_model::heads::disentangler::boundary_weight;
    let (h, w) = (40, 60);
    let b = boundary_weight(h, w, 2.0, 0.05);
    assert_eq!(b.len(), h * w, "size");
    let at = |y: usize, x: usize| b[y * w + x];
    assert!(at(0, 0) > 2.5 && at(0, 0) < 3.0, "corner {}", at(0, 0));
    assert!((at(20, 30) - 1.0).abs() < 1e-3, "centre {}", at(20, 30));
    assert_eq!(at(0, 30), at(h - 1, 30), "top and bottom symmetric");
    assert_eq!(at(20, 0), at(20, w - 1), "left and right symmetric");
    assert!(
        at(0, 30) > at(1, 30) && at(1, 30) > at(5, 30),
        "decays inwards"
    );
}

#[test]
fn the_mask_sigmoid_is_exact_and_its_gradient_finite_at_any_logit() {
    use candle_core::{Device, Var};
    let xs = [-300.0f32, -90.0, -20.0, -1.0, 0.0, 0.5, 20.0, 90.0, 300.0];
    let v = Var::new(&xs[..], &Device::Cpu).unwrap();
    let p = nemosplat_model::nn::ops::sigmoid(v.as_tensor()).unwrap();
    let grads = p.sum_all().unwrap().backward().unwrap();
    let g: Vec<f32> = grads.get(v.as_tensor()).unwrap().to_vec1().unwrap();
    let pv: Vec<f32> = p.to_vec1().unwrap();
    for ((&x, &pi), &gi) in xs.iter().zip(&pv).zip(&g) {
        let want = 1.0 / (1.0 + (-(x as f64)).exp());
        assert!(
            (pi as f64 - want).abs() < 1e-6,
            "sigmoid({x}) = {pi}, expected {want}"
        );
        assert!(
            gi.is_finite() && (gi as f64 - want * (1.0 - want)).abs() < 1e-6,
            "d sigmoid / dx at {x} = {gi}, expected {}",
            want * (1.0 - want)
        );
    }
}
