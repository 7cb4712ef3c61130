//! Invariance tests of the tile rasterizer: determinism (also across thread counts), culled
//! Gaussians change nothing, an empty scene gives the background, the tile size changes no pixel,
//! and the tile rasterizer agrees with the plain per-pixel reference implementation.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

mod common;
use common::scenes::*;
use nemosplat_splat::reference::{render_reference, render_reference_backward};
use nemosplat_splat::{
    render, render_backward, Camera, Cotangents, Gaussians, Gradients, RasterizeMode, Render,
    RenderSettings,
};

fn settings(mode: RasterizeMode) -> RenderSettings<f32> {
    RenderSettings {
        mode,
        background: [0.1, 0.3, 0.6],
        ..Default::default()
    }
}

/// Fixed cotangents (rgb, alpha, depth) for an image of `n` pixels.
fn cots(n: usize) -> [Vec<f32>; 3] {
    [cotangents(5, 3 * n), cotangents(6, n), cotangents(7, n)]
}

fn as_cot(c: &[Vec<f32>; 3]) -> Cotangents<'_, f32> {
    Cotangents {
        rgb: Some(&c[0]),
        alpha: Some(&c[1]),
        depth: Some(&c[2]),
        depth_expected: None,
    }
}

fn fwd_bwd(
    g: &Gaussians<f32>,
    cam: &Camera<f32>,
    s: &RenderSettings<f32>,
) -> (Render<f32>, Gradients<f32>) {
    let r = render(g, cam, s).expect("render");
    let c = cots(cam.width * cam.height);
    let gr = render_backward(g, cam, s, &r, &as_cot(&c)).expect("backward");
    (r, gr)
}

fn assert_same_images(a: &Render<f32>, b: &Render<f32>, what: &str) {
    assert!(a.rgb == b.rgb, "{what}: rgb differs");
    assert!(a.alpha == b.alpha, "{what}: alpha differs");
    assert!(a.depth == b.depth, "{what}: depth differs");
    assert!(a.n_contrib == b.n_contrib, "{what}: n_contrib differs");
}

fn assert_same_grads(a: &Gradients<f32>, b: &Gradients<f32>, n: usize, what: &str) {
    assert!(
        a.means[..3 * n] == b.means[..3 * n],
        "{what}: grad means differ"
    );
    assert!(
        a.quats_wxyz[..4 * n] == b.quats_wxyz[..4 * n],
        "{what}: grad quats differ"
    );
    assert!(
        a.log_scales[..3 * n] == b.log_scales[..3 * n],
        "{what}: grad scales differ"
    );
    assert!(
        a.opacity_logits[..n] == b.opacity_logits[..n],
        "{what}: grad opacities differ"
    );
    let k = a.sh.len() / a.opacity_logits.len().max(1);
    assert!(a.sh[..k * n] == b.sh[..k * n], "{what}: grad sh differ");
    assert!(
        a.background == b.background,
        "{what}: grad background differs"
    );
    assert!(
        a.cam_from_world == b.cam_from_world,
        "{what}: grad pose differs"
    );
}

#[test]
fn rerender_is_bit_identical_for_1_and_2_threads() {
    let g = random_scene::<f32>(11, 3000, 3);
    let cam = tilted_camera::<f32>(160, 120);
    let s = settings(RasterizeMode::Classic);
    let (r0, g0) = fwd_bwd(&g, &cam, &s);
    let (r1, g1) = fwd_bwd(&g, &cam, &s);
    assert_same_images(&r0, &r1, "re-render");
    assert_same_grads(&g0, &g1, g.len(), "re-render");
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        let (rt, gt) = pool.install(|| fwd_bwd(&g, &cam, &s));
        assert_same_images(&r0, &rt, &format!("{threads} threads"));
        assert_same_grads(&g0, &gt, g.len(), &format!("{threads} threads"));
    }
}

/// Appends one Gaussian of each culling reason.
fn culled_extras(degree: usize) -> Gaussians<f32> {
    let k = nemosplat_splat::num_sh_coeffs(degree);
    let mut g = Gaussians::empty(degree);
    let cases: [([f32; 3], f32, f32); 5] = [
        ([0.0, 0.0, -3.0], -2.3, 2.0),  // behind the camera
        ([0.0, 0.0, 0.005], -2.3, 2.0), // before the near plane
        ([0.0, 0.0, 2e10], 5.0, 2.0),   // beyond the far plane
        ([0.0, 0.0, 3.0], -2.3, -7.0),  // opacity < 1/255
        ([40.0, 0.0, 3.0], -2.3, 2.0),  // off-screen
    ];
    for (m, ls, lo) in cases {
        g.means.extend(m);
        g.quats_wxyz.extend([1.0, 0.1, 0.0, 0.0]);
        g.log_scales.extend([ls; 3]);
        g.opacity_logits.push(lo);
        g.sh.extend(std::iter::repeat_n(0.7, 3 * k));
    }
    g
}

