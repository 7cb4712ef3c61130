//! Tile rasterizer: one global depth sort of the visible Gaussians, bucketing by tile row, and
//! front-to-back compositing (forward) and its reverse sweep (backward), parallel over tile rows
//! with rayon. gsplat 1.5.3 `RasterizeToPixels3DGSFwd.cu` / `...Bwd.cu` semantics
//! (`shared/fixtures/raster/README.md`, conventions 6 and 7).
//!
//! Per tile, Gaussians are visited in ascending depth (ties by index, as CUB's stable radix sort
//! gives) and each one only touches the pixel blocks of its opacity-aware box (the bounding box
//! of its alpha >= 1/255 ellipse with a margin, [`pixel_box_half`]): outside the ellipse alpha <
//! 1/255 by construction and the lane is skipped, so a pixel sees exactly the sequence that a
//! per-pixel loop over all visible Gaussians would see, and the tile size cannot change a pixel's
//! value. Pixels are processed in blocks of `LANES`
//! with fixed-width, branch-free lane loops; `simd::multiversion!` compiles them per instruction
//! set with identical results.

#[cfg(target_arch = "x86_64")]
mod avx2;

use crate::project::{Projected, ALPHA_THRESHOLD};
use crate::scalar::Real;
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

/// Visible Gaussians packed for the kernels and bucketed by tile row in depth order. The per-tile
/// lists are built on the fly by the row workers (in reused scratch memory), so no array of all
/// (tile, Gaussian) intersections is ever allocated.
#[derive(Clone, Debug, Default)]
pub struct TileBins<T> {
    pub(crate) tile_size: usize,
    pub(crate) tiles_x: usize,
    pub(crate) tiles_y: usize,
    /// Packed visible Gaussians, front to back (by depth, ties by Gaussian index).
    pub(crate) splats: Vec<Splat2d<T>>,
    /// Tile rectangle `[tx0, tx1, ty0, ty1)` of each packed splat.
    pub(crate) rects: Vec<[u32; 4]>,
    /// Gaussian index of each packed splat.
    pub(crate) gauss_of: Vec<u32>,
    /// For each tile row, the packed splats that touch it, front to back (ties by index).
    pub(crate) by_row: Vec<Vec<u32>>,
    /// Number of (tile, Gaussian) intersections.
    pub(crate) n_isect: usize,
}

impl<T> TileBins<T> {
    /// Number of (tile, Gaussian) intersections.
    pub fn num_intersections(&self) -> usize {
        self.n_isect
    }
}

/// How many entries ahead the gathers by depth order ([`RowLists::build`], the packing in
/// [`bin_tiles`]) prefetch: the entries they read are scattered over the whole array (depth
/// order is unrelated to screen position), and a miss each was a sixth of a forward.
const PREFETCH_AHEAD: usize = 48;

/// Hints the CPU to fetch `v[i]` into the cache (nothing when `i` is out of bounds, or off
/// x86-64). Only a hint: it changes no value.
#[inline(always)]
fn prefetch<V>(v: &[V], i: usize) {
    #[cfg(target_arch = "x86_64")]
    if let Some(x) = v.get(i) {
        // SAFETY: `x` is a valid reference; a prefetch never faults and writes nothing.
        #[allow(unsafe_code)]
        unsafe {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            let p = (x as *const V).cast::<i8>();
            // Both ends: an element of 56-60 bytes often straddles two cache lines.
            _mm_prefetch::<{ _MM_HINT_T0 }>(p);
            _mm_prefetch::<{ _MM_HINT_T0 }>(p.wrapping_add(std::mem::size_of::<V>() - 1));
        }
    }
}

/// Per-thread scratch: the ids of the splats of one tile row, one list per tile. The kernels read
/// the packed splats in place through them ([`Seg`]): copying each 60-byte splat into every
/// tile's list was a tenth of a 1M-Gaussian forward and a third of its rasterize phase.
struct RowLists {
    ids: Vec<Vec<u32>>,
}

impl RowLists {
    fn new() -> Self {
        RowLists { ids: Vec::new() }
    }

    /// Fills the lists of tile row `ty` (depth order preserved).
    fn build<T>(&mut self, bins: &TileBins<T>, ty: usize) {
        let nx = bins.tiles_x;
        self.ids.resize_with(nx, Vec::new);
        for list in &mut self.ids {
            list.clear();
        }
        let row = &bins.by_row[ty];
        for (i, &vi) in row.iter().enumerate() {
            if let Some(&ahead) = row.get(i + PREFETCH_AHEAD) {
                prefetch(&bins.rects, ahead as usize);
            }
            let r = bins.rects[vi as usize];
            for tx in r[0] as usize..r[1] as usize {
                self.ids[tx].push(vi);
            }
        }
    }
}

/// One tile's list for the kernels: the packed splats `splats[ids[0]], splats[ids[1]],
/// ...`, front to back.
#[derive(Clone, Copy)]
pub(crate) struct Seg<'a, T> {
    pub splats: &'a [Splat2d<T>],
    pub ids: &'a [u32],
}

/// gsplat's tile range of a projected splat, `[tx0, tx1, ty0, ty1)`: `[floor((m - r) / ts),
/// ceil((m + r) / ts))` clamped to the grid.
#[inline(always)]
fn tile_range<T: Real>(
    p: &Projected<T>,
    tile_size: usize,
    tiles_x: usize,
    tiles_y: usize,
) -> [u32; 4] {
    let ts = T::c(tile_size as f64);
    let rx = T::c(p.radii[0] as f64);
    let ry = T::c(p.radii[1] as f64);
    let [mx, my] = p.mean2d;
    let (nx, ny) = (tiles_x as i32, tiles_y as i32);
    [
        floor_clamped((mx - rx) / ts, 0, nx) as u32,
        ceil_clamped((mx + rx) / ts, 0, nx) as u32,
        floor_clamped((my - ry) / ts, 0, ny) as u32,
        ceil_clamped((my + ry) / ts, 0, ny) as u32,
    ]
}

/// `floor(v)` clamped to `[lo, hi]`, without libm's `floorf` call (baseline x86-64 has no
/// rounding instruction; the calls were a twentieth of binning a 1M-Gaussian scene): clamping
/// to integers first changes no result (`floor` is monotone and fixes integers), and then the
/// truncation `as i32` is exact and one compare corrects it for negative fractions. A NaN
/// clamps to `lo`, as `v.floor().max(lo)` does.
#[inline(always)]
pub(crate) fn floor_clamped<T: Real>(v: T, lo: i32, hi: i32) -> i32 {
    let v = v.max(T::c(lo as f64)).min(T::c(hi as f64));
    let t = v.to_i32_sat();
    if T::c(t as f64) > v {
        t - 1
    } else {
        t
    }
}

