//! Parity of the rasterizer against every gsplat 1.5.3 case in `$NEMOSPLAT_FIXTURES/raster/`:
//! forward outputs, intermediates, culling decisions and every gradient, in float32 (tolerances of
//! the fixture README) and float64 (much tighter: same decisions, same formulas).
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

mod common;
use common::*;
use nemosplat_splat::{render, render_backward, Cotangents, Real, Render};

fn f64v<T: Real>(v: &[T]) -> Vec<f64> {
    v.iter().map(|x| x.f64()).collect()
}

struct Port {
    rgb: Vec<f64>,
    alpha: Vec<f64>,
    depth: Vec<f64>,
    depth_expected: Vec<f64>,
    n_contrib: Vec<i32>,
    means2d: Vec<f64>,
    depths: Vec<f64>,
    conics: Vec<f64>,
    colors: Vec<f64>,
    opac_eff: Vec<f64>,
    comps: Vec<f64>,
    radii: Vec<i32>,
    visible: Vec<i32>,
    cull: Vec<i32>,
    grads: Vec<(&'static str, Vec<f64>)>,
    xi: Vec<f64>,
}

fn run<T: Real>(case: &RasterCase) -> Port {
    let g = case.gaussians.cast::<T>();
    let cam = case.camera.cast::<T>();
    let s = nemosplat_splat::RenderSettings {
        mode: case.settings.mode,
        background: case.settings.background.map(|v| T::c(v as f64)),
        eps2d: T::c(case.settings.eps2d as f64),
        radius_clip: T::c(case.settings.radius_clip as f64),
        tile_size: 16,
    };
    let r: Render<T> = render(&g, &cam, &s).expect("render");
    let c = |k: &str| {
        case.arr(k)
            .data
            .iter()
            .map(|&v| T::c(v))
            .collect::<Vec<T>>()
    };
    let (cr, ca, cd) = (c("cot_rgb"), c("cot_alpha"), c("cot_depth"));
    let cot = Cotangents {
        rgb: Some(&cr),
        alpha: Some(&ca),
        depth: Some(&cd),
        depth_expected: None,
    };
    let gr = render_backward(&g, &cam, &s, &r, &cot).expect("backward");
    let p = &r.projected;
    let flat = |f: &dyn Fn(&nemosplat_splat::Projected<T>) -> Vec<f64>| {
        p.iter().flat_map(f).collect::<Vec<f64>>()
    };
    let scr = &gr.screen;
    let grads = vec![
        ("grad_means", f64v(&gr.means)),
        ("grad_quats_wxyz", f64v(&gr.quats_wxyz)),
        ("grad_log_scales", f64v(&gr.log_scales)),
        ("grad_opacity_logits", f64v(&gr.opacity_logits)),
        ("grad_sh", f64v(&gr.sh)),
        ("grad_background", f64v(&gr.background)),
        (
            "grad_viewmat_cam_from_world",
            gr.cam_from_world
                .iter()
                .flatten()
                .map(|v| v.f64())
                .collect(),
        ),
        (
            "grad_means2d",
            scr.iter().flat_map(|s| s.mean2d.map(|v| v.f64())).collect(),
        ),
        (
            "grad_conics",
            scr.iter().flat_map(|s| s.conic.map(|v| v.f64())).collect(),
        ),
        (
            "grad_gaussian_depths",
            scr.iter().map(|s| s.depth.f64()).collect(),
        ),
        (
            "grad_colors",
            scr.iter().flat_map(|s| s.color.map(|v| v.f64())).collect(),
        ),
        (
            "grad_opacities_eff",
            scr.iter().map(|s| s.opacity_eff.f64()).collect(),
        ),
    ];
    Port {
        rgb: f64v(&r.rgb),
        alpha: f64v(&r.alpha),
        depth: f64v(&r.depth),
        depth_expected: f64v(&r.depth_expected),
        n_contrib: r.n_contrib.iter().map(|&v| v as i32).collect(),
        means2d: flat(&|q| q.mean2d.map(|v| v.f64()).to_vec()),
        depths: flat(&|q| vec![q.depth.f64()]),
        conics: flat(&|q| q.conic.map(|v| v.f64()).to_vec()),
        colors: flat(&|q| q.color.map(|v| v.f64()).to_vec()),
        opac_eff: flat(&|q| vec![q.opacity_eff.f64()]),
        comps: flat(&|q| vec![q.compensation.f64()]),
        radii: p.iter().flat_map(|q| q.radii).collect(),
        visible: p.iter().map(|q| q.visible() as i32).collect(),
        cull: p.iter().map(|q| q.cull as i32).collect(),
        grads,
        xi: gr.xi_left.iter().map(|v| v.f64()).collect(),
    }
}

/// Tolerances: `scale` = 1 for the float32 port (fixture README), much smaller for float64.
fn check(case: &RasterCase, port: &Port, scale: f64, label: &str) {
    let name = format!("{}[{label}]", case.name);
    let refa = |k: &str| case.arr(&format!("{k}_f64")).data.clone();
    // Exact integer decisions.
    assert_eq!(port.visible, case.arr("visible").i32(), "{name}: visible");
    assert_eq!(
        port.cull,
        case.arr("cull_reason").i32(),
        "{name}: cull_reason"
    );
    assert_eq!(port.radii, case.arr("radii").i32(), "{name}: radii");
    assert_eq!(
        port.n_contrib,
        case.arr("n_contrib").i32(),
        "{name}: n_contrib"
    );
    // Forward images.
    let (d, _) = max_diff(&port.rgb, &refa("rgb"), None);
    assert!(d <= 1e-5 * scale, "{name}: rgb max |diff| {d:.3e}");
    let (d, _) = max_diff(&port.alpha, &refa("alpha"), None);
    assert!(d <= 1e-5 * scale, "{name}: alpha max |diff| {d:.3e}");
    let (d, m) = max_diff(&port.depth, &refa("depth"), None);
    assert!(
        d <= 1e-5 * scale * m.max(1.0),
        "{name}: depth max |diff| {d:.3e}"
    );
    let (d, m) = max_diff(&port.depth_expected, &refa("depth_expected"), None);
    assert!(
        d <= 2e-5 * scale * m.max(1.0),
        "{name}: depth_expected max |diff| {d:.3e}"
    );
    // Intermediates, visible only.
    let vis: Vec<bool> = port.visible.iter().map(|&v| v == 1).collect();
    let rep = |k: usize| {
        vis.iter()
            .flat_map(|&v| std::iter::repeat_n(v, k))
            .collect::<Vec<bool>>()
    };
    let (d, _) = max_diff(&port.means2d, &refa("means2d"), Some(&rep(2)));
    assert!(d <= 1e-4 * scale, "{name}: means2d {d:.3e}");
    let (d, _) = max_diff(&port.depths, &refa("gaussian_depths"), Some(&vis));
    assert!(d <= 1e-5 * scale, "{name}: gaussian_depths {d:.3e}");
    let (d, m) = max_diff(&port.conics, &refa("conics"), Some(&rep(3)));
    assert!(
        d <= 1e-4 * scale * m,
        "{name}: conics {d:.3e} of max {m:.3e}"
    );
    let (d, _) = max_diff(&port.colors, &refa("colors"), Some(&rep(3)));
    assert!(d <= 1e-5 * scale, "{name}: colors {d:.3e}");
    let (d, _) = max_diff(&port.opac_eff, &refa("opacities_eff"), Some(&vis));
    assert!(d <= 1e-5 * scale, "{name}: opacities_eff {d:.3e}");
    if case.t.contains_key("compensations_f64") {
        let (d, _) = max_diff(&port.comps, &refa("compensations"), Some(&vis));
        assert!(d <= 1e-5 * scale, "{name}: compensations {d:.3e}");
    }
    // Every gradient.
    for (k, v) in &port.grads {
        grad_close(k, &name, v, &refa(k), 1e-3 * scale, 1e-4 * scale);
    }
    let xr = refa("grad_xi_left");
    let (d, m) = max_diff(&port.xi, &xr, None);
    assert!(
        d <= 1e-4 * scale * m.max(1e-12),
        "{name}: grad_xi_left {d:.3e} of {m:.3e}"
    );
}

#[test]
fn raster_parity_every_fixture_case() {
    let cases = cases("raster");
    for base in &cases {
        let case = RasterCase::load(base);
        let p32 = run::<f32>(&case);
        check(&case, &p32, 1.0, "f32");
        let p64 = run::<f64>(&case);
        check(&case, &p64, 1e-3, "f64");
        eprintln!("raster parity ok: {}", case.name);
    }
    eprintln!("raster parity: {} cases", cases.len());
}
