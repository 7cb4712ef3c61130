//! The temporal prior between neighbouring frames' dynamic sets: its gradient against central
//! finite differences in f64, and what it links (nearest partner, the radius cut, nothing to
//! pull when the frames agree).
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken inputs

use nemosplat_pipeline::refinement::temporal::temporal_prior;
use nemosplat_splat::Gaussians;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `n` random Gaussians of SH degree 1 in the unit cube, shifted by `shift`.
fn set(seed: u64, n: usize, shift: f64) -> Gaussians<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut g = Gaussians::empty(1);
    for _ in 0..n {
        g.means
            .extend((0..3).map(|_| rng.gen_range(0.0..1.0) + shift));
        g.quats_wxyz.extend([1.0, 0.0, 0.0, 0.0]);
        g.log_scales
            .extend((0..3).map(|_| rng.gen_range(-4.0..-2.0)));
        g.opacity_logits.push(rng.gen_range(-2.0..2.0));
        g.sh.extend((0..12).map(|_| rng.gen_range(-1.0..1.0)));
    }
    g
}

#[test]
fn temporal_prior_gradient_matches_finite_differences_in_f64() {
    let own = set(1, 40, 0.0);
    let prev = set(2, 50, 0.02);
    let next = set(3, 30, -0.01);
    let (radius, lambda) = (0.3, 0.7);
    let loss = |g: &Gaussians<f64>| temporal_prior(g, &[&prev, &next], radius, lambda).loss;
    let tp = temporal_prior(&own, &[&prev, &next], radius, lambda);
    assert!(tp.links > 40, "too few links to test: {}", tp.links);
    assert!(
        tp.loss > 0.0,
        "the random sets differ, so the prior is positive"
    );
    let eps = 1e-6;
    let mut checked = 0;
    let mut fd = |field: fn(&mut Gaussians<f64>) -> &mut Vec<f64>, k: usize, analytic: f64| {
        let (mut a, mut b) = (own.clone(), own.clone());
        field(&mut a)[k] += eps;
        field(&mut b)[k] -= eps;
        let num = (loss(&a) - loss(&b)) / (2.0 * eps);
        let tol = 1e-7 + 1e-5 * num.abs().max(analytic.abs());
        assert!(
            (num - analytic).abs() <= tol,
            "entry {k}: finite difference {num:e} against the analytic {analytic:e}"
        );
        checked += 1;
    };
    for k in 0..3 * own.len() {
        fd(|g| &mut g.means, k, tp.grad.means[k]);
        fd(|g| &mut g.log_scales, k, tp.grad.log_scales[k]);
        // SH: the DC coefficients (the first 3 of each Gaussian's 12) carry the gradient.
        let (a, c) = (k / 3, k % 3);
        fd(|g| &mut g.sh, 12 * a + c, tp.grad.sh_dc[k]);
        fd(|g| &mut g.sh, 12 * a + 3 + c, 0.0);
    }
    for k in 0..own.len() {
        fd(|g| &mut g.opacity_logits, k, tp.grad.opacity_logits[k]);
    }
    assert_eq!(checked, 13 * own.len(), "every entry checked");
}

#[test]
fn frames_that_agree_cost_nothing_and_the_radius_cuts_links() {
    let own = set(4, 20, 0.0);
    let same = own.clone();
    let tp = temporal_prior(&own, &[&same], 0.2, 1.0);
    assert_eq!(tp.links, 20, "each Gaussian links to its copy");
    assert_eq!(tp.loss, 0.0, "identical neighbours: no cost");
    assert!(
        tp.grad.means.iter().all(|&v| v == 0.0),
        "identical neighbours: no pull"
    );
    // A neighbour 10 units away is beyond any link: nothing is linked, nothing pulled.
    let far = set(4, 20, 10.0);
    let tp = temporal_prior(&own, &[&far], 0.2, 1.0);
    assert_eq!(tp.links, 0, "no partner within the radius");
    assert!(tp.grad.opacity_logits.iter().all(|&v| v == 0.0), "no pull");
    // lambda 0 or no neighbour: off.
    assert_eq!(temporal_prior(&own, &[], 0.2, 1.0).links, 0, "no neighbour");
    assert_eq!(temporal_prior(&own, &[&same], 0.2, 0.0).loss, 0.0, "off");
}

#[test]
fn a_gaussian_links_to_its_nearest_partner_and_is_pulled_towards_it() {
    let mut own = Gaussians::<f64>::empty(0);
    own.means.extend([0.0, 0.0, 0.0]);
    own.quats_wxyz.extend([1.0, 0.0, 0.0, 0.0]);
    own.log_scales.extend([-3.0; 3]);
    own.opacity_logits.push(0.0);
    own.sh.extend([0.0; 3]);
    let mut nb = own.clone();
    // Partners at x = 0.05 (near) and x = -0.08 (farther), the near one 0.5 brighter.
    nb.means = vec![0.05, 0.0, 0.0, -0.08, 0.0, 0.0];
    nb.quats_wxyz.extend([1.0, 0.0, 0.0, 0.0]);
    nb.log_scales.extend([-3.0; 3]);
    nb.opacity_logits.push(0.0);
    nb.sh = vec![0.5, 0.5, 0.5, -0.5, -0.5, -0.5];
    let tp = temporal_prior(&own, &[&nb], 0.1, 1.0);
    assert_eq!(tp.links, 1, "one Gaussian, one link");
    // Descent moves the centre towards +x and the colour up: the near partner's side.
    assert!(
        tp.grad.means[0] < 0.0,
        "pulled towards x = 0.05: {}",
        tp.grad.means[0]
    );
    assert!(
        tp.grad.sh_dc[0] < 0.0,
        "pulled brighter: {}",
        tp.grad.sh_dc[0]
    );
    let want = (0.05f64 / 0.1).powi(2) + 3.0 * (nemosplat_splat::sh::SH_C0 * 0.5).powi(2);
    assert!(
        (tp.loss - want).abs() < 1e-12,
        "loss {} against {want}",
        tp.loss
    );
    // With the near partner beyond the radius, the far one is beyond it too: no link.
    assert_eq!(
        temporal_prior(&own, &[&nb], 0.04, 1.0).links,
        0,
        "radius 0.04"
    );
}
