//! Plain reference implementation of the compositing step: a per-pixel loop over every visible
//! Gaussian in global depth order, with no tiles, no boxes and no early skips, and a backward pass
//! that stores each pixel's contributors and runs the suffix recurrences without division.
//! It exists to check the tile rasterizer (the project's style rule 1: every fast kernel has a plain reference beside it); it is slow on purpose.

use crate::camera::Camera;
use crate::error::Result;
use crate::gaussians::Gaussians;
use crate::project::{project_all_reference, CamCtx, ParamKernel, ScreenGrad};
use crate::raster::{decide, sigma_of, vis_of, Splat2d, T_STOP};
use crate::render::{
    fold_cotangents, params_backward, Cotangents, Gradients, Images, Render, RenderSettings,
};
use crate::scalar::Real;

struct Contrib<T> {
    gi: usize,
    alpha: T,
    vis: T,
    dx: T,
    dy: T,
    t: T,
    clamped: bool,
}

fn sorted_visible<T: Real>(proj: &[crate::project::Projected<T>]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..proj.len()).filter(|&i| proj[i].visible()).collect();
    order.sort_by(|&i, &j| {
        proj[i]
            .depth
            .partial_cmp(&proj[j].depth)
            .unwrap_or(std::cmp::Ordering::Equal)
            .then(i.cmp(&j))
    });
    order
}

fn pixel_contribs<T: Real>(
    proj: &[crate::project::Projected<T>],
    order: &[usize],
    px: T,
    py: T,
) -> (Vec<Contrib<T>>, T) {
    let mut t = T::one();
    let mut list = Vec::new();
    for &gi in order {
        let p = &proj[gi];
        let dx = p.mean2d[0] - px;
        let dy = p.mean2d[1] - py;
        // Same expression as the tile kernels (including the exp) so decisions agree bit for bit;
        // no sigma cut-off here, every visible Gaussian is tested at every pixel.
        let s = Splat2d {
            a: p.conic[0],
            b: p.conic[1],
            c: p.conic[2],
            opac: p.opacity_eff,
            sigma_cut: T::infinity(),
            ..Default::default()
        };
        let sigma = sigma_of(&s, dx, dy, p.conic[2] * dy * dy);
        let vis = vis_of(sigma);
        let Some((alpha, clamped)) = decide(&s, sigma, vis) else {
            continue;
        };
        let next_t = t * (T::one() - alpha);
        if next_t <= T::c(T_STOP) {
            break;
        }
        list.push(Contrib {
            gi,
            alpha,
            vis,
            dx,
            dy,
            t,
            clamped,
        });
        t = next_t;
    }
    (list, t)
}

/// Reference forward pass.
pub fn render_reference<T: Real>(
    gaussians: &Gaussians<T>,
    camera: &Camera<T>,
    settings: &RenderSettings<T>,
) -> Result<Images<T>> {
    gaussians.validate()?;
    let cc = CamCtx::new(camera, settings.eps2d, settings.radius_clip, settings.mode)?;
    let proj = project_all_reference(gaussians, &cc);
    let order = sorted_visible(&proj);
    let n = camera.width * camera.height;
    let mut out = Images {
        width: camera.width,
        height: camera.height,
        rgb: vec![T::zero(); 3 * n],
        alpha: vec![T::zero(); n],
        depth: vec![T::zero(); n],
        depth_expected: vec![T::zero(); n],
        depth_median: vec![T::zero(); n],
        n_contrib: vec![0; n],
    };
    for py in 0..camera.height {
        for px in 0..camera.width {
            let p = py * camera.width + px;
            let (list, tf) =
                pixel_contribs(&proj, &order, T::c(px as f64 + 0.5), T::c(py as f64 + 0.5));
            let mut acc = [T::zero(); 4];
            for c in &list {
                let g = &proj[c.gi];
                let w = c.alpha * c.t;
                for k in 0..3 {
                    acc[k] = acc[k] + g.color[k] * w;
                }
                acc[3] = acc[3] + g.depth * w;
                let half = T::c(0.5);
                if c.t > half && c.t * (T::one() - c.alpha) <= half {
                    out.depth_median[p] = g.depth;
                }
            }
            for k in 0..3 {
                out.rgb[3 * p + k] = acc[k] + tf * settings.background[k];
            }
            out.alpha[p] = T::one() - tf;
            out.depth[p] = acc[3];
            out.depth_expected[p] = acc[3] / out.alpha[p].max(T::c(1e-10));
            out.n_contrib[p] = list.len() as u32;
        }
    }
    Ok(out)
}

