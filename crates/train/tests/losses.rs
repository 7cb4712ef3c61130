//! Every loss against a value worked out by hand (in the comments), edge cases (empty masks,
//! saturated probabilities, bad shapes), and every gradient against f64 central differences.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use candle_core::{DType, Device, Tensor, Var};
use nemosplat_train::losses::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn t(v: &[f64], shape: &[usize]) -> Tensor {
    Tensor::from_slice(v, shape, &Device::Cpu).expect("tensor")
}

fn val(x: &Tensor) -> f64 {
    x.to_dtype(DType::F64)
        .expect("f64")
        .to_scalar::<f64>()
        .expect("scalar")
}

fn close(got: f64, want: f64, what: &str) {
    assert!(
        (got - want).abs() <= 1e-9 * want.abs().max(1.0),
        "{what}: got {got}, hand-computed {want}"
    );
}

#[test]
fn pose_huber_by_hand() {
    // Residuals 0, 0.5, -3, 1, 2 (then zeros), delta 1: Huber 0, 0.125, 2.5, 0.5, 1.5 -> 4.625 / 9.
    let p = t(&[0.0, 0.5, -3.0, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0], &[1, 9]);
    let z = p.zeros_like().expect("zeros");
    close(val(&l_pt(&p, &z, 1.0).expect("l_pt")), 4.625 / 9.0, "L_pt");
    // delta 2: 0, 0.125, 2 (3 - 2/2) = 4, 0.5, 2 -> 6.625 / 9.
    close(
        val(&l_pt(&p, &z, 2.0).expect("l_pt")),
        (0.125 + 4.0 + 0.5 + 2.0) / 9.0,
        "L_pt delta 2",
    );
    assert!(
        l_pt(&t(&[0.0; 8], &[1, 8]), &t(&[0.0; 8], &[1, 8]), 1.0).is_err(),
        "an 8-number pose encoding must be refused"
    );
    assert!(l_pt(&p, &z, 0.0).is_err(), "delta 0 must be refused");
}

#[test]
fn depth_terms_by_hand() {
    // L_dt: residuals 0, 1, 2, 3 -> Huber 0, .5, 1.5, 2.5; conf 1, 2, .5, 1 -> 0, 1, .75, 2.5.
    let d = t(&[1.0, 2.0, 3.0, 4.0], &[1, 2, 2]);
    let teacher = t(&[1.0; 4], &[1, 2, 2]);
    let conf = t(&[1.0, 2.0, 0.5, 1.0], &[1, 2, 2]);
    close(
        val(&l_dt(&d, &teacher, &conf, None, 1.0).expect("l_dt")),
        4.25 / 4.0,
        "L_dt",
    );
    let valid = t(&[1.0, 1.0, 0.0, 1.0], &[1, 2, 2]);
    close(
        val(&l_dt(&d, &teacher, &conf, Some(&valid), 1.0).expect("l_dt")),
        3.5 / 3.0,
        "L_dt masked",
    );
    // L_ssi: frame 0 log-ratios 1, 0, 0, 1 -> mean .5, mean square .5, variance .25; frame 1 is
    // the pseudo-label times 3 -> constant log-ratio, variance 0. Mean over frames .125.
    let e = std::f64::consts::E;
    let depth = t(&[e, 1.0, 1.0, e, 3.0, 6.0, 9.0, 12.0], &[2, 2, 2]);
    let pseudo = t(&[1.0, 1.0, 1.0, 1.0, 1.0, 2.0, 3.0, 4.0], &[2, 2, 2]);
    close(
        val(&l_ssi(&depth, &pseudo, None).expect("l_ssi")),
        0.125,
        "L_ssi",
    );
    // Masking out pixel 3 of frame 0: log-ratios 1, 0, 0 -> 1/3 - 1/9 = 2/9; mean (2/9 + 0) / 2.
    let valid = t(&[1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0], &[2, 2, 2]);
    close(
        val(&l_ssi(&depth, &pseudo, Some(&valid)).expect("l_ssi")),
        1.0 / 9.0,
        "L_ssi masked",
    );
    // Scale invariance: any positive scale of the prediction gives the same loss.
    let scaled = (depth.clone() * 7.5).expect("scale");
    close(
        val(&l_ssi(&scaled, &pseudo, None).expect("l_ssi")),
        0.125,
        "L_ssi scaled",
    );
    // L_dc: |1 - 1.5| and |2 - 1| -> .75; only the second pixel -> 1.
    let a = t(&[1.0, 2.0], &[1, 2]);
    let b = t(&[1.5, 1.0], &[1, 2]);
    close(val(&l_dc(&a, &b, None).expect("l_dc")), 0.75, "L_dc");
    close(
        val(&l_dc(&a, &b, Some(&t(&[0.0, 1.0], &[1, 2]))).expect("l_dc")),
        1.0,
        "L_dc masked",
    );
    close(
        val(&l_dc(&a, &b, Some(&t(&[0.0, 0.0], &[1, 2]))).expect("l_dc")),
        0.0,
        "L_dc with an empty mask",
    );
}

