//! The test-time refinement's gradients against central finite differences in f64 (objective:
//! formation model with coverage, L1 + D-SSIM, depth prior; medium field; focal length; pose
//! increment), its SSIM against the metrics crate's 3DGS SSIM, and option checks.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken inputs

use nemosplat_pipeline::refinement::medium_field::MediumField;
use nemosplat_pipeline::refinement::objective::{
    blur, frame_loss, frame_loss_reference, ssim_with_grad, FrameLoss, MediumView,
    ObjectiveWeights, Rendered,
};
use nemosplat_pipeline::refinement::{
    apply_left, floor_to_footprint, focal_grad, fuse_evidence, open_water, resize_area, Holdout,
    RefineConfig, WATER_COLOUR_TOLERANCE,
};
use nemosplat_splat::{render, render_backward, Camera, Cotangents, Gaussians, RenderSettings};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn rnd(rng: &mut ChaCha8Rng, n: usize, lo: f64, hi: f64) -> Vec<f64> {
    (0..n).map(|_| rng.gen_range(lo..hi)).collect()
}

/// A small random frame: rasterizer outputs, medium, target and depth prior, all f64.
struct Case {
    w: usize,
    h: usize,
    rgb: Vec<f64>,
    alpha: Vec<f64>,
    depth: Vec<f64>,
    bd: Vec<f64>,
    bb: Vec<f64>,
    b: [f64; 3],
    target: Vec<f64>,
    prior: Vec<f64>,
}

fn case(seed: u64) -> Case {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (w, h) = (13, 9);
    let n = w * h;
    let alpha = rnd(&mut rng, n, 0.05, 0.99);
    let rgb: Vec<f64> = rnd(&mut rng, 3 * n, 0.0, 1.0)
        .iter()
        .enumerate()
        .map(|(k, v)| v * alpha[k / 3])
        .collect();
    let mut prior = rnd(&mut rng, n, 0.5, 3.0);
    prior[3] = 0.0; // open water in the prior
    Case {
        w,
        h,
        rgb,
        depth: rnd(&mut rng, n, 0.5, 4.0),
        alpha,
        bd: rnd(&mut rng, 3 * n, 0.05, 0.8),
        bb: rnd(&mut rng, 3 * n, 0.05, 0.8),
        b: [0.1, 0.35, 0.5],
        target: rnd(&mut rng, 3 * n, 0.0, 1.0),
        prior,
    }
}

/// The objective of a case, with its gradients.
fn evaluate(
    c: &Case,
    wts: &ObjectiveWeights,
) -> nemosplat_pipeline::refinement::objective::FrameLoss<f64> {
    let r = Rendered {
        width: c.w,
        height: c.h,
        rgb: &c.rgb,
        alpha: &c.alpha,
        depth_expected: &c.depth,
    };
    let m = MediumView {
        beta_d: &c.bd,
        beta_b: &c.bb,
        b_inf: c.b,
    };
    frame_loss(&r, &m, &c.target, &c.prior, wts)
}

fn loss_of(c: &Case, wts: &ObjectiveWeights) -> f64 {
    evaluate(c, wts).loss
}

/// Central differences of `loss_of` along each entry of one input, against the analytic
/// gradient, relative to the gradient's scale.
fn check(
    name: &str,
    c: &Case,
    wts: &ObjectiveWeights,
    pick: fn(&mut Case) -> &mut Vec<f64>,
    analytic: &[f64],
) {
    let eps = 1e-6;
    let mut worst = 0.0f64;
    let scale = analytic.iter().fold(1e-12f64, |a, &b| a.max(b.abs()));
    let n = pick(&mut case(0)).len();
    for k in (0..n).step_by(7) {
        let mut a = Case { ..clone_case(c) };
        pick(&mut a)[k] += eps;
        let mut b = clone_case(c);
        pick(&mut b)[k] -= eps;
        let fd = (loss_of(&a, wts) - loss_of(&b, wts)) / (2.0 * eps);
        worst = worst.max((fd - analytic[k]).abs() / scale);
    }
    assert!(worst < 1e-4, "{name}: worst relative error {worst:e}");
}

fn clone_case(c: &Case) -> Case {
    Case {
        w: c.w,
        h: c.h,
        rgb: c.rgb.clone(),
        alpha: c.alpha.clone(),
        depth: c.depth.clone(),
        bd: c.bd.clone(),
        bb: c.bb.clone(),
        b: c.b,
        target: c.target.clone(),
        prior: c.prior.clone(),
    }
}

/// Objective weights that switch each term on and off: rendering loss only, everything, D-SSIM
/// alone, the water priors alone.
fn weight_sets() -> [ObjectiveWeights; 4] {
    let w = |dssim, depth, gray_world, open_water| ObjectiveWeights {
        dssim,
        depth,
        gray_world,
        open_water,
    };
    [
        w(0.0, 0.0, 0.0, 0.0),
        w(0.2, 0.3, 0.7, 0.4),
        w(1.0, 0.0, 0.0, 0.0),
        w(0.0, 0.0, 2.0, 3.0),
    ]
}

