//! Tile rasterizer: binning of projected Gaussians into square tiles, per-tile depth sort, and
//! front-to-back compositing (forward) and its reverse sweep (backward), parallel over tiles with
//! rayon. gsplat 1.5.3 `RasterizeToPixels3DGSFwd.cu` / `...Bwd.cu` semantics
//! (`shared/fixtures/raster/README.md`, conventions 6 and 7).
//!
//! Per tile, Gaussians are visited in ascending depth (ties by index, as CUB's stable radix sort
//! gives) and each one only touches the pixels of its opacity-aware box (plus a one-pixel margin):
//! outside it alpha < 1/255 by construction, so a pixel sees exactly the sequence that a per-pixel
//! loop over all visible Gaussians would see, and the tile size cannot change a pixel's value.

use crate::project::{Projected, ALPHA_THRESHOLD};
use crate::real::Real;
use rayon::prelude::*;

/// gsplat's cap on alpha.
pub const ALPHA_MAX: f64 = 0.999;
/// Transmittance at which a pixel stops (the Gaussian that would cross it is not composited).
pub const T_STOP: f64 = 1e-4;

/// Screen-space data of one visible Gaussian, packed for the inner loop.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Splat2d<T> {
    pub mx: T,
    pub my: T,
    pub a: T,
    pub b: T,
    pub c: T,
    pub opac: T,
    pub col: [T; 3],
    pub z: T,
    /// Above this sigma, alpha < 1/255 with a wide margin: skip the exp.
    pub sigma_cut: T,
    /// Pixel box, inclusive, clamped to the image.
    pub x0: i32,
    pub x1: i32,
    pub y0: i32,
    pub y1: i32,
}

/// Tile-binned, depth-sorted visible Gaussians.
#[derive(Clone, Debug, Default)]
pub struct TileBins<T> {
    pub(crate) tile_size: usize,
    pub(crate) tiles_x: usize,
    pub(crate) tiles_y: usize,
    /// `[n_tiles + 1]` offsets into `ids`.
    pub(crate) offsets: Vec<usize>,
    /// Indices into `splats`, sorted per tile front to back.
    pub(crate) ids: Vec<u32>,
    /// Packed visible Gaussians.
    pub(crate) splats: Vec<Splat2d<T>>,
    /// Gaussian index of each packed splat.
    pub(crate) gauss_of: Vec<u32>,
}

impl<T> TileBins<T> {
    /// Number of (tile, Gaussian) intersections.
    pub fn num_intersections(&self) -> usize {
        self.ids.len()
    }
}