/// Reference backward pass. `fwd` is only used for its alpha and depth (to fold the expected-depth
/// cotangent); everything else is recomputed per pixel.
pub fn render_reference_backward<T: Real>(
    gaussians: &Gaussians<T>,
    camera: &Camera<T>,
    settings: &RenderSettings<T>,
    fwd: &Render<T>,
    cot: &Cotangents<'_, T>,
) -> Result<Gradients<T>> {
    gaussians.validate()?;
    let cc = CamCtx::new(camera, settings.eps2d, settings.radius_clip, settings.mode)?;
    let proj = project_all_reference(gaussians, &cc);
    let order = sorted_visible(&proj);
    let (vc, va) = fold_cotangents(fwd, cot)?;
    let mut screen = vec![ScreenGrad::<T>::default(); gaussians.len()];
    let mut bg = [T::zero(); 3];
    let bgc = settings.background;
    for py in 0..camera.height {
        for px in 0..camera.width {
            let p = py * camera.width + px;
            let (list, tf) =
                pixel_contribs(&proj, &order, T::c(px as f64 + 0.5), T::c(py as f64 + 0.5));
            let v = vc[p];
            for k in 0..3 {
                bg[k] = bg[k] + tf * v[k];
            }
            // Suffix state per unit transmittance after contributor i:
            // r[k] = sum_{j>i} f_j alpha_j T_j / T_{i+1} + bg_k T_N / T_{i+1}, q = T_N / T_{i+1}.
            let mut r = [bgc[0], bgc[1], bgc[2], T::zero()];
            let mut q = T::one();
            for c in list.iter().rev() {
                let g = &proj[c.gi];
                let feat = [g.color[0], g.color[1], g.color[2], g.depth];
                let w = c.alpha * c.t;
                let sg = &mut screen[c.gi];
                for k in 0..3 {
                    sg.color[k] = sg.color[k] + w * v[k];
                }
                sg.depth = sg.depth + w * v[3];
                let mut v_al = va[p] * c.t * q;
                for k in 0..4 {
                    v_al = v_al + v[k] * c.t * (feat[k] - r[k]);
                }
                if !c.clamped {
                    sg.opacity_eff = sg.opacity_eff + c.vis * v_al;
                    let v_sigma = -g.opacity_eff * c.vis * v_al;
                    let (dx, dy) = (c.dx, c.dy);
                    let half = T::c(0.5);
                    sg.conic[0] = sg.conic[0] + half * dx * dx * v_sigma;
                    sg.conic[1] = sg.conic[1] + dx * dy * v_sigma;
                    sg.conic[2] = sg.conic[2] + half * dy * dy * v_sigma;
                    sg.mean2d[0] = sg.mean2d[0] + (g.conic[0] * dx + g.conic[1] * dy) * v_sigma;
                    sg.mean2d[1] = sg.mean2d[1] + (g.conic[1] * dx + g.conic[2] * dy) * v_sigma;
                }
                for k in 0..4 {
                    r[k] = feat[k] * c.alpha + (T::one() - c.alpha) * r[k];
                }
                q = q * (T::one() - c.alpha);
            }
        }
    }
    Ok(params_backward(
        gaussians,
        &cc,
        screen,
        bg,
        ParamKernel::Reference,
    ))
}
