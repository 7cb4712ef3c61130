//! The medium model: formation/restoration round trip, plain twin = tensor version, the
//! scale invariance of beta * D, hand-computed loss values and every loss gradient against float64
//! finite differences.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use candle_core::{Device, Tensor, Var};
use nemosplat_medium::formation::to_f32_vec;
use nemosplat_medium::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const W: usize = 7;
const H: usize = 5;

fn random_frame(seed: u64) -> (Vec<f32>, Vec<f32>, Medium) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = W * H;
    let j: Vec<f32> = (0..3 * n).map(|_| rng.gen_range(0.0..1.0)).collect();
    let depth: Vec<f32> = (0..n).map(|_| rng.gen_range(0.3..12.0)).collect();
    let mut m = Medium::uniform(W, H, [0.0; 3], [0.0; 3], [0.1, 0.35, 0.45]);
    for p in 0..n {
        let base: [f32; 3] = [0.40, 0.12, 0.07];
        for c in 0..3 {
            m.beta_d[3 * p + c] = base[c] * rng.gen_range(0.7..1.3);
            m.beta_b[3 * p + c] = [0.30, 0.20, 0.15][c] * rng.gen_range(0.7..1.3);
        }
    }
    (j, depth, m)
}

fn t(v: &[f32], shape: &[usize]) -> Tensor {
    Tensor::from_slice(v, shape, &Device::Cpu).unwrap()
}

#[test]
fn restoration_inverts_formation_where_the_transmission_is_above_the_clamp() {
    let (j, depth, m) = random_frame(1);
    let i = form(&j, &depth, &m).unwrap();
    let back = restore(&i, &depth, &m, DEFAULT_T_MIN).unwrap();
    let ok = transmission_ok(&depth, &m, DEFAULT_T_MIN).unwrap();
    let (mut n_ok, mut n_clamped) = (0, 0);
    for p in 0..W * H {
        for c in 0..3 {
            let k = 3 * p + c;
            if ok[p] {
                assert!(
                    (back[k] - j[k]).abs() <= 2e-5,
                    "pixel {p}: {} vs {}",
                    back[k],
                    j[k]
                );
            }
        }
        if ok[p] {
            n_ok += 1;
        } else {
            n_clamped += 1;
        }
    }
    assert!(
        n_ok > 10 && n_clamped > 0,
        "the frame must exercise both regimes ({n_ok} ok, {n_clamped} clamped)"
    );
}

#[test]
fn plain_twin_equals_the_tensor_version() {
    let (j, depth, m) = random_frame(2);
    let i = form(&j, &depth, &m).unwrap();
    let bd = t(&m.beta_d, &[H, W, 3]);
    let bb = t(&m.beta_b, &[H, W, 3]);
    let binf = t(&m.b_inf, &[3]);
    let it = form_tensor(&t(&j, &[H, W, 3]), &t(&depth, &[H, W]), &bd, &bb, &binf).unwrap();
    for (a, b) in to_f32_vec(&it).unwrap().iter().zip(&i) {
        assert!((a - b).abs() <= 1e-6, "formation {a} vs {b}");
    }
    let rt = restore_tensor(
        &it,
        &t(&depth, &[H, W]),
        &bd,
        &bb,
        &binf,
        DEFAULT_T_MIN as f64,
    )
    .unwrap();
    let rp = restore(&i, &depth, &m, DEFAULT_T_MIN).unwrap();
    for (a, b) in to_f32_vec(&rt).unwrap().iter().zip(&rp) {
        assert!(
            (a - b).abs() <= 1e-4 * b.abs().max(1.0),
            "restoration {a} vs {b}"
        );
    }
}

#[test]
fn only_beta_times_depth_matters() {
    let (j, depth, m) = random_frame(3);
    let i = form(&j, &depth, &m).unwrap();
    for s in [0.25f32, 3.0, 10.0] {
        let mut ms = m.clone();
        ms.beta_d.iter_mut().for_each(|b| *b *= s);
        ms.beta_b.iter_mut().for_each(|b| *b *= s);
        let ds: Vec<f32> = depth.iter().map(|d| d / s).collect();
        let is = form(&j, &ds, &ms).unwrap();
        for (a, b) in is.iter().zip(&i) {
            assert!((a - b).abs() <= 1e-5, "scale {s}: {a} vs {b}");
        }
        let rs = restore(&is, &ds, &ms, DEFAULT_T_MIN).unwrap();
        let r = restore(&i, &depth, &m, DEFAULT_T_MIN).unwrap();
        for (a, b) in rs.iter().zip(&r) {
            assert!(
                (a - b).abs() <= 1e-4 * b.abs().max(1.0),
                "scale {s}: restored {a} vs {b}"
            );
        }
        // The water losses see the same thing.
        let lj = |bd: &[f32], bb: &[f32], d: &[f32]| {
            l_j(
                &t(&i, &[H, W, 3]),
                &t(&j, &[H, W, 3]),
                &t(d, &[H, W]),
                &t(bd, &[H, W, 3]),
                &t(bb, &[H, W, 3]),
                &t(&m.b_inf, &[3]),
                0.05,
            )
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
        };
        let (a, b) = (
            lj(&ms.beta_d, &ms.beta_b, &ds),
            lj(&m.beta_d, &m.beta_b, &depth),
        );
        assert!((a - b).abs() <= 1e-5, "scale {s}: L_J {a} vs {b}");
    }
}