#[test]
fn every_simd_level_gives_the_same_bits() {
    use nemosplat_splat::simd::{force_level, Level};
    let g = random_scene::<f32>(14, 2000, 3);
    let cam = tilted_camera::<f32>(100, 77);
    let s = settings(RasterizeMode::Antialiased);
    let (r0, g0) = fwd_bwd(&g, &cam, &s);
    for level in [Level::Portable, Level::Avx2, Level::Avx512] {
        force_level(Some(level));
        let (r, gr) = fwd_bwd(&g, &cam, &s);
        force_level(None);
        assert_same_images(&r0, &r, &format!("{level:?}"));
        assert_same_grads(&g0, &gr, g.len(), &format!("{level:?}"));
    }
}

#[test]
fn layers_render_as_their_union() {
    use nemosplat_splat::{project, render_layers, render_projected};
    let a = random_scene::<f32>(21, 700, 3);
    let b = random_scene::<f32>(22, 300, 3);
    let mut union = a.clone();
    union.extend(&b).expect("extend");
    let cam = tilted_camera::<f32>(90, 70);
    for mode in [RasterizeMode::Classic, RasterizeMode::Antialiased] {
        let s = settings(mode);
        let (whole, g_whole) = fwd_bwd(&union, &cam, &s);
        let layered = render_layers(&[&a, &b], &cam, &s).expect("layers");
        assert_same_images(&whole, &layered, "render_layers");
        assert!(
            whole.depth_median == layered.depth_median,
            "render_layers: median depth differs"
        );
        // The layered forward serves the backward of the union.
        let c = cots(cam.width * cam.height);
        let g_layered = render_backward(&union, &cam, &s, &layered, &as_cot(&c)).expect("backward");
        assert_same_grads(
            &g_whole,
            &g_layered,
            union.len(),
            "backward of render_layers",
        );
        let mut p = project(&a, &cam, &s).expect("project");
        p.extend(project(&b, &cam, &s).expect("project"));
        let pre = render_projected(p, &cam, &s).expect("projected");
        assert_same_images(&whole, &pre, "render_projected");
    }
}

#[test]
fn overlay_renders_as_the_union() {
    use nemosplat_splat::{project, render_layers, render_with_overlay};
    let base = random_scene::<f32>(31, 1500, 3);
    // A small cluster (a few tiles), a set spread over the frame, one culled set, none.
    let mut cluster = random_scene::<f32>(32, 40, 3);
    for m in cluster.means.chunks_exact_mut(3) {
        m[0] = 0.3 + 0.05 * m[0];
        m[1] = -0.2 + 0.05 * m[1];
        m[2] = 3.0 + 0.1 * m[2];
    }
    let extras = [
        cluster,
        random_scene::<f32>(33, 300, 3),
        culled_extras(3),
        Gaussians::empty(3),
    ];
    let cam = tilted_camera::<f32>(120, 90);
    for mode in [RasterizeMode::Classic, RasterizeMode::Antialiased] {
        let s = settings(mode);
        for (k, extra) in extras.iter().enumerate() {
            let whole = render_layers(&[&base, extra], &cam, &s).expect("layers");
            let (b, union) = render_with_overlay(
                project(&base, &cam, &s).expect("project"),
                &project(extra, &cam, &s).expect("project"),
                &cam,
                &s,
            )
            .expect("overlay");
            let alone = render(&base, &cam, &s).expect("render");
            assert_same_images(&alone, &b, &format!("overlay base, extra {k}"));
            let what = format!("overlay union, extra {k}, {mode:?}");
            assert!(whole.rgb == union.rgb, "{what}: rgb differs");
            assert!(whole.alpha == union.alpha, "{what}: alpha differs");
            assert!(whole.depth == union.depth, "{what}: depth differs");
            assert!(
                whole.depth_expected == union.depth_expected,
                "{what}: expected depth differs"
            );
            assert!(
                whole.depth_median == union.depth_median,
                "{what}: median depth differs"
            );
            assert!(
                whole.n_contrib == union.n_contrib,
                "{what}: n_contrib differs"
            );
        }
    }
}