#[test]
fn objective_gradients_match_finite_differences_in_f64() {
    let c = case(3);
    // L1 is not differentiable at 0; the random target keeps every residual far from it.
    for wts in weight_sets() {
        let fl = evaluate(&c, &wts);
        check("rgb", &c, &wts, |c| &mut c.rgb, &fl.d_rgb);
        check("alpha", &c, &wts, |c| &mut c.alpha, &fl.d_alpha);
        check("depth", &c, &wts, |c| &mut c.depth, &fl.d_depth_expected);
        check("beta_D", &c, &wts, |c| &mut c.bd, &fl.d_beta_d);
        check("beta_B", &c, &wts, |c| &mut c.bb, &fl.d_beta_b);
        // B_inf: three scalars.
        for ch in 0..3 {
            let eps = 1e-6;
            let (mut a, mut b) = (clone_case(&c), clone_case(&c));
            a.b[ch] += eps;
            b.b[ch] -= eps;
            let fd = (loss_of(&a, &wts) - loss_of(&b, &wts)) / (2.0 * eps);
            assert!(
                (fd - fl.d_b_inf[ch]).abs() < 1e-6 * (1.0 + fd.abs()),
                "B_inf[{ch}]: {fd} vs {}",
                fl.d_b_inf[ch]
            );
        }
    }
}

/// Every output of a frame loss as bits (the losses' f64s, then each gradient's f32s).
fn loss_bits(fl: &FrameLoss<f32>) -> Vec<u64> {
    let mut v: Vec<u64> = [
        fl.loss,
        fl.l1,
        fl.ssim,
        fl.depth,
        fl.gray_world,
        fl.open_water,
    ]
    .iter()
    .map(|x| x.to_bits())
    .collect();
    for g in [
        &fl.d_rgb,
        &fl.d_alpha,
        &fl.d_depth_expected,
        &fl.d_beta_d,
        &fl.d_beta_b,
    ] {
        v.push(g.len() as u64);
        v.extend(g.iter().map(|x| u64::from(x.to_bits())));
    }
    v.extend(fl.d_b_inf.iter().map(|x| u64::from(x.to_bits())));
    v
}

#[test]
fn parallel_objective_gives_the_bits_of_the_reference() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    // Large enough for several parallel tasks (4096 pixels each), odd sizes, some pixels with
    // no depth (the composition clamps them, the gradients skip them).
    let (w, h) = (97, 61);
    let n = w * h;
    let f = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
    let alpha = f(rnd(&mut rng, n, 0.0, 1.0));
    let rgb: Vec<f32> = f(rnd(&mut rng, 3 * n, 0.0, 1.0))
        .iter()
        .enumerate()
        .map(|(k, v)| v * alpha[k / 3])
        .collect();
    let mut depth = f(rnd(&mut rng, n, 0.2, 6.0));
    for p in (0..n).step_by(13) {
        depth[p] = if p % 2 == 0 { 0.0 } else { -0.5 };
    }
    let mut prior = f(rnd(&mut rng, n, 0.5, 3.0));
    for p in (0..n).step_by(17) {
        prior[p] = 0.0;
    }
    let (bd, bb) = (
        f(rnd(&mut rng, 3 * n, 0.02, 0.9)),
        f(rnd(&mut rng, 3 * n, 0.02, 0.9)),
    );
    let mut target = f(rnd(&mut rng, 3 * n, 0.0, 1.0));
    // Some exact matches: the L1 sign is 0 there.
    for k in (0..3 * n).step_by(29) {
        target[k] = rgb[k];
    }
    let r = Rendered {
        width: w,
        height: h,
        rgb: &rgb,
        alpha: &alpha,
        depth_expected: &depth,
    };
    let m = MediumView {
        beta_d: &bd,
        beta_b: &bb,
        b_inf: [0.12f32, 0.31, 0.47],
    };
    for wts in weight_sets() {
        let fast = loss_bits(&frame_loss(&r, &m, &target, &prior, &wts));
        let reference = loss_bits(&frame_loss_reference(&r, &m, &target, &prior, &wts));
        assert_eq!(fast.len(), reference.len(), "output sizes differ ({wts:?})");
        let first = fast.iter().zip(&reference).position(|(a, b)| a != b);
        assert!(
            first.is_none(),
            "bits differ at output entry {first:?} ({wts:?})"
        );
    }
}

#[test]
fn ssim_matches_the_metrics_crate_and_blur_is_self_adjoint() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (w, h) = (23, 17);
    let a = rnd(&mut rng, 3 * w * h, 0.0, 1.0);
    let b: Vec<f64> = a
        .iter()
        .map(|v| (v + rng.gen_range(-0.2..0.2)).clamp(0.0, 1.0))
        .collect();
    let (s, _) = ssim_with_grad(&a, &b, w, h);
    let reference = nemosplat_eval::image::ssim_3dgs(&a, &b, w, h).expect("ssim");
    assert!((s - reference).abs() < 1e-12, "{s} vs {reference}");
    // <G x, y> == <x, G y>: what the SSIM backward relies on.
    let x = rnd(&mut rng, w * h, -1.0, 1.0);
    let y = rnd(&mut rng, w * h, -1.0, 1.0);
    let gx = blur(&x, w, h);
    let gy = blur(&y, w, h);
    let l: f64 = gx.iter().zip(&y).map(|(a, b)| a * b).sum();
    let r: f64 = x.iter().zip(&gy).map(|(a, b)| a * b).sum();
    assert!((l - r).abs() < 1e-12, "{l} vs {r}");
}

