//! Direct image alignment of two frames: the pose of frame `b` relative to frame `a`, found
//! from `a`'s pixels placed in 3-D by its depth map, warped into `b` and compared with `b`'s
//! recording (Lucas-Kanade on SE(3), as the trackers of LSD-SLAM, Engel et al. ECCV 2014, and
//! DSO, Engel et al. TPAMI 2018): Gauss-Newton with Levenberg-Marquardt damping and Huber
//! weights, coarse to fine over an image pyramid, so that a motion of tens of pixels at the
//! working size is a pixel or two at the coarsest level.
//!
//! Why not the rasterizer's pose gradient alone ([`super::fit_pose`]): Adam moves a parameter
//! at most about its learning rate a step, so 30 steps cover ~2 degrees, and the Coral orbit of
//! the held-out sequences turns 7.4 degrees a frame. Gauss-Newton takes the whole step when the
//! linearisation holds; the rasterizer's fit then polishes what this leaves.

use nalgebra::{SMatrix, SVector};

type Matrix7 = SMatrix<f64, 7, 7>;
type Vector7 = SVector<f64, 7>;

/// One pyramid level of a frame: colour `rgb: [h, w, 3]`, depth `depth: [h, w]` (`<= 0`: no
/// surface), intrinsics `k = [fx, fy, cx, cy]` at this size (pixel centres at `u + 0.5`).
#[derive(Clone, Debug)]
pub struct Level {
    pub rgb: Vec<f32>,
    pub depth: Vec<f32>,
    pub size: (usize, usize),
    pub k: [f64; 4],
}

/// A frame's pyramid, finest level first; each level half the size of the one before.
#[derive(Clone, Debug)]
pub struct Pyramid {
    pub levels: Vec<Level>,
}

/// The coarsest level is at least this many pixels wide (and 8 high).
const MIN_WIDTH: usize = 24;

impl Pyramid {
    /// `rgb: [h, w, 3]`, `depth: [h, w]` at `size`, intrinsics `k` there; at most `max_levels`
    /// levels (at least one).
    pub fn new(
        rgb: &[f32],
        depth: &[f32],
        size: (usize, usize),
        k: [f64; 4],
        max_levels: usize,
    ) -> Self {
        let mut levels = vec![Level {
            rgb: rgb.to_vec(),
            depth: depth.to_vec(),
            size,
            k,
        }];
        while levels.len() < max_levels.max(1) {
            let Some(last) = levels.last() else { break };
            let (w, h) = last.size;
            let (ow, oh) = (w / 2, h / 2);
            if ow < MIN_WIDTH || oh < 8 {
                break;
            }
            let next = Level {
                rgb: super::resize_area(&last.rgb, w, h, 3, ow, oh),
                depth: halve_depth(&last.depth, (w, h)),
                size: (ow, oh),
                k: last.k.map(|x| x * 0.5),
            };
            levels.push(next);
        }
        Pyramid { levels }
    }
}

/// Depth at half the size: the mean of each 2x2 block when all four have a surface, else none
/// (averaging across open water or a silhouette would place points where nothing is).
fn halve_depth(depth: &[f32], (w, h): (usize, usize)) -> Vec<f32> {
    let (ow, oh) = (w / 2, h / 2);
    let mut out = vec![0f32; ow * oh];
    for y in 0..oh {
        for x in 0..ow {
            let d = [(0, 0), (1, 0), (0, 1), (1, 1)]
                .map(|(dx, dy)| depth[(2 * y + dy) * w + 2 * x + dx]);
            if d.iter().all(|&z| z > 0.0 && z.is_finite()) {
                out[y * ow + x] = 0.25 * d.iter().sum::<f32>();
            }
        }
    }
    out
}

/// Huber threshold of a colour residual (colours in `[0, 1]`).
const HUBER: f64 = 0.04;
/// A motion that leaves less than this fraction of `a`'s surface pixels inside `b` is refused
/// (the cost is the mean over the pixels inside, so pushing texture out of view must not pay).
/// The mean over those inside, not a fixed price for those outside: at the Coral orbit's
/// 7.5 degrees a frame about 10 % of the pixels leave, and a price large enough to matter held
/// every motion found to 65 % of the true one (measured on coral_201 with the true depth).
const MIN_INSIDE: f64 = 0.3;