/// Packs the visible Gaussians and bins them into tiles.
pub(crate) fn bin_tiles<T: Real>(
    proj: &[Projected<T>],
    width: usize,
    height: usize,
    tile_size: usize,
) -> TileBins<T> {
    let tiles_x = width.div_ceil(tile_size);
    let tiles_y = height.div_ceil(tile_size);
    let n_tiles = tiles_x * tiles_y;
    let gauss_of: Vec<u32> = proj
        .iter()
        .enumerate()
        .filter(|(_, p)| p.visible())
        .map(|(i, _)| i as u32)
        .collect();
    let wf = T::c(width as f64);
    let hf = T::c(height as f64);
    let thr = T::c(ALPHA_THRESHOLD);
    let ts = T::c(tile_size as f64);
    // Packed splat and its tile rectangle [tx0, tx1) x [ty0, ty1).
    let packed: Vec<(Splat2d<T>, [usize; 4])> = gauss_of
        .par_iter()
        .with_min_len(1024)
        .map(|&gi| {
            let p = &proj[gi as usize];
            let rx = T::c(p.radii[0] as f64);
            let ry = T::c(p.radii[1] as f64);
            let [mx, my] = p.mean2d;
            let clampi = |v: T, lo: i32, hi: i32| -> i32 {
                let v = v.max(T::c(lo as f64)).min(T::c(hi as f64));
                v.to_i32().unwrap_or(lo)
            };
            // Pixel centres j + 0.5 within [mx - rx - 1, mx + rx + 1].
            let x0 = clampi((mx - rx - T::c(1.5)).ceil(), 0, width as i32 - 1);
            let x1 = clampi((mx + rx + T::c(0.5)).floor(), -1, width as i32 - 1);
            let y0 = clampi((my - ry - T::c(1.5)).ceil(), 0, height as i32 - 1);
            let y1 = clampi((my + ry + T::c(0.5)).floor(), -1, height as i32 - 1);
            let tile = |v: T, n: usize| -> usize {
                let v = v.max(T::zero()).min(T::c(n as f64));
                v.to_usize().unwrap_or(0)
            };
            let rect = [
                tile(((mx - rx) / ts).floor(), tiles_x),
                tile(((mx + rx) / ts).ceil(), tiles_x),
                tile(((my - ry) / ts).floor(), tiles_y),
                tile(((my + ry) / ts).ceil(), tiles_y),
            ];
            let _ = (wf, hf);
            let s = Splat2d {
                mx,
                my,
                a: p.conic[0],
                b: p.conic[1],
                c: p.conic[2],
                opac: p.opacity_eff,
                col: p.color,
                z: p.depth,
                sigma_cut: (p.opacity_eff / thr).ln() + T::c(1e-2),
                x0,
                x1,
                y0,
                y1,
            };
            (s, rect)
        })
        .collect();
    let mut counts = vec![0usize; n_tiles + 1];
    for (_, r) in &packed {
        for ty in r[2]..r[3] {
            for tx in r[0]..r[1] {
                counts[ty * tiles_x + tx + 1] += 1;
            }
        }
    }
    for t in 0..n_tiles {
        counts[t + 1] += counts[t];
    }
    let offsets = counts;
    let mut cursor = offsets.clone();
    let mut ids = vec![0u32; offsets[n_tiles]];
    // Written in index order, so an index tie-break below reproduces a stable sort.
    for (vi, (_, r)) in packed.iter().enumerate() {
        for ty in r[2]..r[3] {
            for tx in r[0]..r[1] {
                let t = ty * tiles_x + tx;
                ids[cursor[t]] = vi as u32;
                cursor[t] += 1;
            }
        }
    }
    let splats: Vec<Splat2d<T>> = packed.into_iter().map(|(s, _)| s).collect();
    {
        let mut segs: Vec<&mut [u32]> = Vec::with_capacity(n_tiles);
        let mut rest: &mut [u32] = &mut ids;
        for t in 0..n_tiles {
            let (seg, tail) = rest.split_at_mut(offsets[t + 1] - offsets[t]);
            segs.push(seg);
            rest = tail;
        }
        segs.par_iter_mut().for_each(|seg| {
            seg.sort_unstable_by(|&i, &j| {
                let (zi, zj) = (splats[i as usize].z, splats[j as usize].z);
                zi.partial_cmp(&zj)
                    .unwrap_or(std::cmp::Ordering::Equal)
                    .then(i.cmp(&j))
            });
        });
    }
    TileBins {
        tile_size,
        tiles_x,
        tiles_y,
        offsets,
        ids,
        splats,
        gauss_of,
    }
}

/// Alpha of a splat at a pixel centre, or `None` when gsplat skips the pair.
/// Returns (alpha, vis = exp(-sigma), dx, dy, clamped).
#[inline(always)]
pub(crate) fn eval_alpha<T: Real>(s: &Splat2d<T>, px: T, py: T) -> Option<(T, T, T, T, bool)> {
    let dx = s.mx - px;
    let dy = s.my - py;
    let sigma = T::c(0.5) * (s.a * dx * dx + s.c * dy * dy) + s.b * dx * dy;
    if sigma < T::zero() || sigma > s.sigma_cut {
        return None;
    }
    let vis = (-sigma).exp();
    let raw = s.opac * vis;
    let amax = T::c(ALPHA_MAX);
    let clamped = raw > amax;
    let alpha = if clamped { amax } else { raw };
    if alpha < T::c(ALPHA_THRESHOLD) {
        return None;
    }
    Some((alpha, vis, dx, dy, clamped))
}

/// Forward output of one tile.
struct TileOut<T> {
    color: Vec<[T; 4]>,
    t_final: Vec<T>,
    n_contrib: Vec<u32>,
    last: Vec<u32>,
}

/// Per-pixel results of the forward pass, `[H, W]` row-major.
#[derive(Clone, Debug, Default)]
pub struct RasterOut<T> {
    /// rgb and accumulated depth (no background yet).
    pub(crate) color: Vec<[T; 4]>,
    pub(crate) t_final: Vec<T>,
    pub(crate) n_contrib: Vec<u32>,
    /// Number of entries of the tile list up to and including the last composited one.
    pub(crate) last: Vec<u32>,
}

#[inline(always)]
fn tile_rect(bins_ts: usize, tiles_x: usize, t: usize, w: usize, h: usize) -> (usize, usize, usize, usize) {
    let tx = t % tiles_x;
    let ty = t / tiles_x;
    let x0 = tx * bins_ts;
    let y0 = ty * bins_ts;
    (x0, (x0 + bins_ts).min(w), y0, (y0 + bins_ts).min(h))
}