/// The separable blur's definition, pixel by pixel: the 11 taps of the normalised sigma-1.5
/// window, in order from zero, first along rows (taps outside the row skipped), then along
/// columns the same way.
fn blur_by_definition(x: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut k = [0f64; 11];
    for (i, v) in k.iter_mut().enumerate() {
        let d = i as f64 - 5.0;
        *v = (-d * d / (2.0 * 1.5 * 1.5)).exp();
    }
    let sum: f64 = k.iter().sum();
    let k = k.map(|v| (v / sum) as f32);
    let pass = |src: &[f32], along_rows: bool| -> Vec<f32> {
        let mut out = vec![0f32; w * h];
        for yy in 0..h {
            for xx in 0..w {
                let mut s = 0f32;
                for (t, &kv) in k.iter().enumerate() {
                    let (xi, yi) = if along_rows {
                        (xx as isize + t as isize - 5, yy as isize)
                    } else {
                        (xx as isize, yy as isize + t as isize - 5)
                    };
                    if xi >= 0 && (xi as usize) < w && yi >= 0 && (yi as usize) < h {
                        s += kv * src[yi as usize * w + xi as usize];
                    }
                }
                out[yy * w + xx] = s;
            }
        }
        out
    };
    pass(&pass(x, true), false)
}

#[test]
fn blur_gives_the_bits_of_its_definition_at_every_width() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    for (w, h) in [(1, 3), (7, 5), (10, 4), (11, 11), (12, 6), (37, 9)] {
        let x: Vec<f32> = (0..w * h).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
        let fast = blur(&x, w, h);
        let slow = blur_by_definition(&x, w, h);
        let bits = |v: &[f32]| v.iter().map(|a| a.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(&fast),
            bits(&slow),
            "blur at {w}x{h} differs from its definition"
        );
    }
}

#[test]
fn medium_field_gradients_match_finite_differences() {
    let (w, h) = (11, 7);
    let maps = vec![
        (
            vec![0.3f32; 3 * w * h],
            vec![0.2f32; 3 * w * h],
            [0.1, 0.3, 0.4],
        ),
        (
            vec![0.5f32; 3 * w * h],
            vec![0.1f32; 3 * w * h],
            [0.2, 0.3, 0.5],
        ),
    ];
    let mut f = MediumField::from_maps(&maps, (3, 4));
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for v in f.res_d.iter_mut().chain(f.res_b.iter_mut()) {
        *v = rng.gen_range(-0.3..0.3);
    }
    // A linear probe L = <c_d, beta_D> + <c_b, beta_B> + TV + Jerlov of frame 1.
    let cd: Vec<f32> = (0..3 * w * h).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let cb: Vec<f32> = (0..3 * w * h).map(|_| rng.gen_range(-1.0..1.0)).collect();
    f.log_beta_d[3..6].copy_from_slice(&[0.1f32.ln(), 0.3f32.ln(), 0.2f32.ln()]);
    let probe = |f: &MediumField| -> f64 {
        let (bd, bb) = f.maps(1, w, h);
        let mut g = f.zero_grad();
        let reg = f.regularise(1, 0.5, 2.0, &mut g);
        bd.iter()
            .zip(&cd)
            .map(|(a, b)| f64::from(a * b))
            .sum::<f64>()
            + bb.iter()
                .zip(&cb)
                .map(|(a, b)| f64::from(a * b))
                .sum::<f64>()
            + reg
    };
    let (bd, bb) = f.maps(1, w, h);
    let mut g = f.zero_grad();
    f.backward(1, w, h, (&bd, &bb), (&cd, &cb), [0.0; 3], &mut g);
    f.regularise(1, 0.5, 2.0, &mut g);
    let eps = 1e-2f32;
    type Pick = fn(&mut MediumField) -> &mut Vec<f32>;
    let arrays: [(&str, Pick, &[f32]); 4] = [
        ("log_beta_d", |f| &mut f.log_beta_d, &g.log_beta_d),
        ("log_beta_b", |f| &mut f.log_beta_b, &g.log_beta_b),
        ("res_d", |f| &mut f.res_d, &g.res_d),
        ("res_b", |f| &mut f.res_b, &g.res_b),
    ];
    for (name, pick, an) in arrays {
        for k in 0..an.len() {
            let (mut a, mut b) = (f.clone(), f.clone());
            pick(&mut a)[k] += eps;
            pick(&mut b)[k] -= eps;
            let fd = (probe(&a) - probe(&b)) / (2.0 * f64::from(eps));
            let tol = 2e-2 * (1.0 + fd.abs());
            assert!(
                (fd - f64::from(an[k])).abs() < tol,
                "{name}[{k}]: finite difference {fd} vs {}",
                an[k]
            );
        }
    }
}