/// `ceil(v)` clamped to `[lo, hi]`, as [`floor_clamped`].
#[inline(always)]
pub(crate) fn ceil_clamped<T: Real>(v: T, lo: i32, hi: i32) -> i32 {
    let v = v.max(T::c(lo as f64)).min(T::c(hi as f64));
    let t = v.to_i32_sat();
    if T::c(t as f64) < v {
        t + 1
    } else {
        t
    }
}

/// The tiles (`[tiles_y * tiles_x]`, row-major) that the visible splats of `proj` touch.
pub(crate) fn touched_tiles<T: Real>(
    proj: &[Projected<T>],
    width: usize,
    height: usize,
    tile_size: usize,
) -> Vec<bool> {
    let (tiles_x, tiles_y) = (width.div_ceil(tile_size), height.div_ceil(tile_size));
    let mut t = vec![false; tiles_x * tiles_y];
    for p in proj.iter().filter(|p| p.visible()) {
        let r = tile_range(p, tile_size, tiles_x, tiles_y);
        for ty in r[2]..r[3] {
            for tx in r[0]..r[1] {
                t[ty as usize * tiles_x + tx as usize] = true;
            }
        }
    }
    t
}

/// The visible splats of `proj` whose tile range meets a tile marked in `tiles` (from
/// [`touched_tiles`]), in their order: binned, they give exactly the lists of those tiles.
pub(crate) fn meeting_tiles<T: Real>(
    proj: &[Projected<T>],
    tiles: &[bool],
    width: usize,
    height: usize,
    tile_size: usize,
) -> Vec<Projected<T>> {
    let (tiles_x, tiles_y) = (width.div_ceil(tile_size), height.div_ceil(tile_size));
    // Summed-area table of the marked tiles: a rectangle query per splat in O(1).
    let iw = tiles_x + 1;
    let mut sat = vec![0u32; iw * (tiles_y + 1)];
    for ty in 0..tiles_y {
        let mut row = 0u32;
        for tx in 0..tiles_x {
            row += u32::from(tiles[ty * tiles_x + tx]);
            sat[(ty + 1) * iw + tx + 1] = sat[ty * iw + tx + 1] + row;
        }
    }
    proj.par_iter()
        .with_min_len(4096)
        .filter(|p| {
            if !p.visible() {
                return false;
            }
            let [x0, x1, y0, y1] = tile_range(p, tile_size, tiles_x, tiles_y).map(|v| v as usize);
            x0 < x1
                && y0 < y1
                && sat[y1 * iw + x1] + sat[y0 * iw + x0] > sat[y0 * iw + x1] + sat[y1 * iw + x0]
        })
        .copied()
        .collect()
}