/// Composites every tile front to back.
pub(crate) fn rasterize_forward<T: Real>(bins: &TileBins<T>, width: usize, height: usize) -> RasterOut<T> {
    let n_tiles = bins.tiles_x * bins.tiles_y;
    let t_stop = T::c(T_STOP);
    let tiles: Vec<TileOut<T>> = (0..n_tiles)
        .into_par_iter()
        .map(|t| {
            let (x0, x1, y0, y1) = tile_rect(bins.tile_size, bins.tiles_x, t, width, height);
            let tw = x1 - x0;
            let n_px = tw * (y1 - y0);
            let mut out = TileOut {
                color: vec![[T::zero(); 4]; n_px],
                t_final: vec![T::one(); n_px],
                n_contrib: vec![0; n_px],
                last: vec![0; n_px],
            };
            let mut done = vec![false; n_px];
            let mut n_done = 0usize;
            let seg = &bins.ids[bins.offsets[t]..bins.offsets[t + 1]];
            for (li, &vid) in seg.iter().enumerate() {
                let s = &bins.splats[vid as usize];
                let sx0 = (s.x0 as usize).max(x0);
                let sx1 = ((s.x1 + 1) as usize).min(x1);
                let sy0 = (s.y0 as usize).max(y0);
                let sy1 = ((s.y1 + 1) as usize).min(y1);
                for py in sy0..sy1 {
                    let pyc = T::c(py as f64 + 0.5);
                    let row = (py - y0) * tw;
                    for px in sx0..sx1 {
                        let p = row + px - x0;
                        if done[p] {
                            continue;
                        }
                        let Some((alpha, _, _, _, _)) = eval_alpha(s, T::c(px as f64 + 0.5), pyc) else {
                            continue;
                        };
                        let tt = out.t_final[p];
                        let next_t = tt * (T::one() - alpha);
                        if next_t <= t_stop {
                            done[p] = true;
                            n_done += 1;
                            continue;
                        }
                        let w = alpha * tt;
                        let acc = &mut out.color[p];
                        acc[0] = acc[0] + s.col[0] * w;
                        acc[1] = acc[1] + s.col[1] * w;
                        acc[2] = acc[2] + s.col[2] * w;
                        acc[3] = acc[3] + s.z * w;
                        out.t_final[p] = next_t;
                        out.n_contrib[p] += 1;
                        out.last[p] = li as u32 + 1;
                    }
                }
                if n_done == n_px {
                    break;
                }
            }
            out
        })
        .collect();
    let n = width * height;
    let mut res = RasterOut {
        color: vec![[T::zero(); 4]; n],
        t_final: vec![T::one(); n],
        n_contrib: vec![0; n],
        last: vec![0; n],
    };
    for (t, to) in tiles.into_iter().enumerate() {
        let (x0, x1, y0, y1) = tile_rect(bins.tile_size, bins.tiles_x, t, width, height);
        let tw = x1 - x0;
        for py in y0..y1 {
            let src = (py - y0) * tw;
            let dst = py * width + x0;
            res.color[dst..dst + tw].copy_from_slice(&to.color[src..src + tw]);
            res.t_final[dst..dst + tw].copy_from_slice(&to.t_final[src..src + tw]);
            res.n_contrib[dst..dst + tw].copy_from_slice(&to.n_contrib[src..src + tw]);
            res.last[dst..dst + tw].copy_from_slice(&to.last[src..src + tw]);
        }
    }
    res
}

/// Gradient with respect to a packed splat's screen-space quantities, one per tile intersection.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct SplatGrad<T> {
    pub mean2d: [T; 2],
    pub conic: [T; 3],
    pub opac: T,
    pub col: [T; 3],
    pub z: T,
}

impl<T: Real> SplatGrad<T> {
    #[inline(always)]
    pub(crate) fn add(&mut self, o: &SplatGrad<T>) {
        self.mean2d[0] = self.mean2d[0] + o.mean2d[0];
        self.mean2d[1] = self.mean2d[1] + o.mean2d[1];
        for k in 0..3 {
            self.conic[k] = self.conic[k] + o.conic[k];
            self.col[k] = self.col[k] + o.col[k];
        }
        self.opac = self.opac + o.opac;
        self.z = self.z + o.z;
    }
}