fn gaussians(seed: u64, n: usize) -> Gaussians<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut g = Gaussians::empty(1);
    for _ in 0..n {
        g.means.extend([
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-0.7..0.7),
            rng.gen_range(3.0..5.0),
        ]);
        g.quats_wxyz.extend(rnd(&mut rng, 4, -1.0, 1.0));
        g.log_scales.extend(rnd(&mut rng, 3, -2.5, -1.2));
        g.opacity_logits.push(rng.gen_range(-1.0..2.0));
        g.sh.extend(rnd(&mut rng, 12, -0.5, 0.5));
    }
    g
}

/// Random cotangents of a `w x h` render (colour, alpha, accumulated depth).
fn probe(seed: u64, w: usize, h: usize) -> [Vec<f64>; 3] {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    [
        rnd(&mut rng, 3 * w * h, -1.0, 1.0),
        rnd(&mut rng, w * h, -1.0, 1.0),
        rnd(&mut rng, w * h, -0.2, 0.2),
    ]
}

/// Forward and backward of `g` seen by `cam` against the probe cotangents `c`.
fn forward_backward<T: nemosplat_splat::Real>(
    g: &Gaussians<T>,
    cam: &Camera<T>,
    c: &[Vec<T>],
) -> (nemosplat_splat::Render<T>, nemosplat_splat::Gradients<T>) {
    let settings = RenderSettings::default();
    let r = render(g, cam, &settings).expect("render");
    let cot = Cotangents {
        rgb: Some(&c[0]),
        alpha: Some(&c[1]),
        depth: Some(&c[2]),
        depth_expected: None,
    };
    let gr = render_backward(g, cam, &settings, &r, &cot).expect("backward");
    (r, gr)
}

/// A loss that reads colour, alpha and expected depth: `<c_rgb, rgb> + <c_a, alpha> + <c_d, D>`.
fn probe_loss(g: &Gaussians<f64>, cam: &Camera<f64>, c: &[Vec<f64>; 3]) -> f64 {
    let r = render(g, cam, &RenderSettings::default()).expect("render");
    let d = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    d(&r.rgb, &c[0]) + d(&r.alpha, &c[1]) + d(&r.depth, &c[2])
}

#[test]
fn focal_gradient_matches_finite_differences_in_f64() {
    let g = gaussians(11, 40);
    let (w, h) = (40, 30);
    let mut cam = Camera::<f64>::looking_forward(w, h, 35.0);
    cam.fy = 33.0;
    cam.cx = 19.3;
    let c = probe(2, w, h);
    // focal_grad is written for f32 renders: run the same scene in f32 for it.
    let g32 = Gaussians::<f32> {
        means: g.means.iter().map(|&v| v as f32).collect(),
        quats_wxyz: g.quats_wxyz.iter().map(|&v| v as f32).collect(),
        log_scales: g.log_scales.iter().map(|&v| v as f32).collect(),
        opacity_logits: g.opacity_logits.iter().map(|&v| v as f32).collect(),
        sh: g.sh.iter().map(|&v| v as f32).collect(),
        sh_degree: 1,
    };
    let cam32 = cam.cast::<f32>();
    let c32: Vec<Vec<f32>> = c
        .iter()
        .map(|v| v.iter().map(|&x| x as f32).collect())
        .collect();
    let (r32, gr32) = forward_backward(&g32, &cam32, &c32);
    let (gx, gy) = focal_grad(&r32, &gr32.screen, &cam32, 0.3);
    let eps = 1e-4;
    for (axis, an) in [(0, gx), (1, gy)] {
        let (mut a, mut b) = (cam.clone(), cam.clone());
        if axis == 0 {
            a.fx += eps;
            b.fx -= eps;
        } else {
            a.fy += eps;
            b.fy -= eps;
        }
        let fd = (probe_loss(&g, &a, &c) - probe_loss(&g, &b, &c)) / (2.0 * eps);
        assert!(
            (fd - an).abs() < 2e-3 * (1.0 + fd.abs()),
            "d/df{}: finite difference {fd} vs {an}",
            if axis == 0 { "x" } else { "y" }
        );
    }
}

#[test]
fn pose_increment_follows_the_tracking_jacobian() {
    // d loss / d xi of the rasterizer, checked through apply_left: L(Exp(eps e_k) V).
    let g = gaussians(12, 30);
    let (w, h) = (36, 28);
    let mut cam = Camera::<f64>::looking_forward(w, h, 30.0);
    cam.cam_from_world = apply_left(&cam.cam_from_world, [0.05, -0.02, 0.1, 0.02, -0.03, 0.01]);
    let c = probe(4, w, h);
    let (_, gr) = forward_backward(&g, &cam, &c);
    let eps = 1e-6;
    for k in 0..6 {
        let mut d = [0.0; 6];
        d[k] = eps;
        let mut a = cam.clone();
        a.cam_from_world = apply_left(&cam.cam_from_world, d);
        d[k] = -eps;
        let mut b = cam.clone();
        b.cam_from_world = apply_left(&cam.cam_from_world, d);
        let fd = (probe_loss(&g, &a, &c) - probe_loss(&g, &b, &c)) / (2.0 * eps);
        assert!(
            (fd - gr.xi_left[k]).abs() < 1e-4 * (1.0 + fd.abs()),
            "xi[{k}]: finite difference {fd} vs {}",
            gr.xi_left[k]
        );
    }
}