#[test]
fn culled_gaussians_change_nothing() {
    for mode in [RasterizeMode::Classic, RasterizeMode::Antialiased] {
        let g = random_scene::<f32>(12, 500, 2);
        let cam = Camera::looking_forward(96, 72, 80.0f32);
        let s = settings(mode);
        let (r0, g0) = fwd_bwd(&g, &cam, &s);
        let mut g2 = g.clone();
        g2.extend(&culled_extras(2)).expect("extend");
        let (r1, g1) = fwd_bwd(&g2, &cam, &s);
        assert!(
            r1.projected[g.len()..].iter().all(|p| !p.visible()),
            "extras must all be culled"
        );
        assert_same_images(&r0, &r1, "with culled extras");
        assert_same_grads(&g0, &g1, g.len(), "with culled extras");
        assert!(
            g1.means[3 * g.len()..].iter().all(|&v| v == 0.0),
            "culled Gaussians get zero gradient"
        );
        assert!(
            g1.sh[g0.sh.len()..].iter().all(|&v| v == 0.0),
            "culled Gaussians get zero SH gradient"
        );
    }
}

#[test]
fn empty_scene_gives_the_background() {
    let cam = Camera::looking_forward(37, 23, 30.0f32);
    let s = settings(RasterizeMode::Classic);
    for g in [Gaussians::<f32>::empty(0), culled_extras(1)] {
        let r = render(&g, &cam, &s).expect("render");
        for p in 0..37 * 23 {
            assert!(
                r.rgb[3 * p..3 * p + 3] == s.background,
                "pixel {p} is not the background"
            );
        }
        assert!(r.alpha.iter().all(|&a| a == 0.0), "alpha must be 0");
        assert!(r.depth.iter().all(|&d| d == 0.0), "depth must be 0");
        assert!(
            r.depth_expected.iter().all(|&d| d == 0.0),
            "expected depth must be 0"
        );
    }
}

#[test]
fn tile_size_changes_no_pixel() {
    let g = random_scene::<f32>(13, 2000, 1);
    let cam = tilted_camera::<f32>(150, 101);
    let mut s = settings(RasterizeMode::Antialiased);
    let (r16, g16) = fwd_bwd(&g, &cam, &s);
    for ts in [1, 5, 8, 32, 64] {
        s.tile_size = ts;
        let (r, gr) = fwd_bwd(&g, &cam, &s);
        assert_same_images(&r16, &r, &format!("tile size {ts}"));
        // Gradients are summed over tiles in another grouping: equal up to rounding.
        let m = g16.means.iter().fold(0f32, |a, v| a.max(v.abs()));
        for (a, b) in gr.means.iter().zip(&g16.means) {
            assert!(
                (a - b).abs() <= 1e-4 * m,
                "tile size {ts}: grad means {a} vs {b}"
            );
        }
    }
}

#[test]
fn tile_rasterizer_matches_the_reference() {
    for (seed, degree, mode) in [
        (21, 0, RasterizeMode::Classic),
        (22, 3, RasterizeMode::Antialiased),
        (23, 4, RasterizeMode::Classic),
    ] {
        // Dense enough that many pixels hit the transmittance stop.
        let mut g = random_scene::<f32>(seed, 1500, degree);
        for v in g.opacity_logits.iter_mut() {
            *v += 2.0;
        }
        let cam = tilted_camera::<f32>(80, 60);
        let s = settings(mode);
        let (r, gr) = fwd_bwd(&g, &cam, &s);
        let rr = render_reference(&g, &cam, &s).expect("reference");
        assert!(
            r.n_contrib == rr.n_contrib,
            "seed {seed}: n_contrib differs from the reference"
        );
        for (name, a, b) in [
            ("rgb", &r.rgb, &rr.rgb),
            ("alpha", &r.alpha, &rr.alpha),
            ("depth", &r.depth, &rr.depth),
            ("depth_median", &r.depth_median, &rr.depth_median),
        ] {
            for (x, y) in a.iter().zip(b.iter()) {
                assert!(
                    (x - y).abs() <= 1e-6 * y.abs().max(1.0),
                    "seed {seed}: {name} {x} vs reference {y}"
                );
            }
        }
        // The median depth is one Gaussian's depth, found exactly where the alpha passes 1/2.
        for (p, (&a, &m)) in r.alpha.iter().zip(&r.depth_median).enumerate() {
            assert!(
                (a > 0.5) == (m > 0.0),
                "seed {seed}: pixel {p} alpha {a} but median depth {m}"
            );
        }
        let c = cots(cam.width * cam.height);
        let gref =
            render_reference_backward(&g, &cam, &s, &r, &as_cot(&c)).expect("reference backward");
        for (name, a, b) in [
            ("means", &gr.means, &gref.means),
            ("quats", &gr.quats_wxyz, &gref.quats_wxyz),
            ("log_scales", &gr.log_scales, &gref.log_scales),
            ("opacity", &gr.opacity_logits, &gref.opacity_logits),
            ("sh", &gr.sh, &gref.sh),
        ] {
            let m = b.iter().fold(0f32, |acc, v| acc.max(v.abs()));
            for (i, (x, y)) in a.iter().zip(b.iter()).enumerate() {
                assert!(
                    (x - y).abs() <= 2e-3 * y.abs() + 2e-4 * m,
                    "seed {seed}: grad {name}[{i}] {x} vs reference {y} (max {m})"
                );
            }
        }
        let tpix = r.transmittance().iter().filter(|&&t| t < 1e-3).count();
        assert!(
            tpix > 0 || seed != 21,
            "seed {seed}: expected some pixels near the T stop"
        );
    }
}

