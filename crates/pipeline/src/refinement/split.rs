//! The static / dynamic split revised from multi-view consistency (issue 14, item 2; the
//! paper's split is the network's per-pixel probability): what neighbouring fitted frames
//! record where a point of frame `i` would be.
//!
//! A point `x` of frame `i` with water-free colour `c` is *seen* by a neighbouring fitted frame
//! `j` (for [`dynamic_to_static`] the two before and after `i`, for [`unexplained_to_dynamic`]
//! those 3 and 6 places away) when it projects into `j`'s view and is not behind
//! the network's surface there by more than 5 %; `j` *agrees* when it records, at that pixel,
//! the colour `c` shows through `j`'s water at `x`'s distance (mean absolute difference under
//! 0.06). A static surface agrees in every neighbour that sees it; a moving animal does not,
//! because the neighbours see it elsewhere and record what is behind it.
//!
//! - [`dynamic_to_static`]: a dynamic Gaussian that at least two neighbours see and two thirds
//!   of those agree with joins the static set.
//! - [`unexplained_to_dynamic`]: a pixel the network calls static, that at least two
//!   neighbours see and at most a third of those agree with, is one the static scene cannot
//!   explain (a diver's body the network's mask missed); it gets a dynamic Gaussian of its own
//!   frame, unprojected at the network's depth with its water-free colour, as the network's
//!   dynamic Gaussians are. Isolated pixels (fewer than 4 of their 8 neighbours flagged: fine
//!   texture that the depth's error misregisters) are left static.

use super::{concat, Prepared, DYNAMIC_MIN_FOOTPRINT_PX};
use nemosplat_splat::{Camera, Gaussians};
use rayon::prelude::*;

/// Largest mean absolute colour difference at which a neighbour agrees.
const AGREE_TOLERANCE: f32 = 0.06;
/// A point deeper than the neighbour's surface by this factor is hidden there.
const HIDDEN_FACTOR: f32 = 1.05;
/// Pixels the network gives at least this dynamic probability are its own dynamic pixels.
const NETWORK_DYNAMIC: f32 = 0.5;
/// Neighbours of the move to the static set: the two fitted frames before and after.
const NEAR: [isize; 4] = [-2, -1, 1, 2];
/// Neighbours of the move to the dynamic sets, farther apart: an animal large against its own
/// motion (a diver's body) still covers its own place two frames later. Adding -9 and 9 was
/// measured (coral_201, boulder_202): LPIPS 0.152 -> 0.145 and 0.041 -> 0.038, but the mask IoU
/// 0.327 -> 0.320 and 0.568 -> 0.535 (more static pixels flagged); not kept.
const WIDE: [isize; 4] = [-6, -3, 3, 6];
/// Opacity of a Gaussian made for an unexplained pixel (the network's dynamic ones are opaque).
const NEW_OPACITY: f32 = 0.9;

/// Colour of a Gaussian's SH DC term (view-independent part), `[3]`.
fn dc_colour(g: &Gaussians<f32>, i: usize) -> [f32; 3] {
    let k3 = 3 * g.num_coeffs();
    let c0 = nemosplat_splat::sh::SH_C0 as f32;
    [0, 1, 2].map(|c| (0.5 + c0 * g.sh[k3 * i + c]).clamp(0.0, 1.0))
}

/// What a neighbouring frame records of a point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Seen {
    /// Out of its view, behind its camera or hidden behind its surface.
    No,
    Agrees,
    Disagrees,
}

/// What fitted frame `j` (camera `cam` at the working size) records of the world point `x`
/// with water-free colour `col`.
fn seen_by(pp: &Prepared, cam: &Camera<f32>, j: usize, x: [f32; 3], col: [f32; 3]) -> Seen {
    let (w, h) = pp.work;
    let v = &cam.cam_from_world;
    let c = [0, 1, 2].map(|a| v[a][0] * x[0] + v[a][1] * x[1] + v[a][2] * x[2] + v[a][3]);
    if c[2] <= 1e-4 {
        return Seen::No;
    }
    let u = cam.fx * c[0] / c[2] + cam.cx;
    let vv = cam.fy * c[1] / c[2] + cam.cy;
    if !(u >= 0.0 && vv >= 0.0 && u < w as f32 && vv < h as f32) {
        return Seen::No;
    }
    let q = vv as usize * w + u as usize;
    let d = pp.frames[j].prior[0][q];
    if d > 0.0 && c[2] > HIDDEN_FACTOR * d {
        return Seen::No;
    }
    let m = &pp.params.medium;
    let b = m.b_inf(j);
    let lbd = &m.log_beta_d[3 * j..3 * j + 3];
    let lbb = &m.log_beta_b[3 * j..3 * j + 3];
    let err: f32 = (0..3)
        .map(|ch| {
            let z = c[2];
            let pred =
                col[ch] * (-lbd[ch].exp() * z).exp() + b[ch] * (1.0 - (-lbb[ch].exp() * z).exp());
            (pred - pp.frames[j].target[0][3 * q + ch]).abs()
        })
        .sum::<f32>()
        / 3.0;
    if err < AGREE_TOLERANCE {
        Seen::Agrees
    } else {
        Seen::Disagrees
    }
}