#[test]
fn holdout_selection_and_bad_options() {
    let h = Holdout::new(2).expect("K = 2");
    let held: Vec<usize> = (0..7).filter(|&i| h.holds_out(i)).collect();
    assert_eq!(held, vec![1, 3, 5], "K = 2 holds out the odd frames");
    let h = Holdout::new(5).expect("K = 5");
    let held: Vec<usize> = (0..12).filter(|&i| h.holds_out(i)).collect();
    assert_eq!(held, vec![2, 7], "K = 5 holds out i % 5 == 2");
    for k in [0, 1] {
        let e = Holdout::new(k).expect_err("K < 2 is refused").to_string();
        assert!(e.contains("--holdout-every"), "{e}");
    }
    let bad = [
        RefineConfig {
            steps: 0,
            ..RefineConfig::default()
        },
        RefineConfig {
            time_limit_s: Some(-1.0),
            ..RefineConfig::default()
        },
        RefineConfig {
            time_limit_s: Some(f64::NAN),
            ..RefineConfig::default()
        },
        RefineConfig {
            dssim: 1.5,
            ..RefineConfig::default()
        },
        RefineConfig {
            lr_scale: 0.0,
            ..RefineConfig::default()
        },
        RefineConfig {
            dynamic_lr_scale: f64::NAN,
            ..RefineConfig::default()
        },
        RefineConfig {
            dynamic_lr_scale: -2.0,
            ..RefineConfig::default()
        },
    ];
    for c in bad {
        assert!(c.check().is_err(), "{c:?} must be refused");
    }
    RefineConfig::default()
        .check()
        .expect("the defaults are valid");
}

#[test]
fn open_water_needs_no_coverage_and_the_veiling_light_or_the_networks_word() {
    let b = [0.1, 0.4, 0.3];
    let near = WATER_COLOUR_TOLERANCE * 0.9;
    let far = WATER_COLOUR_TOLERANCE * 1.1;
    // (coverage, network depth, recorded colour) -> open water?
    let cases: [(f32, f32, [f32; 3], bool); 6] = [
        (0.9, 0.0, b, false),              // covered: a surface, whatever else
        (0.1, 0.0, [0.9, 0.1, 0.1], true), // uncovered, the network saw water
        (0.1, 2.0, b, true),               // uncovered, records B_inf
        (0.1, 2.0, [b[0] + near, b[1] - near, b[2] + near], true),
        (0.1, 2.0, [b[0] + far, b[1] - far, b[2] + far], false), // a missed surface
        (0.49, 2.0, [0.5, 0.5, 0.5], false),
    ];
    let alpha: Vec<f32> = cases.iter().map(|c| c.0).collect();
    let prior: Vec<f32> = cases.iter().map(|c| c.1).collect();
    let rgb: Vec<f32> = cases.iter().flat_map(|c| c.2).collect();
    let got = open_water(&alpha, &prior, &rgb, b, 0.5);
    for (k, (c, g)) in cases.iter().zip(&got).enumerate() {
        assert_eq!(*g, c.3, "case {k}: {c:?}");
    }
}

#[test]
fn dynamic_gaussians_are_widened_to_the_footprint_floor_only() {
    // Camera at the origin looking down +z, fx = 200 at 100x80.
    let eye = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let cam = Camera::<f32>::from_parts(100, 80, [200.0, 200.0, 50.0, 40.0], eye);
    let mut g = Gaussians::<f32>::empty(0);
    // At z = 4: 0.5 px is 0.01. Axes 0.001 (raised), 0.05 (kept), 0.0099 (raised).
    // Behind the camera: untouched.
    for (z, s) in [
        (4.0f32, [0.001f32, 0.05, 0.0099]),
        (-1.0, [0.001, 0.001, 0.001]),
    ] {
        g.means.extend([0.1, -0.2, z]);
        g.quats_wxyz.extend([1.0, 0.0, 0.0, 0.0]);
        g.log_scales.extend(s.map(f32::ln));
        g.opacity_logits.push(0.0);
        g.sh.extend([0.0; 3]);
    }
    let before = g.log_scales.clone();
    floor_to_footprint(&mut g, &cam, 0.5);
    let got: Vec<f32> = g.log_scales.iter().map(|v| v.exp()).collect();
    for (a, want) in [0.01f32, 0.05, 0.01].iter().enumerate() {
        assert!(
            (got[a] - want).abs() < 1e-6,
            "axis {a}: {} against {want}",
            got[a]
        );
    }
    assert_eq!(
        &g.log_scales[3..],
        &before[3..],
        "a Gaussian behind the camera moved"
    );
}

#[test]
fn evidence_fusion_and_area_resize() {
    // Coverage 1/2 leaves the network's probability; full coverage raises it, none lowers it.
    for p in [0.1f32, 0.5, 0.9] {
        assert!(
            (fuse_evidence(p, 0.5) - p).abs() < 1e-5,
            "neutral evidence changes {p}"
        );
        assert!(
            fuse_evidence(p, 1.0) > p && fuse_evidence(p, 0.0) < p,
            "evidence has no effect on {p}"
        );
    }
    // Area resize keeps the mean and averages 2x2 blocks exactly.
    let img: Vec<f32> = (0..4 * 6).map(|v| v as f32).collect();
    let r = resize_area(&img, 4, 6, 1, 2, 3);
    assert_eq!(r[0], (0.0 + 1.0 + 4.0 + 5.0) / 4.0, "2x2 block mean");
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    assert!(
        (mean(&r) - mean(&img)).abs() < 1e-5,
        "area resize keeps the mean"
    );
}