#[test]
fn composite_weights_reproduce_the_render() {
    for (seed, degree, mode) in [
        (31, 0, RasterizeMode::Classic),
        (32, 2, RasterizeMode::Antialiased),
    ] {
        let mut g = random_scene::<f32>(seed, 1500, degree);
        for v in g.opacity_logits.iter_mut() {
            *v += 2.0;
        }
        let cam = tilted_camera::<f32>(80, 60);
        let s = settings(mode);
        let r = render(&g, &cam, &s).expect("render");
        let cw = r.composite_weights();
        let n = cam.width * cam.height;
        assert_eq!(cw.offsets.len(), n + 1, "seed {seed}: offsets");
        let tf = r.transmittance();
        for p in 0..n {
            let (a, b) = (cw.offsets[p], cw.offsets[p + 1]);
            assert_eq!(
                (b - a) as u32,
                r.n_contrib[p],
                "seed {seed}: pixel {p} contributors"
            );
            let mut rgb = [0f32; 3];
            let mut alpha = 0f32;
            for k in a..b {
                let col = r.projected[cw.ids[k] as usize].color;
                for c in 0..3 {
                    rgb[c] += cw.weights[k] * col[c];
                }
                alpha += cw.weights[k];
            }
            for c in 0..3 {
                let want = r.rgb[3 * p + c];
                let got = rgb[c] + tf[p] * s.background[c];
                assert!(
                    (got - want).abs() <= 1e-5,
                    "seed {seed}: pixel {p} channel {c}: {got} from the weights vs {want}"
                );
            }
            assert!(
                (alpha - r.alpha[p]).abs() <= 1e-5,
                "seed {seed}: pixel {p} alpha {alpha} vs {}",
                r.alpha[p]
            );
        }
        // The weights are the transpose the backward pass applies to the colour cotangent:
        // d/d(sh_0) = SH_C0 * sum_p cot_p w_p (degree 0, where colour = SH_C0 sh_0 + 0.5 > 0).
        if degree == 0 {
            let cot = cotangents(9, 3 * n);
            let gr = render_backward(
                &g,
                &cam,
                &s,
                &r,
                &Cotangents {
                    rgb: Some(&cot),
                    ..Default::default()
                },
            )
            .expect("backward");
            let mut want = vec![0f64; 3 * g.len()];
            for p in 0..n {
                for k in cw.offsets[p]..cw.offsets[p + 1] {
                    let gi = cw.ids[k] as usize;
                    for c in 0..3 {
                        if r.projected[gi].color[c] > 0.0 {
                            want[3 * gi + c] += f64::from(cw.weights[k] * cot[3 * p + c])
                                * nemosplat_splat::sh::SH_C0;
                        }
                    }
                }
            }
            let m = want.iter().fold(0f64, |a, v| a.max(v.abs()));
            for (i, (&x, &y)) in gr.sh.iter().zip(&want).enumerate() {
                assert!(
                    (f64::from(x) - y).abs() <= 1e-4 * m,
                    "seed {seed}: sh grad {i}: backward {x} vs weights {y}"
                );
            }
        }
    }
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let cam = Camera::looking_forward(16, 16, 10.0f32);
    let s = settings(RasterizeMode::Classic);
    let mut g = random_scene::<f32>(1, 4, 1);
    g.means.pop();
    let e = render(&g, &cam, &s).expect_err("short means");
    assert!(e.to_string().contains("means"), "{e}");
    let mut g = random_scene::<f32>(1, 4, 1);
    g.opacity_logits[2] = f32::NAN;
    let e = render(&g, &cam, &s).expect_err("nan");
    assert!(e.to_string().contains("opacity_logits"), "{e}");
    let mut c2 = cam.clone();
    c2.fx = -1.0;
    assert!(
        render(&random_scene::<f32>(1, 4, 1), &c2, &s).is_err(),
        "negative focal must fail"
    );
    let mut c3 = cam.clone();
    c3.cam_from_world = [[0.0; 4]; 4];
    assert!(
        render(&random_scene::<f32>(1, 4, 1), &c3, &s).is_err(),
        "singular pose must fail"
    );
}
