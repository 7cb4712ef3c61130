//! Choosing the dynamic-mask threshold `tau` (paper, Promptable Dynamic Disentangler:
//! `M_i = P_final >= tau`) on validation sequences: the mask IoU pooled over each sequence's
//! frames at every threshold of a grid, as the benchmark scores it.

/// The threshold grid: 0.05, 0.10, ..., 0.95.
pub fn grid() -> Vec<f32> {
    (1..=19).map(|k| (f64::from(k) * 0.05) as f32).collect()
}

/// Pooled (intersection, union) at each threshold of `taus` for one frame: `prob` in [0, 1]
/// against the binary ground truth `truth`, added to `acc`.
pub fn accumulate(prob: &[f32], truth: &[bool], taus: &[f32], acc: &mut [(u64, u64)]) {
    for (k, &tau) in taus.iter().enumerate() {
        let (mut i, mut u) = (0u64, 0u64);
        for (&p, &t) in prob.iter().zip(truth) {
            // 8-bit probabilities: compare on the stored grid (round(255 p) >= 255 tau).
            let m = p >= tau - 0.5 / 255.0;
            i += (m && t) as u64;
            u += (m || t) as u64;
        }
        acc[k].0 += i;
        acc[k].1 += u;
    }
}

/// IoU of pooled counts (1 when both masks are empty everywhere).
pub fn iou((i, u): (u64, u64)) -> f64 {
    if u == 0 {
        1.0
    } else {
        i as f64 / u as f64
    }
}

/// The index of the best mean IoU, ties to the threshold closest to 0.5.
pub fn best(taus: &[f32], mean: &[f64]) -> usize {
    let mut b = 0;
    for k in 1..taus.len() {
        let better = mean[k] > mean[b] + 1e-12
            || ((mean[k] - mean[b]).abs() <= 1e-12
                && (taus[k] - 0.5).abs() < (taus[b] - 0.5).abs());
        if better {
            b = k;
        }
    }
    b
}