// ---- End to end on a tiny synthetic scene (oracle start, then perturbed) ----

use nemosplat_data::{synthesise, Layer, Overwrite, Preset, Sequence, SynthConfig};
use nemosplat_pipeline::oracle::{reconstruct as oracle_reconstruct, OracleConfig};
use nemosplat_pipeline::outputs::Reconstruction;
use nemosplat_pipeline::refinement::{refine, PoseTracking};

fn tiny(dir: &std::path::Path) -> (Sequence, Vec<Vec<f32>>) {
    tiny_at(dir, 96, 72)
}

fn tiny_at(dir: &std::path::Path, width: usize, height: usize) -> (Sequence, Vec<Vec<f32>>) {
    let cfg = SynthConfig {
        frames: 6,
        width,
        height,
        seed: 5,
        heldout_every: 0,
        ..SynthConfig::new(Preset::Boulder)
    };
    synthesise(&cfg, dir, Overwrite::Refuse, |_, _| {}).unwrap();
    let seq = Sequence::open(dir).unwrap();
    let rec = (0..seq.len())
        .map(|i| seq.rgb(Layer::Images, i).unwrap().data)
        .collect();
    (seq, rec)
}

fn oracle(gt: &Sequence) -> Reconstruction {
    oracle_reconstruct(
        gt,
        &OracleConfig {
            colour_fit: None,
            ..OracleConfig::default()
        },
    )
    .unwrap()
}

/// Rotation angle (rad) and centre distance between two rigid `cam_from_world`.
fn pose_error(a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]) -> (f64, f64) {
    let mut tr = 0.0;
    for i in 0..3 {
        for k in 0..3 {
            tr += a[i][k] * b[i][k];
        }
    }
    let angle = ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
    let centre = |m: &[[f64; 4]; 4]| -> [f64; 3] {
        [0, 1, 2].map(|j| -(0..3).map(|i| m[i][j] * m[i][3]).sum::<f64>())
    };
    let (ca, cb) = (centre(a), centre(b));
    let d = ((ca[0] - cb[0]).powi(2) + (ca[1] - cb[1]).powi(2) + (ca[2] - cb[2]).powi(2)).sqrt();
    (angle, d)
}

fn observed_psnr(rec: &Reconstruction, recorded: &[Vec<f32>]) -> f64 {
    use nemosplat_scene::scene4d::Water;
    let mut acc = (0.0, 0usize);
    for (i, r) in recorded.iter().enumerate() {
        let m = rec.frames[i]
            .maps
            .load(rec.width, rec.height)
            .unwrap()
            .medium;
        let mut scene = rec.scene.clone();
        scene.frames[i].medium = Some(m);
        let out = scene.render_frame(i, Water::With).unwrap();
        nemosplat_eval::image::accumulate_se(&out.observed.unwrap(), r, None, &mut acc);
    }
    nemosplat_eval::image::psnr_of_se(acc)
}