#[test]
fn losses_match_hand_computed_values() {
    // L_Binf: two far water pixels of colours (0.2, 0.4, 0.6) and (0.4, 0.4, 0.2): mean
    // (0.3, 0.4, 0.4); B_inf = (0.1, 0.5, 0.4) -> |0.2| + |0.1| + 0 = 0.3. The third pixel is not water.
    let i = t(&[0.2, 0.4, 0.6, 0.4, 0.4, 0.2, 0.9, 0.9, 0.9], &[1, 3, 3]);
    let far = t(&[1.0, 1.0, 0.0], &[1, 3]);
    let l = l_binf(&t(&[0.1, 0.5, 0.4], &[3]), &i, &far)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!((l - 0.3).abs() < 1e-6, "L_Binf = {l}");
    let none = l_binf(&t(&[0.1, 0.5, 0.4], &[3]), &i, &t(&[0.0; 3], &[1, 3])).unwrap();
    assert_eq!(
        none.to_scalar::<f32>().unwrap(),
        0.0,
        "empty far region gives zero"
    );
    // Jerlov: pixel 1 (R,G,B) = (0.1, 0.3, 0.2): 0.2 + 0 ; pixel 2 = (0.5, 0.2, 0.4): 0 + 0.2 -> mean 0.2.
    let bd = t(&[0.1, 0.3, 0.2, 0.5, 0.2, 0.4], &[1, 2, 3]);
    let l = l_jerlov(&bd).unwrap().to_scalar::<f32>().unwrap();
    assert!((l - 0.2).abs() < 1e-6, "L_Jerlov = {l}");
    // TV of a 2x2 single-channel map [[0, 1], [3, 5]]: dx |1|,|2| -> mean 1.5; dy |3|,|4| -> 3.5.
    let b = t(&[0.0, 1.0, 3.0, 5.0], &[2, 2, 1]);
    let l = l_tv(&b).unwrap().to_scalar::<f32>().unwrap();
    assert!((l - 5.0).abs() < 1e-6, "L_TV = {l}");
    // L_J with a clear medium (beta = 0) is mean |I - J|.
    let z = t(&[0.0; 6], &[1, 2, 3]);
    let l = l_j(
        &t(&[0.5; 6], &[1, 2, 3]),
        &t(&[0.25; 6], &[1, 2, 3]),
        &t(&[2.0, 3.0], &[1, 2]),
        &z,
        &z,
        &t(&[0.3; 3], &[3]),
        0.05,
    )
    .unwrap()
    .to_scalar::<f32>()
    .unwrap();
    assert!((l - 0.25).abs() < 1e-6, "L_J = {l}");
}

#[test]
fn far_water_mask_keeps_the_far_half_of_the_water() {
    let water = [1.0, 1.0, 1.0, 1.0, 0.0];
    let depth = [1.0, 4.0, 2.0, 3.0, 9.0];
    assert_eq!(
        far_water_mask(&water, Some(&depth), 0.5).unwrap(),
        vec![0.0, 1.0, 0.0, 1.0, 0.0]
    );
    assert_eq!(
        far_water_mask(&water, None, 0.5).unwrap(),
        vec![1.0, 1.0, 1.0, 1.0, 0.0]
    );
    assert!(
        far_water_mask(&water, Some(&depth[..3]), 0.5).is_err(),
        "length mismatch must be an error"
    );
}

fn var(v: &[f64], shape: &[usize]) -> Var {
    Var::from_tensor(&Tensor::from_slice(v, shape, &Device::Cpu).unwrap()).unwrap()
}