fn huber_cost(r: f64) -> f64 {
    let a = r.abs();
    if a <= HUBER {
        0.5 * r * r
    } else {
        HUBER * (a - 0.5 * HUBER)
    }
}

/// Bilinear sample of channel `c` of `img: [h, w, ch]` at continuous pixel coordinates
/// (`x = u + 0.5` is the centre of pixel `u`); `None` outside the centres' hull.
fn sample(img: &[f32], (w, h): (usize, usize), ch: usize, x: f64, y: f64, out: &mut [f64]) -> bool {
    let (fx, fy) = (x - 0.5, y - 0.5);
    if !(fx >= 0.0 && fy >= 0.0 && fx < (w - 1) as f64 && fy < (h - 1) as f64) {
        return false;
    }
    let (x0, y0) = (fx as usize, fy as usize);
    let (ax, ay) = (fx - x0 as f64, fy - y0 as f64);
    let i00 = (y0 * w + x0) * ch;
    let i10 = i00 + ch;
    let i01 = i00 + w * ch;
    let i11 = i01 + ch;
    for (c, o) in out.iter_mut().enumerate().take(ch) {
        let v = |i: usize| f64::from(img[i + c]);
        *o = (1.0 - ay) * ((1.0 - ax) * v(i00) + ax * v(i10))
            + ay * ((1.0 - ax) * v(i01) + ax * v(i11));
    }
    true
}

/// Central-difference image gradients of `rgb: [h, w, 3]`, `([h, w, 3], [h, w, 3])` in colour
/// per pixel (one-sided at the border).
fn gradients(rgb: &[f32], (w, h): (usize, usize)) -> (Vec<f32>, Vec<f32>) {
    let mut gx = vec![0f32; rgb.len()];
    let mut gy = vec![0f32; rgb.len()];
    for y in 0..h {
        for x in 0..w {
            let (xl, xr) = (x.saturating_sub(1), (x + 1).min(w - 1));
            let (yu, yd) = (y.saturating_sub(1), (y + 1).min(h - 1));
            for c in 0..3 {
                let at = |xx: usize, yy: usize| rgb[(yy * w + xx) * 3 + c];
                gx[(y * w + x) * 3 + c] = (at(xr, y) - at(xl, y)) / (xr - xl).max(1) as f32;
                gy[(y * w + x) * 3 + c] = (at(x, yd) - at(x, yu)) / (yd - yu).max(1) as f32;
            }
        }
    }
    (gx, gy)
}

/// How `a`'s depth map places its pixels: `z = z_ref (z_net / z_ref)^gamma`. A monocular
/// network's depth is often right in order but compressed in range (the shipped model's on
/// coral_201: log-log slope 0.66 against the truth); two views tell the exponent, since the
/// parallax between near and far must match the motion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthWarp {
    /// The depth the exponent leaves in place (the scene's median).
    pub z_ref: f64,
    pub gamma: f64,
    /// Whether the alignment fits `gamma` too.
    pub free: bool,
}

impl DepthWarp {
    /// The network's depth as it is.
    pub fn fixed(z_ref: f64, gamma: f64) -> Self {
        DepthWarp {
            z_ref,
            gamma,
            free: false,
        }
    }

    /// `z_net` warped: `z_ref (z_net / z_ref)^gamma`.
    pub fn apply(&self, z_net: f64) -> f64 {
        self.z_ref * (z_net / self.z_ref).powf(self.gamma)
    }
}

/// The normal equations of one linearisation and its cost.
struct System {
    h: Matrix7,
    g: Vector7,
    /// Mean Huber cost per channel over the pixels inside `b` ([`MIN_INSIDE`]).
    cost: f64,
    /// Pixels of `a` that landed inside `b`, as a fraction of those with a surface.
    inside: f64,
}