#[test]
fn refinement_returns_a_perturbed_scene_towards_the_truth() {
    let tmp = tempfile::tempdir().unwrap();
    let (gt, recorded) = tiny(&tmp.path().join("gt"));
    let truth = oracle(&gt);
    let mut rec = truth.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    // Poses (not the first: the gauge), veiling light, colours and positions perturbed.
    for i in 1..rec.frames.len() {
        let xi = [0.01, -0.008, 0.01, 0.01, -0.008, 0.006];
        let p = apply_left(&rec.frames[i].cam_from_world, xi);
        rec.frames[i].cam_from_world = p;
        rec.scene.frames[i].camera.cam_from_world = p.map(|r| r.map(|v| v as f32));
    }
    for f in rec.frames.iter_mut() {
        let mut m = f.maps.load(96, 72).unwrap();
        m.medium.b_inf = m.medium.b_inf.map(|v| (v + 0.06).min(1.0));
        f.b_inf = m.medium.b_inf;
        f.maps = nemosplat_pipeline::outputs::MapsStore::Memory(Box::new(m));
    }
    let mut s = rec.scene.static_set().clone();
    for v in s.harmonics.iter_mut() {
        *v += rng.gen_range(-0.15..0.15);
    }
    for v in s.means.iter_mut() {
        *v += rng.gen_range(-0.004..0.004);
    }
    rec.scene.set_static(s);
    let before = observed_psnr(&rec, &recorded);
    let err_before: Vec<(f64, f64)> = (1..6)
        .map(|i| {
            pose_error(
                &rec.frames[i].cam_from_world,
                &truth.frames[i].cam_from_world,
            )
        })
        .collect();
    let cfg = RefineConfig {
        steps: 360,
        split: nemosplat_pipeline::refinement::SplitUpdate::Off,
        // From the truth perturbed: the optimisation itself is under test, not the tracking
        // (which would rebuild the static set; tested below).
        track: PoseTracking::Off,
        // A frame's dynamic set can take up that frame's pose error over its own pixels, and
        // at the default 3x rates it takes more of it: the poses then come back to 0.45-0.67
        // of their perturbation (frame 2 above the 0.6 asked here) while the recording
        // re-renders as well (45.9 dB). The poses' convergence is under test: the static rates.
        dynamic_lr_scale: 1.0,
        ..RefineConfig::default()
    };
    let report = refine(&mut rec, &recorded, None, &cfg, |_, _, _| {}).unwrap();
    let after = observed_psnr(&rec, &recorded);
    let err_after: Vec<(f64, f64)> = (1..6)
        .map(|i| {
            pose_error(
                &rec.frames[i].cam_from_world,
                &truth.frames[i].cam_from_world,
            )
        })
        .collect();
    let b_err = |r: &Reconstruction| -> f64 {
        r.frames
            .iter()
            .zip(&truth.frames)
            .map(|(a, b)| {
                (0..3)
                    .map(|c| f64::from((a.b_inf[c] - b.b_inf[c]).abs()))
                    .sum::<f64>()
            })
            .sum::<f64>()
            / (3 * r.frames.len()) as f64
    };
    eprintln!(
        "PSNR {before:.2} -> {after:.2} dB; pose errors {err_before:?} -> {err_after:?}; B_inf error -> {:.4}; curve {:?}",
        b_err(&rec),
        report.curve.iter().step_by(9).collect::<Vec<_>>()
    );
    // Tolerances (measured values in the closing note): the recording re-rendered gains at
    // least 3 dB, every perturbed pose's rotation error falls below 60 % of the 0.0146 rad
    // perturbation, and the veiling light returns to within 0.03 of the truth (perturbed 0.06).
    assert!(after >= before + 3.0, "PSNR {before:.2} -> {after:.2} dB");
    for (i, (b, a)) in err_before.iter().zip(&err_after).enumerate() {
        assert!(
            a.0 < 0.6 * b.0,
            "frame {}: rotation error {:.4} -> {:.4} rad",
            i + 1,
            b.0,
            a.0
        );
    }
    assert!(b_err(&rec) < 0.03, "B_inf error {:.4}", b_err(&rec));
}

#[test]
fn held_out_pixels_change_only_their_own_pose_and_same_seed_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let (gt, recorded) = tiny(&tmp.path().join("gt"));
    let start = oracle(&gt);
    let cfg = RefineConfig {
        steps: 60,
        holdout_pose_steps: 10,
        ..RefineConfig::default()
    };
    let h = Holdout::new(2).unwrap();
    let run = |recorded: &[Vec<f32>]| {
        let mut rec = start.clone();
        refine(&mut rec, recorded, Some(h), &cfg, |_, _, _| {}).unwrap();
        rec
    };
    let a = run(&recorded);
    let again = run(&recorded);
    let mut changed = recorded.clone();
    for v in changed[3].iter_mut() {
        *v = 1.0 - *v;
    }
    let b = run(&changed);
    assert_eq!(
        a.scene.static_set(),
        again.scene.static_set(),
        "same input and seed, other Gaussians"
    );
    assert_eq!(
        a.scene.static_set(),
        b.scene.static_set(),
        "a held-out frame's pixels moved the static set"
    );
    for i in [0, 2, 4] {
        assert_eq!(
            a.scene.dynamic[i], b.scene.dynamic[i],
            "frame {i}'s dynamic set moved"
        );
        assert_eq!(
            a.frames[i].cam_from_world, b.frames[i].cam_from_world,
            "fitted pose {i} moved"
        );
        assert_eq!(
            a.frames[i].b_inf, b.frames[i].b_inf,
            "fitted medium {i} moved"
        );
    }
    assert_ne!(
        a.frames[3].cam_from_world, b.frames[3].cam_from_world,
        "the held-out frame's own pose is fitted to its pixels"
    );
}

/// The network's failure mode: every camera where the first one is. Tracking (one optimisation
/// step after it, so the tracking is what is measured) must bring the cameras back by at least
/// `1 - keep` of the centre error without turning them further; tolerances in the closing note.
fn tracking_recovers_cameras_that_did_not_move(mode: PoseTracking, keep: f64) {
    let tmp = tempfile::tempdir().unwrap();
    // Tracked at half the working size: 160x120 here.
    let (gt, recorded) = tiny_at(&tmp.path().join("gt"), 320, 240);
    let truth = oracle(&gt);
    let mut rec = truth.clone();
    let first = rec.frames[0].cam_from_world;
    for i in 1..rec.frames.len() {
        rec.frames[i].cam_from_world = first;
        rec.scene.frames[i].camera.cam_from_world = first.map(|r| r.map(|v| v as f32));
    }
    let err = |r: &Reconstruction| -> (f64, f64) {
        let e: Vec<(f64, f64)> = (1..r.frames.len())
            .map(|i| pose_error(&r.frames[i].cam_from_world, &truth.frames[i].cam_from_world))
            .collect();
        let n = e.len() as f64;
        (
            e.iter().map(|x| x.0).sum::<f64>() / n,
            e.iter().map(|x| x.1).sum::<f64>() / n,
        )
    };
    let before = err(&rec);
    let cfg = RefineConfig {
        steps: 1,
        track: mode,
        ..RefineConfig::default()
    };
    refine(&mut rec, &recorded, None, &cfg, |_, _, _| {}).unwrap();
    let after = err(&rec);
    eprintln!("{mode:?}: mean rotation / centre error {before:?} -> {after:?}");
    assert!(
        after.1 < keep * before.1,
        "{mode:?}: centre error {:.4} -> {:.4}",
        before.1,
        after.1
    );
    assert!(
        after.0 <= before.0 + 0.01,
        "{mode:?}: rotation error {:.4} -> {:.4} rad",
        before.0,
        after.0
    );
}