/// Reverse sweep over every tile. `v_color`: `[H*W]` of (d/d rgb, d/d depth); `v_alpha`: `[H*W]`.
/// Returns per-splat gradients summed over tiles in tile order (deterministic for any thread count).
pub(crate) fn rasterize_backward<T: Real>(
    bins: &TileBins<T>,
    fwd: &RasterOut<T>,
    background: [T; 3],
    v_color: &[[T; 4]],
    v_alpha: &[T],
    width: usize,
    height: usize,
) -> Vec<SplatGrad<T>> {
    let n_tiles = bins.tiles_x * bins.tiles_y;
    let per_tile: Vec<Vec<SplatGrad<T>>> = (0..n_tiles)
        .into_par_iter()
        .map(|t| {
            let (x0, x1, y0, y1) = tile_rect(bins.tile_size, bins.tiles_x, t, width, height);
            let tw = x1 - x0;
            let n_px = tw * (y1 - y0);
            let seg = &bins.ids[bins.offsets[t]..bins.offsets[t + 1]];
            let mut grads = vec![SplatGrad::default(); seg.len()];
            let mut tt = vec![T::one(); n_px];
            let mut buf = vec![[T::zero(); 4]; n_px];
            let mut last = vec![0u32; n_px];
            let mut bg_term = vec![T::zero(); n_px];
            let mut max_last = 0u32;
            for py in y0..y1 {
                for px in x0..x1 {
                    let p = (py - y0) * tw + px - x0;
                    let g = py * width + px;
                    tt[p] = fwd.t_final[g];
                    last[p] = fwd.last[g];
                    max_last = max_last.max(last[p]);
                    let vc = v_color[g];
                    // d/d alpha_i of T_final (alpha channel and background), divided by (1 - alpha_i) later.
                    bg_term[p] = fwd.t_final[g]
                        * (v_alpha[g]
                            - (background[0] * vc[0] + background[1] * vc[1] + background[2] * vc[2]));
                }
            }
            let one = T::one();
            let half = T::c(0.5);
            for li in (0..max_last as usize).rev() {
                let s = &bins.splats[seg[li] as usize];
                let sx0 = (s.x0 as usize).max(x0);
                let sx1 = ((s.x1 + 1) as usize).min(x1);
                let sy0 = (s.y0 as usize).max(y0);
                let sy1 = ((s.y1 + 1) as usize).min(y1);
                let mut gs = SplatGrad::default();
                for py in sy0..sy1 {
                    let pyc = T::c(py as f64 + 0.5);
                    let row = (py - y0) * tw;
                    for px in sx0..sx1 {
                        let p = row + px - x0;
                        if li as u32 >= last[p] {
                            continue;
                        }
                        let Some((alpha, vis, dx, dy, clamped)) =
                            eval_alpha(s, T::c(px as f64 + 0.5), pyc)
                        else {
                            continue;
                        };
                        let g = py * width + px;
                        let vc = v_color[g];
                        let ra = one / (one - alpha);
                        let t_i = tt[p] * ra;
                        tt[p] = t_i;
                        let fac = alpha * t_i;
                        gs.col[0] = gs.col[0] + fac * vc[0];
                        gs.col[1] = gs.col[1] + fac * vc[1];
                        gs.col[2] = gs.col[2] + fac * vc[2];
                        gs.z = gs.z + fac * vc[3];
                        let b = &mut buf[p];
                        let feat = [s.col[0], s.col[1], s.col[2], s.z];
                        let mut v_al = bg_term[p] * ra;
                        for k in 0..4 {
                            v_al = v_al + (feat[k] * t_i - b[k] * ra) * vc[k];
                            b[k] = b[k] + feat[k] * fac;
                        }
                        if !clamped {
                            gs.opac = gs.opac + vis * v_al;
                            let v_sigma = -s.opac * vis * v_al;
                            gs.conic[0] = gs.conic[0] + half * dx * dx * v_sigma;
                            gs.conic[1] = gs.conic[1] + dx * dy * v_sigma;
                            gs.conic[2] = gs.conic[2] + half * dy * dy * v_sigma;
                            gs.mean2d[0] = gs.mean2d[0] + (s.a * dx + s.b * dy) * v_sigma;
                            gs.mean2d[1] = gs.mean2d[1] + (s.b * dx + s.c * dy) * v_sigma;
                        }
                    }
                }
                grads[li] = gs;
            }
            grads
        })
        .collect();
    let mut out = vec![SplatGrad::default(); bins.splats.len()];
    for (t, grads) in per_tile.iter().enumerate() {
        let seg = &bins.ids[bins.offsets[t]..bins.offsets[t + 1]];
        for (li, g) in grads.iter().enumerate() {
            out[seg[li] as usize].add(g);
        }
    }
    out
}