#[test]
fn mask_terms_by_hand() {
    // One frame of two pixels: p = .8 (target 1), .3 (target 0).
    // BCE -ln .8 = 0.2231435513, -ln .7 = 0.3566749439; mean 0.2899092476.
    // Dice: (2 * .8 + 1) / (1.1 + 1 + 1) = 2.6 / 3.1 -> 1 - 0.8387096774 = 0.1612903226.
    let p = t(&[0.8, 0.3], &[1, 1, 2]);
    let y = t(&[1.0, 0.0], &[1, 1, 2]);
    let (b1, b2) = (-(0.8f64.ln()), -(0.7f64.ln()));
    let dice_v = 1.0 - 2.6 / 3.1;
    close(
        val(&l_dyn(&p, &y, 1.0).expect("l_dyn")),
        (b1 + b2) / 2.0 + 0.5 * dice_v,
        "L_dyn",
    );
    // Class-balanced: four pixels, one positive (p .8) and three negatives (p .3, .1, .2).
    // n_neg / n_pos = 3: BCE = (3 b1 + b2 + b3 + b4) / (3 + 3); with the cap 2: (2 b1 + ...) / 5.
    // Dice: (2 * .8 + 1) / (1.4 + 1 + 1) = 2.6 / 3.4.
    let p4 = t(&[0.8, 0.3, 0.1, 0.2], &[1, 2, 2]);
    let y4 = t(&[1.0, 0.0, 0.0, 0.0], &[1, 2, 2]);
    let negs = -(0.7f64.ln()) - 0.9f64.ln() - 0.8f64.ln();
    let dice4 = 1.0 - 2.6 / 3.4;
    close(
        val(&l_dyn(&p4, &y4, 10.0).expect("l_dyn balanced")),
        (3.0 * b1 + negs) / 6.0 + 0.5 * dice4,
        "L_dyn balanced (weight n_neg / n_pos = 3)",
    );
    close(
        val(&l_dyn(&p4, &y4, 2.0).expect("l_dyn capped")),
        (2.0 * b1 + negs) / 5.0 + 0.5 * dice4,
        "L_dyn balanced, weight capped at 2",
    );
    // W_bound (2, 1): (2 b1 + b2) / 2 + Dice / 2.
    let w = t(&[2.0, 1.0], &[1, 2]);
    close(
        val(&l_wat(&p, &y, &w).expect("l_wat")),
        (2.0 * b1 + b2) / 2.0 + 0.5 * dice_v,
        "L_wat",
    );
    // Perfect and saturated predictions: finite, and the perfect one is (almost) zero.
    let perfect = l_dyn(&y, &y, 1.0).expect("l_dyn");
    assert!(
        val(&perfect) < 1e-5,
        "a perfect mask must cost ~0, got {}",
        val(&perfect)
    );
    let wrong = l_dyn(&t(&[0.0, 1.0], &[1, 1, 2]), &y, 1.0).expect("l_dyn");
    assert!(
        val(&wrong).is_finite() && val(&wrong) > 10.0,
        "a saturated wrong mask must cost a large finite amount, got {}",
        val(&wrong)
    );
    // Empty target, empty prediction: Dice is perfect thanks to the smoothing.
    let z = t(&[0.0, 0.0], &[1, 1, 2]);
    close(
        val(&dice(&z, &z).expect("dice")),
        0.0,
        "Dice of two empty masks",
    );
    assert!(
        l_wat(&p, &y, &t(&[1.0, 1.0, 1.0], &[1, 3])).is_err(),
        "a boundary weight of another size must be refused"
    );
}