/// The rasterizer's pose fit alone: the centre error at least halved (measured 0.40 -> below
/// 0.20 on this tiny scene).
#[test]
fn photometric_tracking_recovers_cameras_that_did_not_move() {
    tracking_recovers_cameras_that_did_not_move(PoseTracking::Photometric, 0.5);
}

/// Direct alignment first (for large motions; unit tests in `refinement::direct`): on this
/// tiny scene's small motions it lands a little further off than the rasterizer alone
/// (measured 0.40 -> 0.202, against 0.192), so the bound is a third of the error removed.
#[test]
fn direct_tracking_recovers_cameras_that_did_not_move() {
    tracking_recovers_cameras_that_did_not_move(PoseTracking::Direct, 0.67);
}

/// The network's miss of a moving animal: the oracle's reconstruction with every dynamic
/// Gaussian put into the static set and every dynamic probability zeroed. The split update
/// `to_dynamic` must give dynamic Gaussians back, most of them on the moving animals (their
/// centres projected into their own frame inside the true dynamic mask grown by 2 px), and
/// none with `off`.
#[test]
fn pixels_the_static_scene_cannot_explain_become_dynamic() {
    use nemosplat_data::MaskKind;
    use nemosplat_pipeline::refinement::SplitUpdate;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("gt");
    let cfg = SynthConfig {
        frames: 16,
        width: 96,
        height: 72,
        seed: 5,
        heldout_every: 0,
        ..SynthConfig::new(Preset::Coral)
    };
    synthesise(&cfg, &dir, Overwrite::Refuse, |_, _| {}).unwrap();
    let gt = Sequence::open(&dir).unwrap();
    let recorded: Vec<Vec<f32>> = (0..gt.len())
        .map(|i| gt.rgb(Layer::Images, i).unwrap().data)
        .collect();
    let mut start = oracle(&gt);
    let mut s = start.scene.static_set().clone();
    for d in start.scene.dynamic.iter_mut() {
        s.extend(d).unwrap();
        *d = d.select(&[]);
    }
    start.scene.set_static(s);
    for f in start.frames.iter_mut() {
        let mut m = f.maps.load(96, 72).unwrap();
        m.dynamic_prob.iter_mut().for_each(|p| *p = 0.0);
        f.maps = nemosplat_pipeline::outputs::MapsStore::Memory(Box::new(m));
    }
    let run = |split: SplitUpdate| {
        let cfg = RefineConfig {
            steps: 1,
            split,
            track: PoseTracking::Off,
            ..RefineConfig::default()
        };
        let mut rec = start.clone();
        let report = refine(&mut rec, &recorded, None, &cfg, |_, _, _| {}).unwrap();
        (rec, report)
    };
    let (_, off) = run(SplitUpdate::Off);
    assert_eq!(off.made_dynamic, 0, "off makes nothing dynamic");
    let (rec, report) = run(SplitUpdate::ToDynamic);
    let (mut on_animal, mut total) = (0usize, 0usize);
    for (i, d) in rec.scene.dynamic.iter().enumerate() {
        let truth = gt.mask(MaskKind::Dynamic, i).unwrap().unwrap();
        let grown = nemosplat_pipeline::oracle::dilate(&truth, 96, 72, 2);
        let cam = &rec.scene.frames[i].camera;
        let v = &cam.cam_from_world;
        for g in 0..d.len() {
            let x = &d.means[3 * g..3 * g + 3];
            let c = [0, 1, 2].map(|a| v[a][0] * x[0] + v[a][1] * x[1] + v[a][2] * x[2] + v[a][3]);
            let (u, w) = (cam.fx * c[0] / c[2] + cam.cx, cam.fy * c[1] / c[2] + cam.cy);
            total += 1;
            if c[2] > 0.0 && u >= 0.0 && w >= 0.0 && u < 96.0 && w < 72.0 {
                on_animal += usize::from(grown[w as usize * 96 + u as usize]);
            }
        }
    }
    eprintln!(
        "made dynamic: {} ({} in the sets), {on_animal} on the animals",
        report.made_dynamic, total
    );
    assert_eq!(total, report.made_dynamic, "the sets hold what was made");
    assert!(
        report.made_dynamic >= 20,
        "too few made dynamic: {}",
        report.made_dynamic
    );
    assert!(
        on_animal * 10 >= total * 6,
        "{on_animal} of {total} made-dynamic Gaussians on the moving animals"
    );
}