/// Central differences (h = 1e-6) of `f` with respect to every element of `x`, against autograd.
fn fd_check(name: &str, x: &Var, f: &dyn Fn(&Tensor) -> Tensor) {
    let loss = f(x.as_tensor());
    let grads = loss.backward().unwrap();
    let an: Vec<f64> = grads
        .get(x.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let base: Vec<f64> = x.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
    let shape = x.as_tensor().dims().to_vec();
    let h = 1e-6;
    for k in 0..base.len() {
        let eval = |delta: f64| {
            let mut v = base.clone();
            v[k] += delta;
            f(&Tensor::from_slice(&v, shape.as_slice(), &Device::Cpu).unwrap())
                .to_scalar::<f64>()
                .unwrap()
        };
        let fd = (eval(h) - eval(-h)) / (2.0 * h);
        assert!(
            (fd - an[k]).abs() <= 1e-6 + 1e-4 * fd.abs(),
            "{name}[{k}]: finite difference {fd} vs autograd {}",
            an[k]
        );
    }
}

#[test]
fn every_loss_gradient_matches_finite_differences() {
    let (j, depth, m) = random_frame(4);
    let i = form(&j, &depth, &m).unwrap();
    let f64v = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
    let (i64_, depth64) = (f64v(&i), f64v(&depth));
    // Perturb J_GS so L_J is away from its kinks (|x| at 0).
    let jgs: Vec<f64> = j
        .iter()
        .enumerate()
        .map(|(k, &x)| x as f64 + 0.05 * ((k % 7) as f64 - 3.0))
        .collect();
    let c = |v: &[f64], s: &[usize]| Tensor::from_slice(v, s, &Device::Cpu).unwrap();
    let bd = var(&f64v(&m.beta_d), &[H, W, 3]);
    let bb = var(&f64v(&m.beta_b), &[H, W, 3]);
    let binf = var(&[0.12, 0.33, 0.41], &[3]);
    let s3 = [H, W, 3];
    let s2 = [H, W];
    fd_check("L_J/beta_d", &bd, &|x| {
        l_j(
            &c(&i64_, &s3),
            &c(&jgs, &s3),
            &c(&depth64, &s2),
            x,
            bb.as_tensor(),
            binf.as_tensor(),
            0.05,
        )
        .unwrap()
    });
    fd_check("L_J/beta_b", &bb, &|x| {
        l_j(
            &c(&i64_, &s3),
            &c(&jgs, &s3),
            &c(&depth64, &s2),
            bd.as_tensor(),
            x,
            binf.as_tensor(),
            0.05,
        )
        .unwrap()
    });
    fd_check("L_J/b_inf", &binf, &|x| {
        l_j(
            &c(&i64_, &s3),
            &c(&jgs, &s3),
            &c(&depth64, &s2),
            bd.as_tensor(),
            bb.as_tensor(),
            x,
            0.05,
        )
        .unwrap()
    });
    let dv = var(&depth64, &s2);
    fd_check("L_J/depth", &dv, &|x| {
        l_j(
            &c(&i64_, &s3),
            &c(&jgs, &s3),
            x,
            bd.as_tensor(),
            bb.as_tensor(),
            binf.as_tensor(),
            0.05,
        )
        .unwrap()
    });
    let jv = var(&jgs, &s3);
    fd_check("L_J/J_GS", &jv, &|x| {
        l_j(
            &c(&i64_, &s3),
            x,
            &c(&depth64, &s2),
            bd.as_tensor(),
            bb.as_tensor(),
            binf.as_tensor(),
            0.05,
        )
        .unwrap()
    });
    let far = c(
        &f64v(&far_water_mask(&[1.0; W * H], Some(&depth), 0.5).unwrap()),
        &s2,
    );
    fd_check("L_Binf/b_inf", &binf, &|x| {
        l_binf(x, &c(&i64_, &s3), &far).unwrap()
    });
    // Jerlov on a map that violates the ordering somewhere (kinks avoided by the random values).
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mixed: Vec<f64> = (0..3 * W * H).map(|_| rng.gen_range(0.05..0.5)).collect();
    let mv = var(&mixed, &s3);
    fd_check("L_Jerlov/beta_d", &mv, &|x| l_jerlov(x).unwrap());
    fd_check("L_TV/beta", &mv, &|x| l_tv(x).unwrap());
    // Formation itself, through a weighted sum.
    let wts = c(
        &(0..3 * W * H)
            .map(|k| ((k * 37) % 11) as f64 / 11.0 - 0.4)
            .collect::<Vec<_>>(),
        &s3,
    );
    fd_check("form/beta_d", &bd, &|x| {
        form_tensor(
            &c(&f64v(&j), &s3),
            &c(&depth64, &s2),
            x,
            bb.as_tensor(),
            binf.as_tensor(),
        )
        .unwrap()
        .mul(&wts)
        .unwrap()
        .sum_all()
        .unwrap()
    });
}

#[test]
fn bad_shapes_and_values_are_errors() {
    let (j, depth, mut m) = random_frame(5);
    assert!(form(&j[..10], &depth, &m).is_err(), "short image");
    assert!(restore(&j, &depth, &m, 0.0).is_err(), "t_min 0");
    m.beta_d[4] = f32::NAN;
    let e = form(&j, &depth, &m).unwrap_err();
    assert!(e.to_string().contains("beta_d[4]"), "{e}");
    let bad = form_tensor(
        &t(&j, &[H, W, 3]),
        &t(&depth[..W], &[1, W]),
        &t(&m.beta_b, &[H, W, 3]),
        &t(&m.beta_b, &[H, W, 3]),
        &t(&m.b_inf, &[3]),
    );
    assert!(bad.is_err(), "depth of the wrong shape must be an error");
}