#[test]
fn semantic_term_by_hand() {
    // Pixel 0 embeds (1, 0) with class 0 = (1, 0): cos 1. Pixel 1 embeds (.6, .8) with class 1 =
    // (0, 1): cos .8. Loss (0 + .2) / 2 = .1.
    let emb = t(&[1.0, 0.6, 0.0, 0.8], &[1, 2, 1, 2]); // [S, E, H, W]
    let text = t(&[1.0, 0.0, 0.0, 1.0], &[2, 2]);
    let classes = Tensor::from_slice(&[0u32, 1], (1, 1, 2), &Device::Cpu).expect("classes");
    close(
        val(&l_sem(&emb, &text, &classes, None).expect("l_sem")),
        0.1,
        "L_sem",
    );
    close(
        val(&l_sem(&emb, &text, &classes, Some(&t(&[0.0, 1.0], &[1, 1, 2]))).expect("l_sem")),
        0.2,
        "L_sem masked",
    );
    let bad = Tensor::from_slice(&[0u32, 2], (1, 1, 2), &Device::Cpu).expect("classes");
    let err = l_sem(&emb, &text, &bad, None).expect_err("class 2 of 2 must be refused");
    assert!(
        err.to_string().contains("class 2"),
        "the error must name the class: {err}"
    );
}

#[test]
fn photometric_term_by_hand_and_with_lpips() {
    // Squared errors .01, .04, .09 and three zeros: mean .14 / 6.
    let raw = Tensor::zeros((1, 1, 2, 3), DType::F32, &Device::Cpu).expect("zeros");
    let obs = Tensor::from_slice(
        &[0.1f32, 0.2, 0.3, 0.0, 0.0, 0.0],
        (1, 1, 2, 3),
        &Device::Cpu,
    )
    .expect("obs");
    let l2 = val(&l_phys_render(&raw, &obs, None, 0.0).expect("l_phys"));
    assert!(
        (l2 - 0.14 / 6.0).abs() < 1e-7,
        "L_phys-render L2 {l2} vs hand-computed {}",
        0.14 / 6.0
    );
    // With LPIPS: the L2 plus lambda times the metric's own LPIPS of each frame (mean).
    let dir = nemosplat_eval::lpips::default_weights_dir();
    let net = nemosplat_eval::lpips::Lpips::load(nemosplat_eval::lpips::LpipsNet::Alex, &dir)
        .expect("LPIPS weights (scripts/fetch_lpips.sh)");
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (h, w) = (40, 48);
    let a: Vec<f32> = (0..2 * h * w * 3).map(|_| rng.gen::<f32>()).collect();
    let b: Vec<f32> = a
        .iter()
        .map(|&x| (x + rng.gen_range(-0.2f32..0.2)).clamp(0.0, 1.0))
        .collect();
    let ta = Tensor::from_slice(&a, (2, h, w, 3), &Device::Cpu).expect("a");
    let tb = Tensor::from_slice(&b, (2, h, w, 3), &Device::Cpu).expect("b");
    let got = val(&l_phys_render(&ta, &tb, Some(&net), 0.25).expect("l_phys"));
    let n = h * w * 3;
    let mut want_l2 = 0f64;
    for (x, y) in a.iter().zip(&b) {
        want_l2 += f64::from(x - y).powi(2);
    }
    want_l2 /= (2 * n) as f64;
    let p0 = net.distance(&a[..n], &b[..n], w, h).expect("lpips 0");
    let p1 = net.distance(&a[n..], &b[n..], w, h).expect("lpips 1");
    let want = want_l2 + 0.25 * (p0 + p1) / 2.0;
    assert!(
        (got - want).abs() <= 1e-5 * want,
        "L_phys-render with LPIPS {got} vs L2 + lambda * mean LPIPS {want}"
    );
}

/// Central differences in f64 of `f` at every entry of `x0` (a few entries when large) against
/// candle's backward.
fn check_grad(name: &str, x0: &Tensor, f: &dyn Fn(&Tensor) -> Tensor) {
    let var = Var::from_tensor(x0).expect("var");
    let loss = f(var.as_tensor());
    let grads = loss.backward().expect("backward");
    let g = grads
        .get(var.as_tensor())
        .unwrap_or_else(|| panic!("{name}: no gradient reached the input"));
    let g: Vec<f64> = g.flatten_all().expect("flat").to_vec1().expect("vec");
    let base: Vec<f64> = x0.flatten_all().expect("flat").to_vec1().expect("vec");
    let step = (base.len() / 12).max(1);
    let mut nonzero = false;
    for i in (0..base.len()).step_by(step) {
        let h = 1e-6 * base[i].abs().max(1.0);
        let mut up = base.clone();
        up[i] += h;
        let mut dn = base.clone();
        dn[i] -= h;
        let fu = val(&f(&t(&up, x0.dims())));
        let fd = val(&f(&t(&dn, x0.dims())));
        let num = (fu - fd) / (2.0 * h);
        nonzero |= g[i] != 0.0;
        assert!(
            (num - g[i]).abs() <= 1e-6 + 1e-5 * num.abs(),
            "{name}[{i}]: backward {} vs central difference {num}",
            g[i]
        );
    }
    assert!(nonzero, "{name}: every probed gradient is zero");
}