/// `a`'s pixels with a surface warped into `b` by `b_from_a` at one level (with `grad_b`, the
/// gradients of `b`, when `with_system`; only the cost without): residuals
/// `I_b(pi(b_from_a p)) - I_a(u)`, their Huber-weighted normal equations in the left increment
/// `xi = [t, w]` of [`super::apply_left`] (`d p / d t = I`, `d p / d w = -[p]x`) and, 7th, the
/// depth exponent (`d p_a / d gamma = p_a ln(z_net / z_ref)`; zero when `warp` is not free).
fn linearise(
    a: &Level,
    b: &Level,
    grad_b: &(Vec<f32>, Vec<f32>),
    b_from_a: &[[f64; 4]; 4],
    warp: &DepthWarp,
    with_system: bool,
) -> System {
    let (w, h) = a.size;
    let [fxa, fya, cxa, cya] = a.k;
    let [fx, fy, cx, cy] = b.k;
    let mut hm = Matrix7::zeros();
    let mut g = Vector7::zeros();
    let (mut cost, mut n, mut inside) = (0.0, 0usize, 0usize);
    let mut ib = [0f64; 3];
    let mut gxs = [0f64; 3];
    let mut gys = [0f64; 3];
    let m = b_from_a;
    for v in 0..h {
        for u in 0..w {
            let p = v * w + u;
            let z_net = f64::from(a.depth[p]);
            if !(z_net > 0.0 && z_net.is_finite()) {
                continue;
            }
            n += 1;
            let z = warp.apply(z_net);
            let log_rel = if warp.free {
                (z_net / warp.z_ref).ln()
            } else {
                0.0
            };
            let pa = [
                (u as f64 + 0.5 - cxa) / fxa * z,
                (v as f64 + 0.5 - cya) / fya * z,
                z,
            ];
            let pb: [f64; 3] = std::array::from_fn(|r| {
                m[r][0] * pa[0] + m[r][1] * pa[1] + m[r][2] * pa[2] + m[r][3]
            });
            let zb = pb[2];
            let ok = zb > 1e-6 && {
                let (x, y) = (fx * pb[0] / zb + cx, fy * pb[1] / zb + cy);
                sample(&b.rgb, b.size, 3, x, y, &mut ib)
                    && (!with_system
                        || (sample(&grad_b.0, b.size, 3, x, y, &mut gxs)
                            && sample(&grad_b.1, b.size, 3, x, y, &mut gys)))
            };
            if !ok {
                continue;
            }
            inside += 1;
            // d pixel / d p_b, then d p_b / d xi.
            let iz = 1.0 / zb;
            let du = [fx * iz, 0.0, -fx * pb[0] * iz * iz];
            let dv = [0.0, fy * iz, -fy * pb[1] * iz * iz];
            let dp_dxi = |r: usize| -> [f64; 6] {
                // Row r of [I | -[p]x].
                match r {
                    0 => [1.0, 0.0, 0.0, 0.0, pb[2], -pb[1]],
                    1 => [0.0, 1.0, 0.0, -pb[2], 0.0, pb[0]],
                    _ => [0.0, 0.0, 1.0, pb[1], -pb[0], 0.0],
                }
            };
            let rows = [dp_dxi(0), dp_dxi(1), dp_dxi(2)];
            // d p_b / d gamma = R p_a ln(z_net / z_ref).
            let dpb_dg: [f64; 3] =
                std::array::from_fn(|r| (0..3).map(|c| m[r][c] * pa[c]).sum::<f64>() * log_rel);
            let du_dxi: [f64; 7] = std::array::from_fn(|j| {
                (0..3)
                    .map(|r| du[r] * if j < 6 { rows[r][j] } else { dpb_dg[r] })
                    .sum()
            });
            let dv_dxi: [f64; 7] = std::array::from_fn(|j| {
                (0..3)
                    .map(|r| dv[r] * if j < 6 { rows[r][j] } else { dpb_dg[r] })
                    .sum()
            });
            for c in 0..3 {
                let r = ib[c] - f64::from(a.rgb[3 * p + c]);
                cost += huber_cost(r);
                if !with_system {
                    continue;
                }
                let wgt = if r.abs() <= HUBER {
                    1.0
                } else {
                    HUBER / r.abs()
                };
                let j = Vector7::from_fn(|k, _| gxs[c] * du_dxi[k] + gys[c] * dv_dxi[k]);
                hm += wgt * j * j.transpose();
                g += wgt * r * j;
            }
        }
    }
    if !warp.free {
        // The exponent stays: its equation is 1 * step = 0.
        hm[(6, 6)] = 1.0;
    }
    System {
        h: hm,
        g,
        cost: if n == 0 || (inside as f64) < MIN_INSIDE * n as f64 {
            f64::INFINITY
        } else {
            cost / (3 * inside) as f64
        },
        inside: if n == 0 {
            0.0
        } else {
            inside as f64 / n as f64
        },
    }
}