/// The visible Gaussians' indices sorted by (depth, index), built and sorted on every core:
/// z >= near > 0, so a depth's bit pattern orders like its value, and the index breaks exact
/// ties as CUB's stable radix sort does. For `f32` the key is one `u64` (the depth's `f32` bits
/// over the index; an `f32` widens to `f64` exactly, so the order is the `f64` one): half the
/// bytes of the `(u64, u32)` pairs that `f64` sorts.
fn depth_order<T: Real>(proj: &[Projected<T>]) -> Vec<u32> {
    let visible = proj.par_iter().enumerate().filter(|(_, p)| p.visible());
    if std::mem::size_of::<T>() == 4 {
        let mut keys: Vec<u64> = visible
            .map(|(i, p)| (u64::from((p.depth.f64() as f32).to_bits()) << 32) | i as u64)
            .collect();
        keys.par_sort_unstable();
        keys.par_iter().map(|&k| k as u32).collect()
    } else {
        let mut keys: Vec<(u64, u32)> = visible
            .map(|(i, p)| (p.depth.f64().to_bits(), i as u32))
            .collect();
        keys.par_sort_unstable();
        keys.par_iter().map(|&(_, i)| i).collect()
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
    // One global sort of the visible Gaussians by (depth, index); everything below visits
    // splats in this order, so every tile list comes out sorted.
    let gauss_of = depth_order(proj);
    let thr = T::c(ALPHA_THRESHOLD);
    // Packed splats and their tile rectangles [tx0, tx1) x [ty0, ty1), front to back: the row
    // lists below and the row workers' per-tile lists then read them in order instead of
    // gathering by depth across the whole array (those cache misses were a sixth of a forward
    // at 100k Gaussians), and no second, unsorted copy is ever held.
    let (splats, rects): (Vec<Splat2d<T>>, Vec<[u32; 4]>) = (0..gauss_of.len())
        .into_par_iter()
        .with_min_len(1024)
        .map(|i| {
            if let Some(&ahead) = gauss_of.get(i + PREFETCH_AHEAD) {
                prefetch(proj, ahead as usize);
            }
            let p = &proj[gauss_of[i] as usize];
            let sigma_cut = (p.opacity_eff / thr).kln() + T::c(1e-2);
            let [hx, hy] = pixel_box_half(p, sigma_cut);
            let [mx, my] = p.mean2d;
            // Pixel centres j + 0.5 within [mx - hx, mx + hx] x [my - hy, my + hy].
            let (wl, hl) = (width as i32 - 1, height as i32 - 1);
            let half = T::c(0.5);
            let x0 = ceil_clamped(mx - hx - half, 0, wl);
            let x1 = floor_clamped(mx + hx - half, -1, wl);
            let y0 = ceil_clamped(my - hy - half, 0, hl);
            let y1 = floor_clamped(my + hy - half, -1, hl);
            let rect = tile_range(p, tile_size, tiles_x, tiles_y);
            let s = Splat2d {
                mx,
                my,
                a: p.conic[0],
                b: p.conic[1],
                c: p.conic[2],
                opac: p.opacity_eff,
                col: p.color,
                z: p.depth,
                sigma_cut,
                x0,
                x1,
                y0,
                y1,
            };
            (s, rect)
        })
        .unzip();
    // Bucket by tile row (tiles of one row are contiguous in the lists), then bin rows in
    // parallel, each writing only its own slice.
    let by_row = bucket_rows(&rects, tiles_y);
    let n_isect = by_row
        .par_iter()
        .map(|list| {
            list.iter()
                .map(|&vi| (rects[vi as usize][1] - rects[vi as usize][0]) as usize)
                .sum::<usize>()
        })
        .sum();
    TileBins {
        tile_size,
        tiles_x,
        tiles_y,
        splats,
        rects,
        gauss_of,
        by_row,
        n_isect,
    }
}

/// Half-widths `[hx, hy]` of the pixel box of a visible splat: every pixel centre outside
/// `mean2d +- [hx, hy]` has sigma above `sigma_cut`, so the kernels' lane test fails there and
/// skipping it changes no pixel.
///
/// At horizontal offset dx, sigma is at least `dx^2 / (2 Sxx)` (its minimum over dy; S = the
/// inverse of the conic), so the box of the ellipse sigma <= cut is `sqrt(2 cut Sxx)` wide each
/// side. It is widened by 1 % and 0.01 px, which puts sigma at its edge more than 2 % above the
/// cut, far beyond the rounding of the kernels' sigma for a conic of condition number up to 100;
/// a conic worse conditioned than that (its determinant loses digits) keeps the old box, the
/// integer radius plus a pixel, as does any box the formula would make wider. For the
/// feed-forward scenes' sub-pixel Gaussians (radius 1-2) that box spans 5-7 pixel rows where
/// the ellipse meets 2-3, and every row is a block evaluation per splat.
#[inline(always)]
fn pixel_box_half<T: Real>(p: &Projected<T>, sigma_cut: T) -> [T; 2] {
    let one = T::one();
    let old = [T::c(p.radii[0] as f64) + one, T::c(p.radii[1] as f64) + one];
    let [a, b, c] = p.conic;
    let ac = a * c;
    let det = ac - b * b;
    // Also false for NaN.
    let usable = det > T::c(1e-2) * ac && sigma_cut > T::zero();
    if !usable {
        return old;
    }
    let widen = |s: T| (T::c(2.0) * sigma_cut * s).sqrt() * T::c(1.01) + T::c(1e-2);
    let (sxx, syy) = (c / det, a / det);
    [widen(sxx).min(old[0]), widen(syy).min(old[1])]
}

/// For each tile row, the indices of the `rects` (`[tx0, tx1, ty0, ty1)`) that cover it, in
/// increasing order: chunks of the splats bucketed on every core, then each row's pieces joined
/// in chunk order.
fn bucket_rows(rects: &[[u32; 4]], tiles_y: usize) -> Vec<Vec<u32>> {
    let chunk = rects
        .len()
        .div_ceil(4 * rayon::current_num_threads())
        .max(16_384);
    let pieces: Vec<Vec<Vec<u32>>> = rects
        .par_chunks(chunk)
        .enumerate()
        .map(|(c, part)| {
            let mut rows: Vec<Vec<u32>> = vec![Vec::new(); tiles_y];
            for (j, r) in part.iter().enumerate() {
                if r[0] < r[1] {
                    for ty in r[2]..r[3] {
                        rows[ty as usize].push((c * chunk + j) as u32);
                    }
                }
            }
            rows
        })
        .collect();
    (0..tiles_y)
        .into_par_iter()
        .map(|ty| {
            let mut row = Vec::with_capacity(pieces.iter().map(|p| p[ty].len()).sum());
            for p in &pieces {
                row.extend_from_slice(&p[ty]);
            }
            row
        })
        .collect()
}

/// sigma of a splat at offset (dx, dy) = mean2d - pixel centre; `cdd` = `c * dy * dy`.
/// Every path (tile forward, backward, reference) evaluates it with this exact expression, so
/// their discrete decisions agree bit for bit.
#[inline(always)]
pub(crate) fn sigma_of<T: Real>(s: &Splat2d<T>, dx: T, dy: T, cdd: T) -> T {
    T::c(0.5) * (s.a * dx * dx + cdd) + s.b * dx * dy
}

/// exp(-sigma) for sigma clamped to [0, 87] (outside that range the pair is skipped anyway).
#[inline(always)]
pub(crate) fn vis_of<T: Real>(sigma: T) -> T {
    (-(sigma.max(T::zero()).min(T::c(87.0)))).kexp_in_range()
}

/// gsplat's skip test and the 0.999 clamp: `None` when the pair is skipped, else
/// (alpha, clamped).
#[inline(always)]
pub(crate) fn decide<T: Real>(s: &Splat2d<T>, sigma: T, vis: T) -> Option<(T, bool)> {
    if sigma < T::zero() || sigma > s.sigma_cut {
        return None;
    }
    let raw = s.opac * vis;
    let amax = T::c(ALPHA_MAX);
    let clamped = raw > amax;
    let alpha = if clamped { amax } else { raw };
    if alpha < T::c(ALPHA_THRESHOLD) {
        return None;
    }
    Some((alpha, clamped))
}

/// Lanes of a pixel block: a tile row is processed in blocks of `LANES` adjacent pixels with
/// fixed-trip-count, branch-free loops that the compiler vectorises. Lanes outside the splat's
/// ellipse fail the sigma test by construction; lanes outside the image are masked.
pub(crate) const LANES: usize = 8;

/// Forward state of one block of pixels. `repr(C, align(32))` puts every lane array of an
/// `f32` block on a 32-byte boundary, which the AVX2 step's volatile loads need.
#[derive(Clone, Copy)]
#[repr(C, align(32))]
struct FwdBlock<T> {
    r: [T; LANES],
    g: [T; LANES],
    b: [T; LANES],
    d: [T; LANES],
    t: [T; LANES],
    /// Camera z of the Gaussian that took the transmittance to 0.5 or below (0 until then).
    med: [T; LANES],
    /// 1 once the lane stopped (lanes outside the image start stopped).
    done: [u32; LANES],
    n_contrib: [u32; LANES],
    last: [u32; LANES],
    /// Lanes not yet stopped: a block with none left is skipped before any evaluation.
    n_live: u32,
}

/// Per-pixel results of the forward pass, `[H, W]` row-major.
#[derive(Clone, Debug, Default)]
pub struct RasterOut<T> {
    /// rgb and accumulated depth (no background yet).
    pub(crate) color: Vec<[T; 4]>,
    pub(crate) t_final: Vec<T>,
    /// Median depth: camera z of the Gaussian at which the transmittance first reaches 0.5
    /// (0 where it never does).
    pub(crate) median: Vec<T>,
    pub(crate) n_contrib: Vec<u32>,
    /// Number of entries of the tile list up to and including the last composited one.
    pub(crate) last: Vec<u32>,
}

/// Pixel rectangle `[x0, x1) x [y0, y1)` of tile `t`.
#[inline(always)]
fn tile_rect(
    ts: usize,
    tiles_x: usize,
    t: usize,
    w: usize,
    h: usize,
) -> (usize, usize, usize, usize) {
    let x0 = (t % tiles_x) * ts;
    let y0 = (t / tiles_x) * ts;
    (x0, (x0 + ts).min(w), y0, (y0 + ts).min(h))
}

/// Pixel-centre coordinates of one tile, computed once per tile instead of once per
/// (splat, block): `cols[blk][k]` is the centre `x0 + blk * LANES + k + 0.5` of lane `k` of block
/// `blk` and `rows[py - y0]` that of row `py`, with the same float operations as before the
/// hoisting (`(column + 0.5) + k`), so every sigma keeps its bits.
struct TileCentres<T> {
    cols: Vec<[T; LANES]>,
    rows: Vec<T>,
}

impl<T: Real> TileCentres<T> {
    fn new((x0, _, y0, y1): (usize, usize, usize, usize), bpr: usize) -> Self {
        let half = T::c(0.5);
        let ks = lane_offsets::<T>();
        TileCentres {
            cols: (0..bpr)
                .map(|blk| {
                    let base = T::c((x0 + blk * LANES) as f64) + half;
                    std::array::from_fn(|k| base + ks[k])
                })
                .collect(),
            rows: (y0..y1).map(|py| T::c(py as f64) + half).collect(),
        }
    }
}

/// Calls `f(py, blk, dy, c*dy*dy)` for every block of the tile `(x0, x1, y0, y1)` that the
/// splat's pixel box meets, rows in order. The box is the ellipse's bounding box; its corner
/// lanes fail the sigma test in the kernels, so walking the box instead of the exact ellipse
/// span changes no pixel, and it costs no square roots, divisions or float-to-int conversions
/// per row (measured faster: docs/BENCHMARKS.md, 2026-12-21).
#[inline(always)]
fn for_each_block<T: Real>(
    s: &Splat2d<T>,
    (x0, x1, y0, y1): (usize, usize, usize, usize),
    rows: &[T],
    mut f: impl FnMut(usize, usize, T, T),
) {
    let (sy0, sy1) = (
        (s.y0.max(0) as usize).max(y0),
        ((s.y1 + 1).max(0) as usize).min(y1),
    );
    let (lo, hi) = (s.x0.max(x0 as i32), s.x1.min(x1 as i32 - 1));
    if lo > hi {
        return;
    }
    let (b0, b1) = ((lo as usize - x0) / LANES, (hi as usize - x0) / LANES + 1);
    for py in sy0..sy1 {
        let dy = s.my - rows[py - y0];
        let cdd = s.c * dy * dy;
        for blk in b0..b1 {
            f(py, blk, dy, cdd);
        }
    }
}

/// `[0, 1, ..., LANES-1]` in `T`.
#[inline(always)]
fn lane_offsets<T: Real>() -> [T; LANES] {
    std::array::from_fn(|k| T::c(k as f64))
}

/// Whether any lane of an evaluated block passes gsplat's skip test.
#[inline(always)]
fn any_pass<T: Real>(s: &Splat2d<T>, sig: &[T; LANES], vis: &[T; LANES]) -> bool {
    let amax = T::c(ALPHA_MAX);
    let thr = T::c(ALPHA_THRESHOLD);
    let mut any = false;
    for k in 0..LANES {
        let raw = s.opac * vis[k];
        let alpha = if raw > amax { amax } else { raw };
        any |= (sig[k] >= T::zero()) & (sig[k] <= s.sigma_cut) & (alpha >= thr);
    }
    any
}

/// sigma and exp(-sigma) of one splat over a block whose lane centres are `cols`; also
/// returns dx.
#[inline(always)]
fn eval_block<T: Real>(
    s: &Splat2d<T>,
    cols: &[T; LANES],
    dy: T,
    cdd: T,
) -> ([T; LANES], [T; LANES], [T; LANES]) {
    let mut dx = [T::zero(); LANES];
    let mut sig = [T::zero(); LANES];
    let mut vis = [T::zero(); LANES];
    for k in 0..LANES {
        dx[k] = s.mx - cols[k];
        sig[k] = sigma_of(s, dx[k], dy, cdd);
        vis[k] = vis_of(sig[k]);
    }
    (dx, sig, vis)
}

/// One splat composited front to back over one block (gsplat's loop body per lane, written with
/// selects). Returns the number of lanes that hit the transmittance stop. The block's state is
/// copied into locals and the body is cut into short single-purpose lane loops: written as one
/// loop over `o`'s fields, LLVM kept it scalar with branches (about 400 cycles a block on AVX2).
#[inline(always)]
fn composite_block<T: Real>(
    s: &Splat2d<T>,
    sig: &[T; LANES],
    vis: &[T; LANES],
    li1: u32,
    o: &mut FwdBlock<T>,
) -> u32 {
    let amax = T::c(ALPHA_MAX);
    let thr = T::c(ALPHA_THRESHOLD);
    let t_stop = T::c(T_STOP);
    let half = T::c(0.5);
    let zero = T::zero();
    let one = T::one();
    let t0 = o.t;
    // Lane masks as all-ones / zero words, so every loop below is a plain select.
    let mut ok = [0u32; LANES];
    let mut next_t = [zero; LANES];
    for k in 0..LANES {
        let raw = s.opac * vis[k];
        let alpha = if raw > amax { amax } else { raw };
        let pass = (o.done[k] == 0) & (sig[k] >= zero) & (sig[k] <= s.sigma_cut) & (alpha >= thr);
        ok[k] = if pass { u32::MAX } else { 0 };
        next_t[k] = t0[k] * (one - alpha);
    }
    let mut stop = [0u32; LANES];
    let mut contrib = [0u32; LANES];
    let mut w = [zero; LANES];
    for k in 0..LANES {
        let raw = s.opac * vis[k];
        let alpha = if raw > amax { amax } else { raw };
        stop[k] = ok[k] & if next_t[k] <= t_stop { u32::MAX } else { 0 };
        contrib[k] = ok[k] & !stop[k];
        w[k] = if contrib[k] != 0 { alpha * t0[k] } else { zero };
    }
    let feat = [s.col[0], s.col[1], s.col[2], s.z];
    let mut acc = [o.r, o.g, o.b, o.d];
    for (c, &f) in feat.iter().enumerate() {
        for k in 0..LANES {
            acc[c][k] = acc[c][k] + f * w[k];
        }
    }
    [o.r, o.g, o.b, o.d] = acc;
    let mut med = o.med;
    let mut t = t0;
    for k in 0..LANES {
        let crosses = (ok[k] != 0) & (t0[k] > half) & (next_t[k] <= half);
        med[k] = if crosses { s.z } else { med[k] };
        t[k] = if contrib[k] != 0 { next_t[k] } else { t0[k] };
    }
    o.med = med;
    o.t = t;
    let mut stops = 0u32;
    for k in 0..LANES {
        o.done[k] |= stop[k] & 1;
        o.n_contrib[k] += contrib[k] & 1;
        o.last[k] = if contrib[k] != 0 { li1 } else { o.last[k] };
        stops += stop[k] & 1;
    }
    o.n_live -= stops;
    stops
}

/// Forward pass of one tile (inlined into each instruction-set variant, see `simd`).
/// `composite` is [`composite_block`] or an instruction-set copy of it with the same bits.
#[inline(always)]
fn forward_tile<T: Real>(
    seg: Seg<'_, T>,
    (x0, x1, y0, y1): (usize, usize, usize, usize),
    bpr: usize,
    composite: impl Fn(&Splat2d<T>, &[T; LANES], &[T; LANES], u32, &mut FwdBlock<T>) -> u32,
) -> Vec<FwdBlock<T>> {
    let tw = x1 - x0;
    let th = y1 - y0;
    let mut blocks: Vec<FwdBlock<T>> = (0..th * bpr)
        .map(|i| FwdBlock {
            r: [T::zero(); LANES],
            g: [T::zero(); LANES],
            b: [T::zero(); LANES],
            d: [T::zero(); LANES],
            t: [T::one(); LANES],
            med: [T::zero(); LANES],
            done: std::array::from_fn(|k| ((i % bpr) * LANES + k >= tw) as u32),
            n_contrib: [0; LANES],
            last: [0; LANES],
            n_live: (0..LANES).filter(|k| (i % bpr) * LANES + k < tw).count() as u32,
        })
        .collect();
    let n_px = tw * th;
    let mut n_done = 0usize;
    let centres = TileCentres::new((x0, x1, y0, y1), bpr);
    for (li, &vi) in seg.ids.iter().enumerate() {
        // The listed splats are scattered over the packed array (a tile's share of a
        // front-to-back order over the whole image).
        if let Some(&ahead) = seg.ids.get(li + PREFETCH_AHEAD) {
            prefetch(seg.splats, ahead as usize);
        }
        let s = &seg.splats[vi as usize];
        for_each_block(
            s,
            (x0, x1, y0, y1),
            &centres.rows,
            #[inline(always)]
            |py, blk, dy, cdd| {
                let bi = (py - y0) * bpr + blk;
                if blocks[bi].n_live == 0 {
                    return;
                }
                let (_, sig, vis) = eval_block(s, &centres.cols[blk], dy, cdd);
                n_done += composite(s, &sig, &vis, li as u32 + 1, &mut blocks[bi]) as usize;
            },
        );
        if n_done == n_px {
            break;
        }
    }
    blocks
}

crate::simd::multiversion! {
    avx512,
    /// [`forward_tile`] in the best instruction set of the CPU (same operations, same bits).
    fn forward_tile_best<T: Real>(seg: Seg<'_, T>, rect: (usize, usize, usize, usize), bpr: usize) -> Vec<FwdBlock<T>> {
        forward_tile(seg, rect, bpr, composite_block)
    }
}

/// The forward tile kernel at the CPU's level over the splats `ids` of `splats`: for `f32` on
/// AVX2 and above, the hand-written AVX2 compositing of [`avx2`] (same operations, same bits);
/// otherwise [`forward_tile_best`]. `splats` is a `Vec` because only a sized type can be asked
/// whether it holds `f32`.
#[allow(clippy::ptr_arg)]
fn forward_tile_dispatch<T: Real>(
    splats: &Vec<Splat2d<T>>,
    ids: &[u32],
    rect: (usize, usize, usize, usize),
    bpr: usize,
) -> Vec<FwdBlock<T>> {
    #[cfg(target_arch = "x86_64")]
    if crate::simd::level() >= crate::simd::Level::Avx2 {
        let any: &dyn std::any::Any = splats;
        if let Some(splats32) = any.downcast_ref::<Vec<Splat2d<f32>>>() {
            let seg32 = Seg {
                splats: splats32,
                ids,
            };
            // SAFETY: `level` detected the features of the copy called on this CPU.
            #[allow(unsafe_code)]
            let out = unsafe {
                if crate::simd::level() == crate::simd::Level::Avx512 {
                    avx2::forward_tile_f32_avx512(seg32, rect, bpr)
                } else {
                    avx2::forward_tile_f32(seg32, rect, bpr)
                }
            };
            let boxed: Box<dyn std::any::Any> = Box::new(out);
            if let Ok(out) = boxed.downcast::<Vec<FwdBlock<T>>>() {
                return *out;
            }
        }
    }
    forward_tile_best(Seg { splats, ids }, rect, bpr)
}

/// The forward tile kernel alone (`nemosplat bench render`'s last table): one 16x16 tile that
/// `n` faint splats cover completely, so every 8-pixel block of every splat is evaluated and
/// composited (opacity 0.01: no pixel reaches the transmittance stop within a few hundred;
/// corner lanes fail the sigma test as in a real tile). Returns the blocks of one call and the
/// median seconds of `repeats` calls.
pub(crate) fn time_tile_kernel(n: usize, repeats: usize) -> (usize, f64) {
    let ts = 16;
    let bpr = ts / LANES;
    let thr = ALPHA_THRESHOLD as f32;
    let seg: Vec<Splat2d<f32>> = (0..n)
        .map(|i| {
            let f = i as f32 / n.max(1) as f32;
            let opac = 0.01f32;
            Splat2d {
                mx: 7.0 + f,
                my: 8.5 - f,
                a: 0.02 + 0.01 * f,
                b: 0.005,
                c: 0.03,
                opac,
                col: [0.2 + 0.5 * f, 0.4, 0.6 - 0.3 * f],
                z: 1.0 + f,
                sigma_cut: (opac / thr).ln() + 1e-2,
                x0: 0,
                x1: 15,
                y0: 0,
                y1: 15,
            }
        })
        .collect();
    let ids: Vec<u32> = (0..n as u32).collect();
    let mut secs = Vec::with_capacity(repeats);
    for _ in 0..repeats.max(1) {
        let t = std::time::Instant::now();
        let blocks = forward_tile_dispatch(&seg, &ids, (0, ts, 0, ts), bpr);
        secs.push(t.elapsed().as_secs_f64());
        std::hint::black_box(blocks);
    }
    secs.sort_by(|a, b| a.total_cmp(b));
    (n * ts * bpr, secs[secs.len() / 2])
}

/// Composites every tile front to back, in parallel over tile rows, each writing its own band
/// of the output.
pub(crate) fn rasterize_forward<T: Real>(
    bins: &TileBins<T>,
    width: usize,
    height: usize,
) -> RasterOut<T> {
    let n = width * height;
    let res = RasterOut {
        color: vec![[T::zero(); 4]; n],
        t_final: vec![T::one(); n],
        median: vec![T::zero(); n],
        n_contrib: vec![0; n],
        last: vec![0; n],
    };
    rasterize_tiles(bins, width, height, res, None)
}

/// [`rasterize_forward`] of the tiles marked in `only` (all when `None`), the other pixels kept
/// from `res`.
pub(crate) fn rasterize_tiles<T: Real>(
    bins: &TileBins<T>,
    width: usize,
    height: usize,
    mut res: RasterOut<T>,
    only: Option<&[bool]>,
) -> RasterOut<T> {
    let ts = bins.tile_size;
    let bpr = ts.div_ceil(LANES);
    let wanted = |t: usize| only.is_none_or(|m| m[t]);
    let band = ts * width;
    res.color
        .par_chunks_mut(band)
        .zip(res.t_final.par_chunks_mut(band))
        .zip(res.median.par_chunks_mut(band))
        .zip(res.n_contrib.par_chunks_mut(band))
        .zip(res.last.par_chunks_mut(band))
        .enumerate()
        .for_each_init(
            RowLists::new,
            |lists, (ty, ((((color, t_final), median), n_contrib), last))| {
                let row = ty * bins.tiles_x;
                if !(0..bins.tiles_x).any(|tx| wanted(row + tx)) {
                    return;
                }
                lists.build(bins, ty);
                for tx in (0..bins.tiles_x).filter(|&tx| wanted(row + tx)) {
                    let rect = tile_rect(ts, bins.tiles_x, ty * bins.tiles_x + tx, width, height);
                    let blocks = forward_tile_dispatch(&bins.splats, &lists.ids[tx], rect, bpr);
                    let (x0, x1, y0, y1) = rect;
                    for py in y0..y1 {
                        for px in x0..x1 {
                            let (blk, k) = ((px - x0) / LANES, (px - x0) % LANES);
                            let o = &blocks[(py - y0) * bpr + blk];
                            let g = (py - y0) * width + px;
                            color[g] = [o.r[k], o.g[k], o.b[k], o.d[k]];
                            t_final[g] = o.t[k];
                            median[g] = o.med[k];
                            n_contrib[g] = o.n_contrib[k];
                            last[g] = o.last[k];
                        }
                    }
                }
            },
        );
    res
}

/// Per pixel, the Gaussians composited into it and their weights `alpha_i T_i`, front to back:
/// `pixel p` owns entries `offsets[p]..offsets[p + 1]` of `ids` (Gaussian indices) and `weights`.
/// The rendered colour is `sum w_i c_i` over them (plus `T_final` times the background).
#[derive(Clone, Debug, Default)]
pub struct CompositeWeights<T> {
    /// `[H * W + 1]`.
    pub offsets: Vec<usize>,
    pub ids: Vec<u32>,
    pub weights: Vec<T>,
}

/// The compositing weights of every pixel: the forward pass's exact decisions (same sigma,
/// exp, skip test, alpha clamp and transmittance stop, in the same order), written out instead
/// of accumulated. Scalar per pixel; it exists for solvers that need the linear map from colours
/// to pixels for fixed geometry (the oracle's colour fit), not for rendering.
pub(crate) fn composite_weights<T: Real>(
    bins: &TileBins<T>,
    width: usize,
    height: usize,
) -> CompositeWeights<T> {
    let ts = bins.tile_size;
    let amax = T::c(ALPHA_MAX);
    let thr = T::c(ALPHA_THRESHOLD);
    let t_stop = T::c(T_STOP);
    let half = T::c(0.5);
    // Per tile row: the lists of its band's pixels (row-major within the band).
    let bands: Vec<Vec<Vec<(u32, T)>>> = (0..bins.tiles_y)
        .into_par_iter()
        .map_init(RowLists::new, |lists, ty| {
            lists.build(bins, ty);
            let y0 = ty * ts;
            let y1 = (y0 + ts).min(height);
            let mut band: Vec<Vec<(u32, T)>> = vec![Vec::new(); (y1 - y0) * width];
            for tx in 0..bins.tiles_x {
                let (x0, x1, _, _) =
                    tile_rect(ts, bins.tiles_x, ty * bins.tiles_x + tx, width, height);
                let tw = x1 - x0;
                let mut t = vec![T::one(); tw * (y1 - y0)];
                let mut done = vec![false; tw * (y1 - y0)];
                let mut n_done = 0usize;
                for &vi in &lists.ids[tx] {
                    let s = &bins.splats[vi as usize];
                    let gid = bins.gauss_of[vi as usize];
                    let (sx0, sx1) = (
                        (s.x0.max(0) as usize).max(x0),
                        ((s.x1 + 1).max(0) as usize).min(x1),
                    );
                    let (sy0, sy1) = (
                        (s.y0.max(0) as usize).max(y0),
                        ((s.y1 + 1).max(0) as usize).min(y1),
                    );
                    for py in sy0..sy1 {
                        let dy = s.my - (T::c(py as f64) + half);
                        let cdd = s.c * dy * dy;
                        for px in sx0..sx1 {
                            let l = (py - y0) * tw + (px - x0);
                            if done[l] {
                                continue;
                            }
                            let dx = s.mx - (T::c(px as f64) + half);
                            let sg = sigma_of(s, dx, dy, cdd);
                            let raw = s.opac * vis_of(sg);
                            let alpha = if raw > amax { amax } else { raw };
                            if !((sg >= T::zero()) & (sg <= s.sigma_cut) & (alpha >= thr)) {
                                continue;
                            }
                            let next_t = t[l] * (T::one() - alpha);
                            if next_t <= t_stop {
                                done[l] = true;
                                n_done += 1;
                                continue;
                            }
                            band[(py - y0) * width + px].push((gid, alpha * t[l]));
                            t[l] = next_t;
                        }
                    }
                    if n_done == t.len() {
                        break;
                    }
                }
            }
            band
        })
        .collect();
    let mut out = CompositeWeights {
        offsets: Vec::with_capacity(width * height + 1),
        ids: Vec::new(),
        weights: Vec::new(),
    };
    out.offsets.push(0);
    for list in bands.into_iter().flatten() {
        for (g, w) in list {
            out.ids.push(g);
            out.weights.push(w);
        }
        out.offsets.push(out.ids.len());
    }
    out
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
    fn any_nonzero(&self) -> bool {
        let z = T::zero();
        self.mean2d
            .iter()
            .chain(&self.conic)
            .chain(&self.col)
            .any(|&v| v != z)
            || self.opac != z
            || self.z != z
    }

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

/// Backward state of one block of pixels.
#[derive(Clone, Copy)]
struct BwdBlock<T> {
    /// Transmittance, recovered back to front by division as gsplat's backward kernel does.
    t: [T; LANES],
    /// Colour and depth composited behind the current splat.
    buf: [[T; LANES]; 4],
    /// Cotangents of r, g, b, depth.
    v: [[T; LANES]; 4],
    /// T_final * (v_alpha - background . v_rgb).
    bg_term: [T; LANES],
    last: [u32; LANES],
    /// Largest `last` of the block: splats at or beyond it touch none of its lanes.
    max_last: u32,
}

/// Per-lane accumulators of one splat's screen-space gradient.
#[derive(Clone, Copy)]
struct LaneGrad<T> {
    col: [[T; LANES]; 4],
    opac: [T; LANES],
    conic: [[T; LANES]; 3],
    mean: [[T; LANES]; 2],
}

/// One splat's reverse step over one block (gsplat's backward loop body per lane). A function
/// of its own so that its `&mut` arguments carry no-alias information into the lane loops,
/// which then vectorise.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn backward_block<T: Real>(
    s: &Splat2d<T>,
    li: u32,
    dy: T,
    dx: &[T; LANES],
    sig: &[T; LANES],
    vis: &[T; LANES],
    o: &mut BwdBlock<T>,
    lg: &mut LaneGrad<T>,
) {
    let zero = T::zero();
    let one = T::one();
    let half = T::c(0.5);
    let amax = T::c(ALPHA_MAX);
    let thr = T::c(ALPHA_THRESHOLD);
    let feat = [s.col[0], s.col[1], s.col[2], s.z];
    // Written as short single-purpose lane loops so each one vectorises.
    let mut a = [zero; LANES];
    let mut gate = [zero; LANES];
    for k in 0..LANES {
        let sg = sig[k];
        let raw = s.opac * vis[k];
        let clamped = raw > amax;
        let alpha = if clamped { amax } else { raw };
        let ok = (li < o.last[k]) & (sg >= zero) & (sg <= s.sigma_cut) & (alpha >= thr);
        // Skipped lanes use alpha = 0: ra = 1 and every increment is zero.
        a[k] = if ok { alpha } else { zero };
        gate[k] = if ok & !clamped { one } else { zero };
    }
    let mut ra = [zero; LANES];
    let mut fac = [zero; LANES];
    let mut t_i = [zero; LANES];
    let mut v_al = [zero; LANES];
    for k in 0..LANES {
        ra[k] = one / (one - a[k]);
        t_i[k] = o.t[k] * ra[k];
        o.t[k] = t_i[k];
        fac[k] = a[k] * t_i[k];
        v_al[k] = o.bg_term[k] * ra[k];
    }
    for c in 0..4 {
        let f = feat[c];
        let (vc, bc, gc) = (&o.v[c], &mut o.buf[c], &mut lg.col[c]);
        for k in 0..LANES {
            gc[k] = gc[k] + fac[k] * vc[k];
            v_al[k] = v_al[k] + (f * t_i[k] - bc[k] * ra[k]) * vc[k];
            bc[k] = bc[k] + f * fac[k];
        }
    }
    let mut v_sigma = [zero; LANES];
    for k in 0..LANES {
        let va = v_al[k] * gate[k];
        lg.opac[k] = lg.opac[k] + vis[k] * va;
        v_sigma[k] = -s.opac * vis[k] * va;
    }
    let [c0, c1, c2] = &mut lg.conic;
    for k in 0..LANES {
        let d = dx[k];
        c0[k] = c0[k] + half * d * d * v_sigma[k];
        c1[k] = c1[k] + d * dy * v_sigma[k];
        c2[k] = c2[k] + half * dy * dy * v_sigma[k];
    }
    let [m0, m1] = &mut lg.mean;
    for k in 0..LANES {
        let d = dx[k];
        m0[k] = m0[k] + (s.a * d + s.b * dy) * v_sigma[k];
        m1[k] = m1[k] + (s.b * d + s.c * dy) * v_sigma[k];
    }
}

/// Backward pass of one tile (inlined into each instruction-set variant, see `simd`).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn backward_tile<T: Real>(
    seg: Seg<'_, T>,
    fwd: &RasterOut<T>,
    background: [T; 3],
    v_color: &[[T; 4]],
    v_alpha: &[T],
    (x0, x1, y0, y1): (usize, usize, usize, usize),
    width: usize,
    bpr: usize,
) -> Vec<SplatGrad<T>> {
    let zero = T::zero();
    let th = y1 - y0;
    let mut grads = vec![SplatGrad::default(); seg.ids.len()];
    let mut max_last = 0u32;
    // Lanes outside the image keep last = 0, so no splat ever touches them.
    let mut blocks: Vec<BwdBlock<T>> = vec![
        BwdBlock {
            t: [T::one(); LANES],
            buf: [[zero; LANES]; 4],
            v: [[zero; LANES]; 4],
            bg_term: [zero; LANES],
            last: [0; LANES],
            max_last: 0,
        };
        th * bpr
    ];
    for py in y0..y1 {
        for px in x0..x1 {
            let (blk, k) = ((px - x0) / LANES, (px - x0) % LANES);
            let o = &mut blocks[(py - y0) * bpr + blk];
            let g = py * width + px;
            let vc = v_color[g];
            o.t[k] = fwd.t_final[g];
            o.last[k] = fwd.last[g];
            max_last = max_last.max(fwd.last[g]);
            o.max_last = o.max_last.max(fwd.last[g]);
            for c in 0..4 {
                o.v[c][k] = vc[c];
            }
            o.bg_term[k] = fwd.t_final[g]
                * (v_alpha[g]
                    - (background[0] * vc[0] + background[1] * vc[1] + background[2] * vc[2]));
        }
    }
    let centres = TileCentres::new((x0, x1, y0, y1), bpr);
    #[allow(clippy::type_complexity)]
    let mut work: Vec<(usize, T, [T; LANES], [T; LANES], [T; LANES])> =
        Vec::with_capacity(th * bpr);
    for li in (0..max_last as usize).rev() {
        if let Some(behind) = li.checked_sub(PREFETCH_AHEAD) {
            prefetch(seg.splats, seg.ids[behind] as usize);
        }
        let s = &seg.splats[seg.ids[li] as usize];
        let mut lg = LaneGrad {
            col: [[zero; LANES]; 4],
            opac: [zero; LANES],
            conic: [[zero; LANES]; 3],
            mean: [[zero; LANES]; 2],
        };
        // Evaluate every block of the splat first (independent work), then sweep them.
        work.clear();
        for_each_block(
            s,
            (x0, x1, y0, y1),
            &centres.rows,
            #[inline(always)]
            |py, blk, dy, cdd| {
                let bi = (py - y0) * bpr + blk;
                if li as u32 >= blocks[bi].max_last {
                    return;
                }
                let (dx, sig, vis) = eval_block(s, &centres.cols[blk], dy, cdd);
                if any_pass(s, &sig, &vis) {
                    work.push((bi, dy, dx, sig, vis));
                }
            },
        );
        {
            for (bi, dy, dx, sig, vis) in &work {
                backward_block(s, li as u32, *dy, dx, sig, vis, &mut blocks[*bi], &mut lg);
            }
        }
        // Pairwise, as three vector shuffle-and-add steps (a left fold is 7 dependent adds
        // with a lane extract each, per accumulator and splat).
        let sum =
            |v: &[T; LANES]| ((v[0] + v[1]) + (v[2] + v[3])) + ((v[4] + v[5]) + (v[6] + v[7]));
        grads[li] = SplatGrad {
            mean2d: [sum(&lg.mean[0]), sum(&lg.mean[1])],
            conic: [sum(&lg.conic[0]), sum(&lg.conic[1]), sum(&lg.conic[2])],
            opac: sum(&lg.opac),
            col: [sum(&lg.col[0]), sum(&lg.col[1]), sum(&lg.col[2])],
            z: sum(&lg.col[3]),
        };
    }
    grads
}