/// The fitted frames `offsets` places from `fitted[fi]` (those that exist), and their cameras
/// at the working size.
fn neighbours(
    pp: &Prepared,
    fitted: &[usize],
    fi: usize,
    offsets: &[isize],
) -> (Vec<usize>, Vec<Camera<f32>>) {
    let (w, h) = pp.work;
    let neigh: Vec<usize> = offsets
        .iter()
        .filter_map(|&o| fi.checked_add_signed(o))
        .filter_map(|k| fitted.get(k).copied())
        .collect();
    let cams = neigh.iter().map(|&j| pp.params.camera(j, w, h)).collect();
    (neigh, cams)
}

/// `(seen, agree)` counts of the point over the neighbours.
fn votes(
    pp: &Prepared,
    neigh: &[usize],
    cams: &[Camera<f32>],
    x: [f32; 3],
    col: [f32; 3],
) -> (usize, usize) {
    let (mut seen, mut agree) = (0, 0);
    for (cam, &j) in cams.iter().zip(neigh) {
        match seen_by(pp, cam, j, x, col) {
            Seen::No => {}
            Seen::Agrees => {
                seen += 1;
                agree += 1;
            }
            Seen::Disagrees => seen += 1,
        }
    }
    (seen, agree)
}

/// Moves every dynamic Gaussian that the neighbours of its frame agree with to the static set
/// (frames in fitted order). Returns how many moved.
pub(super) fn dynamic_to_static(pp: &mut Prepared, fitted: &[usize]) -> usize {
    let mut moved = 0;
    for (fi, &i) in fitted.iter().enumerate() {
        let g = &pp.params.dynamic[i];
        if g.is_empty() {
            continue;
        }
        let (neigh, cams) = neighbours(pp, fitted, fi, &NEAR);
        let (to_static, stay): (Vec<usize>, Vec<usize>) = (0..g.len()).partition(|&gi| {
            let x = [g.means[3 * gi], g.means[3 * gi + 1], g.means[3 * gi + 2]];
            let (seen, agree) = votes(pp, &neigh, &cams, x, dc_colour(g, gi));
            seen >= 2 && 3 * agree >= 2 * seen
        });
        if to_static.is_empty() {
            continue;
        }
        moved += to_static.len();
        let moving = g.select(to_static.iter().copied());
        let kept = g.select(stay.iter().copied());
        let p = &mut pp.params;
        p.static_g = concat(&p.static_g, &moving);
        p.dynamic[i] = kept;
    }
    moved
}

/// Frame `i`'s recorded colour at working pixel `q` with its water taken off at depth `d`
/// (the frame's global medium), clamped to `[0, 1]`.
fn water_free(pp: &Prepared, i: usize, q: usize, d: f32) -> [f32; 3] {
    let m = &pp.params.medium;
    let b = m.b_inf(i);
    [0, 1, 2].map(|c| {
        let bd = m.log_beta_d[3 * i + c].exp();
        let bb = m.log_beta_b[3 * i + c].exp();
        let raw = pp.frames[i].target[0][3 * q + c];
        ((raw - b[c] * (1.0 - (-bb * d).exp())) * (bd * d).exp()).clamp(0.0, 1.0)
    })
}

/// `flag` with every pixel that has fewer than 4 flagged pixels among its 8 neighbours cleared.
fn despeckle(flag: &[bool], w: usize, h: usize) -> Vec<bool> {
    let mut out = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            if !flag[y * w + x] {
                continue;
            }
            let mut n = 0;
            for yy in y.saturating_sub(1)..(y + 2).min(h) {
                for xx in x.saturating_sub(1)..(x + 2).min(w) {
                    n += usize::from((yy, xx) != (y, x) && flag[yy * w + xx]);
                }
            }
            out[y * w + x] = n >= 4;
        }
    }
    out
}