/// The exponents a fit may reach.
const GAMMA_RANGE: (f64, f64) = (0.25, 4.0);

/// What [`align`] found.
#[derive(Clone, Copy, Debug)]
pub struct Aligned {
    pub b_from_a: [[f64; 4]; 4],
    /// The depth warp at the end (its exponent fitted when it was free).
    pub warp: DepthWarp,
    /// Mean Huber cost per channel at the finest level, before and after.
    pub cost_before: f64,
    pub cost_after: f64,
    /// Fraction of `a`'s surface pixels inside `b` at the end.
    pub inside: f64,
}

/// Mean Huber cost of `b_from_a` at level `level` of the pyramids.
pub fn cost(
    a: &Pyramid,
    b: &Pyramid,
    level: usize,
    b_from_a: &[[f64; 4]; 4],
    warp: &DepthWarp,
) -> f64 {
    let l = level.min(a.levels.len() - 1).min(b.levels.len() - 1);
    let empty = (Vec::new(), Vec::new());
    linearise(&a.levels[l], &b.levels[l], &empty, b_from_a, warp, false).cost
}

/// `b_from_a` refined from `start` by Levenberg-Marquardt, `iters` iterations a level from the
/// coarsest level to the finest; a step is taken only when it lowers the cost. `warp` places
/// `a`'s depth (and is fitted too when free).
pub fn align(
    a: &Pyramid,
    b: &Pyramid,
    start: [[f64; 4]; 4],
    warp: DepthWarp,
    iters: usize,
) -> Aligned {
    let levels = a.levels.len().min(b.levels.len());
    let cost_before = cost(a, b, 0, &start, &warp);
    let mut m = start;
    let mut warp = warp;
    for l in (0..levels).rev() {
        let (la, lb) = (&a.levels[l], &b.levels[l]);
        let grad = gradients(&lb.rgb, lb.size);
        let mut lambda = 1e-3;
        let mut sys = linearise(la, lb, &grad, &m, &warp, true);
        for _ in 0..iters {
            let mut damped = sys.h;
            for d in 0..7 {
                damped[(d, d)] += lambda * sys.h[(d, d)].max(1e-9);
            }
            let Some(ch) = damped.cholesky() else { break };
            let step = -ch.solve(&sys.g);
            let cand = super::apply_left(&m, std::array::from_fn(|k| step[k]));
            let cand_warp = DepthWarp {
                gamma: (warp.gamma + step[6]).clamp(GAMMA_RANGE.0, GAMMA_RANGE.1),
                ..warp
            };
            let next = linearise(la, lb, &grad, &cand, &cand_warp, true);
            if next.cost < sys.cost {
                let gain = (sys.cost - next.cost) / sys.cost.max(1e-12);
                m = cand;
                warp = cand_warp;
                sys = next;
                lambda = (lambda * 0.5).max(1e-6);
                if gain < 1e-5 {
                    break;
                }
            } else {
                lambda *= 10.0;
                if lambda > 1e4 {
                    break;
                }
            }
        }
    }
    let end = linearise(
        &a.levels[0],
        &b.levels[0],
        &(Vec::new(), Vec::new()),
        &m,
        &warp,
        false,
    );
    Aligned {
        b_from_a: m,
        warp,
        cost_before,
        cost_after: end.cost,
        inside: end.inside,
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    /// A smooth textured image of a slanted plane seen from `cam_from_world`, rendered by ray
    /// casting (independent of the warp being tested): colour is a function of the world
    /// point, depth the ray's hit.
    fn view(
        cam_from_world: &[[f64; 4]; 4],
        (w, h): (usize, usize),
        k: [f64; 4],
    ) -> (Vec<f32>, Vec<f32>) {
        let wfc = nemosplat_data::poses::invert_rigid(cam_from_world);
        let [fx, fy, cx, cy] = k;
        let mut rgb = vec![0f32; w * h * 3];
        let mut depth = vec![0f32; w * h];
        for v in 0..h {
            for u in 0..w {
                let d = [(u as f64 + 0.5 - cx) / fx, (v as f64 + 0.5 - cy) / fy, 1.0];
                let o = [wfc[0][3], wfc[1][3], wfc[2][3]];
                let dw: [f64; 3] = std::array::from_fn(|r| (0..3).map(|c| wfc[r][c] * d[c]).sum());
                // Plane z = 4 + 0.2 x in the world.
                let s = (4.0 + 0.2 * o[0] - o[2]) / (dw[2] - 0.2 * dw[0]);
                let x = [o[0] + s * dw[0], o[1] + s * dw[1], o[2] + s * dw[2]];
                depth[v * w + u] = s as f32;
                let t = [
                    0.5 + 0.3 * (3.1 * x[0]).sin() * (2.3 * x[1]).cos(),
                    0.5 + 0.3 * (1.7 * x[0] + 2.9 * x[1]).sin(),
                    0.5 + 0.2 * (4.3 * x[1]).cos(),
                ];
                for c in 0..3 {
                    rgb[3 * (v * w + u) + c] = t[c] as f32;
                }
            }
        }
        (rgb, depth)
    }

    fn rot_y(deg: f64, t: [f64; 3]) -> [[f64; 4]; 4] {
        let (s, c) = deg.to_radians().sin_cos();
        [
            [c, 0.0, s, t[0]],
            [0.0, 1.0, 0.0, t[1]],
            [-s, 0.0, c, t[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }

    /// A motion of 8 degrees and a fifth of the distance (about 30 px at 160x120) is found from
    /// the identity to within 0.1 degree and 1 % of the distance.
    #[test]
    fn a_large_motion_is_recovered_from_the_identity() {
        let (w, h) = (160, 120);
        let k = [140.0, 140.0, 80.0, 60.0];
        let id = rot_y(0.0, [0.0; 3]);
        let b_from_a = rot_y(8.0, [0.5, -0.1, 0.2]);
        let (ra, da) = view(&id, (w, h), k);
        let (rb, db) = view(&b_from_a, (w, h), k);
        let pa = Pyramid::new(&ra, &da, (w, h), k, 5);
        let pb = Pyramid::new(&rb, &db, (w, h), k, 5);
        assert!(
            pa.levels.len() >= 3,
            "a pyramid of {} levels",
            pa.levels.len()
        );
        let got = align(&pa, &pb, id, DepthWarp::fixed(4.0, 1.0), 30);
        let mut err_t = 0.0f64;
        for r in 0..3 {
            err_t = err_t.max((got.b_from_a[r][3] - b_from_a[r][3]).abs());
        }
        // Rotation error: the angle of R_got^T R_true.
        let tr: f64 = (0..3)
            .map(|i| {
                (0..3)
                    .map(|r| got.b_from_a[r][i] * b_from_a[r][i])
                    .sum::<f64>()
            })
            .sum();
        let ang = ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
        assert!(ang < 0.1, "rotation off by {ang} degrees");
        assert!(err_t < 0.04, "translation off by {err_t} (of 4)");
        let at_truth = cost(&pa, &pb, 0, &b_from_a, &DepthWarp::fixed(4.0, 1.0));
        assert!(
            got.cost_after <= 1.02 * at_truth && got.cost_after < 0.5 * got.cost_before,
            "cost {} -> {} (truth {at_truth})",
            got.cost_before,
            got.cost_after
        );
    }

    /// The normal equations' gradient is the cost's: a finite difference of the mean cost in
    /// each increment direction matches `g / (3 n)` (all residuals inside the Huber threshold).
    #[test]
    fn the_gradient_matches_finite_differences() {
        let (w, h) = (64, 48);
        let k = [60.0, 60.0, 32.0, 24.0];
        let (ra, da) = view(&rot_y(0.0, [0.0; 3]), (w, h), k);
        let truth = rot_y(1.0, [0.05, 0.0, 0.0]);
        let (rb, _) = view(&truth, (w, h), k);
        let a = Level {
            rgb: ra,
            depth: da.clone(),
            size: (w, h),
            k,
        };
        let b = Level {
            rgb: rb,
            depth: da,
            size: (w, h),
            k,
        };
        let grad = gradients(&b.rgb, b.size);
        let m = rot_y(0.7, [0.04, 0.0, 0.0]);
        // A depth exponent away from 1 around a reference inside the depth range, free.
        let warp = DepthWarp {
            z_ref: 3.5,
            gamma: 1.2,
            free: true,
        };
        let s = linearise(&a, &b, &grad, &m, &warp, true);
        let n = linearise(&a, &b, &grad, &m, &warp, false).inside * a.depth.len() as f64 * 3.0;
        for d in 0..7 {
            let e = 1e-5;
            let step = |sgn: f64| {
                let xi: [f64; 6] = std::array::from_fn(|k| if k == d { sgn * e } else { 0.0 });
                let w = DepthWarp {
                    gamma: warp.gamma + if d == 6 { sgn * e } else { 0.0 },
                    ..warp
                };
                linearise(&a, &b, &grad, &super::super::apply_left(&m, xi), &w, false).cost
            };
            let fd = (step(1.0) - step(-1.0)) / (2.0 * e);
            let an = s.g[d] / n;
            // The sampled gradient is a central difference of the bilinear image, not its exact
            // derivative, so the two agree to a few per cent, not to rounding.
            assert!(
                (fd - an).abs() <= 0.08 * fd.abs().max(an.abs()) + 1e-7,
                "direction {d}: finite difference {fd}, analytic {an}"
            );
        }
    }

    /// A depth map compressed in range (`z_net = z_ref (z / z_ref)^(1 / 1.5)`, ordered right)
    /// and a motion with parallax: the alignment with the exponent free finds 1.5 and the
    /// motion; with the exponent held at 1 the motion comes out wrong.
    #[test]
    fn a_compressed_depth_range_is_corrected() {
        let (w, h) = (160, 120);
        let k = [140.0, 140.0, 80.0, 60.0];
        let id = rot_y(0.0, [0.0; 3]);
        // An orbit-like motion: sideways and turning back towards the plane.
        let b_from_a = rot_y(-4.0, [0.45, 0.0, 0.05]);
        let (ra, da) = view(&id, (w, h), k);
        let (rb, db) = view(&b_from_a, (w, h), k);
        let z_ref = 4.0;
        let squeezed: Vec<f32> = da
            .iter()
            .map(|&z| (z_ref * (f64::from(z) / z_ref).powf(1.0 / 1.5)) as f32)
            .collect();
        let pa = Pyramid::new(&ra, &squeezed, (w, h), k, 5);
        let pb = Pyramid::new(&rb, &db, (w, h), k, 5);
        let free = DepthWarp {
            z_ref,
            gamma: 1.0,
            free: true,
        };
        let got = align(&pa, &pb, id, free, 30);
        assert!(
            (got.warp.gamma - 1.5).abs() < 0.1,
            "exponent {} (1.5)",
            got.warp.gamma
        );
        let err = |m: &[[f64; 4]; 4]| {
            (0..3)
                .map(|r| (m[r][3] - b_from_a[r][3]).abs())
                .fold(0.0, f64::max)
        };
        let fixed = align(&pa, &pb, id, DepthWarp::fixed(z_ref, 1.0), 30);
        assert!(
            err(&got.b_from_a) < 0.5 * err(&fixed.b_from_a) && err(&got.b_from_a) < 0.05,
            "translation error {} with the exponent free, {} held at 1",
            err(&got.b_from_a),
            err(&fixed.b_from_a)
        );
    }
}