crate::simd::multiversion! {
    avx2,
    /// [`backward_tile`] in the best instruction set of the CPU (same operations, same bits).
    fn backward_tile_best<T: Real>(
        seg: Seg<'_, T>,
        fwd: &RasterOut<T>,
        background: [T; 3],
        v_color: &[[T; 4]],
        v_alpha: &[T],
        rect: (usize, usize, usize, usize),
        width: usize,
        bpr: usize,
    ) -> Vec<SplatGrad<T>> {
        backward_tile(seg, fwd, background, v_color, v_alpha, rect, width, bpr)
    }
}

/// Reverse sweep over every tile, in parallel over tile rows: one list a tile row of (splat,
/// gradient) in tile order, which [`merge_rows`] sums per splat. `v_color`: `[H*W]` of
/// (d/d rgb, d/d depth); `v_alpha`: `[H*W]`.
pub(crate) fn backward_rows<T: Real>(
    bins: &TileBins<T>,
    fwd: &RasterOut<T>,
    background: [T; 3],
    v_color: &[[T; 4]],
    v_alpha: &[T],
    width: usize,
    height: usize,
) -> Vec<Vec<(u32, SplatGrad<T>)>> {
    let ts = bins.tile_size;
    let bpr = ts.div_ceil(LANES);
    let per_row: Vec<Vec<(u32, SplatGrad<T>)>> = (0..bins.tiles_y)
        .into_par_iter()
        .map_init(RowLists::new, |lists, ty| {
            lists.build(bins, ty);
            let mut out = Vec::new();
            for tx in 0..bins.tiles_x {
                let rect = tile_rect(ts, bins.tiles_x, ty * bins.tiles_x + tx, width, height);
                let seg = Seg {
                    splats: &bins.splats,
                    ids: &lists.ids[tx],
                };
                let grads =
                    backward_tile_best(seg, fwd, background, v_color, v_alpha, rect, width, bpr);
                out.extend(
                    lists.ids[tx]
                        .iter()
                        .copied()
                        .zip(grads)
                        .filter(|(_, g)| g.any_nonzero()),
                );
            }
            out
        })
        .collect();
    per_row
}