/// The pixels of fitted frame `i` that the static scene cannot explain, `[h, w]` at the
/// working size (see the module's doc); `points`: the frame's pixels lifted by the network's
/// depth, `[h * w, 3]`. Excluding the network depth's silhouettes (within a pixel of a 10 %
/// step, here and in the neighbours) was measured and dropped: on coral_201 and boulder_202 the
/// mask IoU rose by 0.003 / 0.006 and LPIPS fell back by 0.004 / 0.001.
fn unexplained(pp: &Prepared, fitted: &[usize], fi: usize, points: &[f32]) -> Vec<bool> {
    let (w, h) = pp.work;
    let (iw, ih) = pp.params.input_size;
    let i = fitted[fi];
    let (neigh, cams) = neighbours(pp, fitted, fi, &WIDE);
    let mut flag = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let q = y * w + x;
            let d = pp.frames[i].prior[0][q];
            if d <= 0.0 {
                continue;
            }
            let ix = ((x * iw) / w).min(iw - 1);
            let iy = ((y * ih) / h).min(ih - 1);
            if pp.net_prob[i][iy * iw + ix] >= NETWORK_DYNAMIC {
                continue;
            }
            let xw = [points[3 * q], points[3 * q + 1], points[3 * q + 2]];
            let col = water_free(pp, i, q, d);
            let (seen, agree) = votes(pp, &neigh, &cams, xw, col);
            flag[q] = seen >= 2 && 3 * agree <= seen;
        }
    }
    despeckle(&flag, w, h)
}

/// Every pixel of `depth` (`[h, w]`) lifted through its centre to camera depth `d` into the
/// world, `[h * w, 3]`. Not `nemosplat_scene::unproject`: that one rounds in another order, and
/// its last bits, compounded by the optimisation, move coral_201's novel views by 0.1 dB from
/// what `docs/BENCHMARKS.md` measured with this one.
fn lift(cam: &Camera<f32>, depth: &[f32], w: usize, h: usize) -> Vec<f32> {
    let v = &cam.cam_from_world;
    let mut m = [[0f32; 4]; 3];
    for a in 0..3 {
        for b in 0..3 {
            m[a][b] = v[b][a];
        }
        m[a][3] = -(0..3).map(|b| v[b][a] * v[b][3]).sum::<f32>();
    }
    let mut out = Vec::with_capacity(3 * w * h);
    for (q, &d) in depth.iter().enumerate() {
        let (x, y) = (q % w, q / w);
        let pc = [
            (x as f32 + 0.5 - cam.cx) / cam.fx * d,
            (y as f32 + 0.5 - cam.cy) / cam.fy * d,
            d,
        ];
        out.extend((0..3).map(|a| m[a][0] * pc[0] + m[a][1] * pc[1] + m[a][2] * pc[2] + m[a][3]));
    }
    out
}

/// Fitted frame `fitted[fi]`'s new dynamic Gaussians: one for every pixel the static scene
/// cannot explain ([`unexplained`]), at the pixel's network depth, half a working pixel wide,
/// opacity 0.9, its water-free colour as the SH DC term.
fn made_for(pp: &Prepared, fitted: &[usize], fi: usize) -> Gaussians<f32> {
    let (w, h) = pp.work;
    let i = fitted[fi];
    let cam = pp.params.camera(i, w, h);
    let depth = &pp.frames[i].prior[0];
    let points = lift(&cam, depth, w, h);
    let flag = unexplained(pp, fitted, fi, &points);
    let degree = pp.params.dynamic[i].sh_degree;
    let k3 = 3 * nemosplat_splat::num_sh_coeffs(degree);
    let c0 = nemosplat_splat::sh::SH_C0 as f32;
    let logit = (NEW_OPACITY / (1.0 - NEW_OPACITY)).ln();
    let mut g = Gaussians::empty(degree);
    for (q, _) in flag.iter().enumerate().filter(|(_, &f)| f) {
        let d = depth[q];
        g.means.extend_from_slice(&points[3 * q..3 * q + 3]);
        g.quats_wxyz.extend([1.0, 0.0, 0.0, 0.0]);
        let ls = (DYNAMIC_MIN_FOOTPRINT_PX as f32 * d / cam.fx).ln();
        g.log_scales.extend([ls; 3]);
        g.opacity_logits.push(logit);
        let col = water_free(pp, i, q, d);
        let mut sh = vec![0f32; k3];
        for c in 0..3 {
            sh[c] = (col[c] - 0.5) / c0;
        }
        g.sh.extend(sh);
    }
    g
}

/// Adds to each fitted frame's dynamic set its [`made_for`] Gaussians. Returns how many were
/// added.
pub(super) fn unexplained_to_dynamic(pp: &mut Prepared, fitted: &[usize]) -> usize {
    let made: Vec<Gaussians<f32>> = (0..fitted.len())
        .into_par_iter()
        .map(|fi| made_for(pp, fitted, fi))
        .collect();
    let mut added = 0;
    for (&i, g) in fitted.iter().zip(made) {
        added += g.len();
        if !g.is_empty() {
            let d = &mut pp.params.dynamic[i];
            *d = concat(d, &g);
        }
    }
    added
}
