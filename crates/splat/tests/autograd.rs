//! The candle adapter: gradients through candle autograd equal the direct backward, and a tiny
//! optimisation (Adam on every Gaussian parameter) fits Gaussians to a target image.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

mod common;
use candle_core::{Device, Tensor, Var};
use candle_nn::optim::{Optimizer, ParamsAdamW};
use common::scenes::*;
use nemosplat_splat::autograd::rasterize;
use nemosplat_splat::{render, render_backward, Camera, Cotangents, Gaussians, RenderSettings};

struct Vars {
    means: Var,
    quats: Var,
    log_scales: Var,
    opac: Var,
    sh: Var,
    bg: Var,
    pose: Var,
}

fn vars(g: &Gaussians<f32>, cam: &Camera<f32>, bg: [f32; 3]) -> Vars {
    let d = Device::Cpu;
    let n = g.len();
    let k = g.num_coeffs();
    let v = |data: &[f32], shape: &[usize]| {
        Var::from_tensor(&Tensor::from_slice(data, shape, &d).expect("tensor")).expect("var")
    };
    let pose: Vec<f32> = cam.cam_from_world.iter().flatten().copied().collect();
    Vars {
        means: v(&g.means, &[n, 3]),
        quats: v(&g.quats_wxyz, &[n, 4]),
        log_scales: v(&g.log_scales, &[n, 3]),
        opac: v(&g.opacity_logits, &[n]),
        sh: v(&g.sh, &[n, k, 3]),
        bg: v(&bg, &[3]),
        pose: v(&pose, &[4, 4]),
    }
}

fn run(
    v: &Vars,
    cam: &Camera<f32>,
    s: &RenderSettings<f32>,
) -> nemosplat_splat::autograd::RenderedTensors {
    rasterize(
        v.means.as_tensor(),
        v.quats.as_tensor(),
        v.log_scales.as_tensor(),
        v.opac.as_tensor(),
        v.sh.as_tensor(),
        v.bg.as_tensor(),
        v.pose.as_tensor(),
        cam,
        s,
    )
    .expect("rasterize")
}

fn to_vec(t: &Tensor) -> Vec<f32> {
    t.flatten_all().expect("flat").to_vec1().expect("vec")
}

#[test]
fn candle_gradients_equal_the_direct_backward() {
    let g = random_scene::<f32>(31, 300, 2);
    let cam = tilted_camera::<f32>(64, 48);
    let s = RenderSettings {
        background: [0.2, 0.4, 0.1],
        ..Default::default()
    };
    let v = vars(&g, &cam, s.background);
    let out = run(&v, &cam, &s);
    let n = 64 * 48;
    let cr = cotangents::<f32>(1, 3 * n);
    let ca = cotangents::<f32>(2, n);
    let cd = cotangents::<f32>(3, n);
    let d = Device::Cpu;
    let loss = (out
        .rgb
        .mul(&Tensor::from_slice(&cr, (48, 64, 3), &d).expect("t"))
        .expect("mul")
        .sum_all()
        .expect("s")
        + out
            .alpha
            .mul(&Tensor::from_slice(&ca, (48, 64), &d).expect("t"))
            .expect("mul")
            .sum_all()
            .expect("s"))
    .expect("add")
    .add(
        &out.depth
            .mul(&Tensor::from_slice(&cd, (48, 64), &d).expect("t"))
            .expect("mul")
            .sum_all()
            .expect("s"),
    )
    .expect("add");
    let grads = loss.backward().expect("backward");
    let direct_fwd = render(&g, &cam, &s).expect("render");
    assert_eq!(to_vec(&out.rgb), direct_fwd.rgb, "forward through candle");
    let cot = Cotangents {
        rgb: Some(&cr),
        alpha: Some(&ca),
        depth: Some(&cd),
        depth_expected: None,
    };
    let direct = render_backward(&g, &cam, &s, &direct_fwd, &cot).expect("backward");
    let pose: Vec<f32> = direct.cam_from_world.iter().flatten().copied().collect();
    for (name, var, want) in [
        ("means", &v.means, &direct.means),
        ("quats", &v.quats, &direct.quats_wxyz),
        ("log_scales", &v.log_scales, &direct.log_scales),
        ("opacity", &v.opac, &direct.opacity_logits),
        ("sh", &v.sh, &direct.sh),
        ("background", &v.bg, &direct.background.to_vec()),
        ("pose", &v.pose, &pose),
    ] {
        let got = to_vec(
            grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("no gradient for {name}")),
        );
        assert_eq!(
            &got, want,
            "{name}: candle gradient differs from the direct backward"
        );
    }
}

#[test]
fn fitting_gaussians_to_a_target_lowers_the_loss_a_hundredfold() {
    let cam = Camera::looking_forward(48, 36, 45.0f32);
    let s = RenderSettings::<f32>::default();
    let target_g = random_scene::<f32>(50, 60, 1);
    let target = render(&target_g, &cam, &s).expect("target");
    let target_rgb = Tensor::from_slice(&target.rgb, (36, 48, 3), &Device::Cpu).expect("t");
    // Start from a perturbed, grey copy.
    let mut init = target_g.clone();
    let mut rng = 0x9e3779b9u32;
    let mut jitter = || {
        rng ^= rng << 13;
        rng ^= rng >> 17;
        rng ^= rng << 5;
        (rng as f32 / u32::MAX as f32) - 0.5
    };
    for m in init.means.iter_mut() {
        *m += 0.15 * jitter();
    }
    for v in init.sh.iter_mut() {
        *v = 0.2 * jitter();
    }
    for l in init.log_scales.iter_mut() {
        *l += 0.3 * jitter();
    }
    let v = vars(&init, &cam, [0.0; 3]);
    let params = vec![
        v.means.clone(),
        v.quats.clone(),
        v.log_scales.clone(),
        v.opac.clone(),
        v.sh.clone(),
    ];
    let mut opt = candle_nn::AdamW::new(
        params,
        ParamsAdamW {
            lr: 0.02,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .expect("adam");
    let mut first = None;
    let mut last = 0.0;
    for _ in 0..150 {
        let out = run(&v, &cam, &s);
        let loss = out
            .rgb
            .sub(&target_rgb)
            .expect("sub")
            .sqr()
            .expect("sqr")
            .mean_all()
            .expect("mean");
        let l: f32 = loss.to_scalar().expect("scalar");
        first.get_or_insert(l);
        last = l;
        opt.backward_step(&loss).expect("step");
    }
    let first = first.expect("ran");
    eprintln!("fit: MSE {first:.5} -> {last:.5} ({:.1}x)", first / last);
    assert!(
        last * 100.0 < first,
        "loss fell only from {first} to {last}"
    );
}