/// Per-splat sums of [`backward_rows`]' lists, added in row order (the same order for any
/// number of threads). `n`: the number of splats.
pub(crate) fn merge_rows<T: Real>(
    per_row: &[Vec<(u32, SplatGrad<T>)>],
    n: usize,
) -> Vec<SplatGrad<T>> {
    let mut out = vec![SplatGrad::default(); n];
    for row in per_row {
        for (vi, g) in row {
            out[*vi as usize].add(g);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn check<T: Real + std::fmt::Debug>(v: T, lo: i32, hi: i32) {
        let (l, h) = (T::c(lo as f64), T::c(hi as f64));
        let want_f = v.floor().max(l).min(h).to_i32();
        let want_c = v.ceil().max(l).min(h).to_i32();
        assert_eq!(
            Some(floor_clamped(v, lo, hi)),
            want_f,
            "floor of {v:?} in [{lo}, {hi}]"
        );
        assert_eq!(
            Some(ceil_clamped(v, lo, hi)),
            want_c,
            "ceil of {v:?} in [{lo}, {hi}]"
        );
    }

    /// The libm-free floor and ceil give libm's results clamped, for fractions of both signs,
    /// integers, signed zeros, values beyond the clamp and beyond i32, infinities and NaN.
    #[test]
    fn clamped_floor_and_ceil_are_libms() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let special = [
            0.0,
            -0.0,
            0.5,
            -0.5,
            -1.0,
            1.0,
            -1.5,
            2.999_999,
            -2.999_999,
            1e12,
            -1e12,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
        ];
        for (lo, hi) in [(0, 40), (-1, 319), (0, 0), (-1, -1), (-5, 5)] {
            for &v in &special {
                check(v as f32, lo, hi);
                check(v, lo, hi);
            }
            for _ in 0..20_000 {
                let v: f64 = rng.gen_range(-400.0..400.0);
                check(v as f32, lo, hi);
                check(v, lo, hi);
                let k = rng.gen_range(-400..400) as f64;
                check(k as f32, lo, hi);
                check(k, lo, hi);
            }
        }
    }
}