fn rand_tensor(rng: &mut ChaCha8Rng, shape: &[usize], lo: f64, hi: f64) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n).map(|_| rng.gen_range(lo..hi)).collect();
    t(&v, shape)
}

#[test]
fn every_loss_gradient_matches_finite_differences_in_f64() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let teacher_pose = rand_tensor(&mut rng, &[3, 9], -2.0, 2.0);
    let pose = rand_tensor(&mut rng, &[3, 9], -2.0, 2.0);
    check_grad("L_pt", &pose, &|x| {
        l_pt(x, &teacher_pose, 0.7).expect("l_pt")
    });

    let teacher = rand_tensor(&mut rng, &[2, 5, 6], 0.5, 4.0);
    let conf = rand_tensor(&mut rng, &[2, 5, 6], 0.1, 3.0);
    let depth = rand_tensor(&mut rng, &[2, 5, 6], 0.5, 4.0);
    check_grad("L_dt", &depth, &|x| {
        l_dt(x, &teacher, &conf, None, 1.0).expect("l_dt")
    });
    let valid = rand_tensor(&mut rng, &[2, 5, 6], 0.0, 1.0)
        .ge(0.3)
        .expect("ge")
        .to_dtype(DType::F64)
        .expect("f64");
    check_grad("L_ssi", &depth, &|x| {
        l_ssi(x, &teacher, Some(&valid)).expect("l_ssi")
    });
    check_grad("L_dc", &depth, &|x| {
        l_dc(x, &teacher, Some(&valid)).expect("l_dc")
    });

    let target = rand_tensor(&mut rng, &[2, 5, 6], 0.0, 1.0)
        .ge(0.5)
        .expect("ge")
        .to_dtype(DType::F64)
        .expect("f64");
    let prob = rand_tensor(&mut rng, &[2, 5, 6], 0.05, 0.95);
    check_grad("L_dyn", &prob, &|x| l_dyn(x, &target, 4.0).expect("l_dyn"));
    let wb = rand_tensor(&mut rng, &[5, 6], 1.0, 3.0);
    check_grad("L_wat", &prob, &|x| l_wat(x, &target, &wb).expect("l_wat"));

    // L_sem through the L2 normalisation the disentangler applies.
    let text = rand_tensor(&mut rng, &[3, 4], -1.0, 1.0);
    let text = text
        .broadcast_div(
            &text
                .sqr()
                .expect("sq")
                .sum_keepdim(1)
                .expect("sum")
                .sqrt()
                .expect("sqrt"),
        )
        .expect("normalise");
    let classes: Vec<u32> = (0..2 * 5 * 6).map(|_| rng.gen_range(0..3)).collect();
    let classes = Tensor::from_slice(&classes, (2, 5, 6), &Device::Cpu).expect("classes");
    let raw = rand_tensor(&mut rng, &[2, 4, 5, 6], -1.0, 1.0);
    check_grad("L_sem", &raw, &|x| {
        let n = x
            .sqr()
            .expect("sq")
            .sum_keepdim(1)
            .expect("sum")
            .sqrt()
            .expect("sqrt");
        let e = x.broadcast_div(&n).expect("normalise");
        l_sem(&e, &text, &classes, None).expect("l_sem")
    });

    // L_phys-render with LPIPS in f64 (the network converted), through both terms.
    let dir = nemosplat_eval::lpips::default_weights_dir();
    let net = nemosplat_eval::lpips::Lpips::load(nemosplat_eval::lpips::LpipsNet::Alex, &dir)
        .expect("LPIPS weights (scripts/fetch_lpips.sh)")
        .to_dtype(DType::F64)
        .expect("f64 LPIPS");
    let raw_img = rand_tensor(&mut rng, &[1, 32, 32, 3], 0.0, 1.0);
    let obs = rand_tensor(&mut rng, &[1, 32, 32, 3], 0.0, 1.0);
    check_grad("L_phys-render", &obs, &|x| {
        l_phys_render(&raw_img, x, Some(&net), 0.5).expect("l_phys")
    });
}
