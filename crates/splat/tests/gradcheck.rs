//! Finite-difference checks of every gradient in float64: means, quaternions, log-scales, opacity
//! logits, SH (degrees 0 to 4), background, the 16 entries of `cam_from_world` and the left
//! perturbation xi, for both rasterize modes and all four image outputs. Central differences with
//! a step of 1e-8: larger steps cross the discrete alpha/T thresholds (fixture README).
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

mod common;
use common::scenes::*;
use nemosplat_splat::{
    render, render_backward, Camera, Cotangents, Gaussians, RasterizeMode, RenderSettings,
};

const H: f64 = 1e-8;

struct Cots {
    rgb: Vec<f64>,
    alpha: Vec<f64>,
    depth: Vec<f64>,
    ed: Vec<f64>,
}

fn loss(g: &Gaussians<f64>, cam: &Camera<f64>, s: &RenderSettings<f64>, c: &Cots) -> f64 {
    let r = render(g, cam, s).expect("render");
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    dot(&r.rgb, &c.rgb)
        + dot(&r.alpha, &c.alpha)
        + dot(&r.depth, &c.depth)
        + dot(&r.depth_expected, &c.ed)
}

fn compare(what: &str, fd: &[f64], an: &[f64]) {
    let m = an.iter().fold(0f64, |a, v| a.max(v.abs()));
    for i in 0..fd.len() {
        let tol = 1e-4 * an[i].abs() + 1e-5 * m + 1e-6;
        assert!(
            (fd[i] - an[i]).abs() <= tol,
            "{what}[{i}]: finite difference {} vs analytic {} (tol {tol:.2e})",
            fd[i],
            an[i]
        );
    }
}

fn check_scene(seed: u64, degree: usize, mode: RasterizeMode) {
    let (w, h) = (28, 22);
    let g = random_scene::<f64>(seed, 10, degree);
    let cam = tilted_camera::<f64>(w, h);
    let s = RenderSettings {
        mode,
        background: [0.2, 0.5, 0.7],
        ..Default::default()
    };
    let n = w * h;
    let c = Cots {
        rgb: cotangents(seed + 1, 3 * n),
        alpha: cotangents(seed + 2, n),
        depth: cotangents::<f64>(seed + 3, n)
            .iter()
            .map(|v| v * 0.1)
            .collect(),
        ed: cotangents::<f64>(seed + 4, n)
            .iter()
            .map(|v| v * 0.1)
            .collect(),
    };
    let fwd = render(&g, &cam, &s).expect("render");
    assert!(
        fwd.num_visible() >= 8,
        "scene {seed}: too few visible Gaussians"
    );
    let cot = Cotangents {
        rgb: Some(&c.rgb),
        alpha: Some(&c.alpha),
        depth: Some(&c.depth),
        depth_expected: Some(&c.ed),
    };
    let an = render_backward(&g, &cam, &s, &fwd, &cot).expect("backward");
    let tag = format!("seed {seed} deg {degree} {mode}");

    type Field = fn(&mut Gaussians<f64>) -> &mut Vec<f64>;
    let fields: [(&str, Field, &Vec<f64>); 5] = [
        ("means", |g| &mut g.means, &an.means),
        ("quats_wxyz", |g| &mut g.quats_wxyz, &an.quats_wxyz),
        ("log_scales", |g| &mut g.log_scales, &an.log_scales),
        (
            "opacity_logits",
            |g| &mut g.opacity_logits,
            &an.opacity_logits,
        ),
        ("sh", |g| &mut g.sh, &an.sh),
    ];
    for (name, field, grad) in fields {
        let len = field(&mut g.clone()).len();
        let fd: Vec<f64> = (0..len)
            .map(|i| {
                let mut gp = g.clone();
                field(&mut gp)[i] += H;
                let mut gm = g.clone();
                field(&mut gm)[i] -= H;
                (loss(&gp, &cam, &s, &c) - loss(&gm, &cam, &s, &c)) / (2.0 * H)
            })
            .collect();
        compare(&format!("{tag} {name}"), &fd, grad);
    }
    let fd_bg: Vec<f64> = (0..3)
        .map(|k| {
            let (mut sp, mut sm) = (s.clone(), s.clone());
            sp.background[k] += H;
            sm.background[k] -= H;
            (loss(&g, &cam, &sp, &c) - loss(&g, &cam, &sm, &c)) / (2.0 * H)
        })
        .collect();
    compare(&format!("{tag} background"), &fd_bg, &an.background);
    let fd_v: Vec<f64> = (0..16)
        .map(|e| {
            let (mut cp, mut cm) = (cam.clone(), cam.clone());
            cp.cam_from_world[e / 4][e % 4] += H;
            cm.cam_from_world[e / 4][e % 4] -= H;
            (loss(&g, &cp, &s, &c) - loss(&g, &cm, &s, &c)) / (2.0 * H)
        })
        .collect();
    let an_v: Vec<f64> = an.cam_from_world.iter().flatten().copied().collect();
    compare(&format!("{tag} cam_from_world"), &fd_v, &an_v);
    // xi: V(xi) = (I + xi^) V.
    let fd_xi: Vec<f64> = (0..6)
        .map(|k| {
            let perturb = |sign: f64| {
                let mut xi = [0f64; 6];
                xi[k] = sign * H;
                let [tx, ty, tz, wx, wy, wz] = xi;
                let hat = [
                    [1.0, -wz, wy, tx],
                    [wz, 1.0, -wx, ty],
                    [-wy, wx, 1.0, tz],
                    [0.0, 0.0, 0.0, 1.0],
                ];
                let mut c2 = cam.clone();
                for i in 0..4 {
                    for j in 0..4 {
                        c2.cam_from_world[i][j] =
                            (0..4).map(|m| hat[i][m] * cam.cam_from_world[m][j]).sum();
                    }
                }
                loss(&g, &c2, &s, &c)
            };
            (perturb(1.0) - perturb(-1.0)) / (2.0 * H)
        })
        .collect();
    compare(&format!("{tag} xi_left"), &fd_xi, &an.xi_left);
}

#[test]
fn finite_differences_classic_every_sh_degree() {
    for degree in 0..=4 {
        check_scene(100 + degree as u64, degree, RasterizeMode::Classic);
    }
}

#[test]
fn finite_differences_antialiased() {
    for degree in [0, 2, 3] {
        check_scene(200 + degree as u64, degree, RasterizeMode::Antialiased);
    }
}
