//! The forward tile kernel's compositing step for `f32`, written with AVX2 intrinsics. The plain
//! lane loops of [`super::composite_block`] are the reference: LLVM keeps their mix of float and
//! integer lanes scalar, with a branch per lane (about 400 cycles a block). This copy does the
//! same IEEE operations in the same order (no FMA; compares and blends are exact), so every level
//! gives the same bits; `tests/invariance.rs` checks that on every build.
#![allow(unsafe_code)]

use super::{forward_tile, FwdBlock, Seg, Splat2d, ALPHA_MAX, LANES, T_STOP};
use crate::project::ALPHA_THRESHOLD;
use std::arch::x86_64::*;

/// [`forward_tile`] for `f32` with the AVX2 compositing step.
///
/// # Safety
/// The CPU must support AVX2.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn forward_tile_f32(
    seg: Seg<'_, f32>,
    rect: (usize, usize, usize, usize),
    bpr: usize,
) -> Vec<FwdBlock<f32>> {
    forward_tile(seg, rect, bpr, |s, sig, vis, li1, o| {
        // SAFETY: this closure runs inside an AVX2 function.
        unsafe { composite_avx2(s, sig, vis, li1, o) }
    })
}

/// [`forward_tile_f32`] compiled for AVX-512 (the sigma and exp lane loops get its code, as the
/// generic kernel's AVX-512 copy did; the compositing step is the same AVX2 code).
///
/// # Safety
/// The CPU must support AVX2, AVX-512F, VL, DQ and BW.
#[target_feature(enable = "avx2,avx512f,avx512vl,avx512dq,avx512bw")]
pub(super) unsafe fn forward_tile_f32_avx512(
    seg: Seg<'_, f32>,
    rect: (usize, usize, usize, usize),
    bpr: usize,
) -> Vec<FwdBlock<f32>> {
    forward_tile(seg, rect, bpr, |s, sig, vis, li1, o| {
        // SAFETY: this closure runs inside an AVX-512 function.
        unsafe { composite_avx2(s, sig, vis, li1, o) }
    })
}

#[inline]
#[target_feature(enable = "avx2")]
unsafe fn load(v: &[f32; LANES]) -> __m256 {
    // SAFETY: `v` holds exactly 8 floats.
    unsafe { _mm256_loadu_ps(v.as_ptr()) }
}

/// A load of a lane array (`[f32; 8]` as `__m256`, `[u32; 8]` as `__m256i`) that the step then
/// overwrites with a blend of it (`t`, `med`, `last`). Through a plain load LLVM turns
/// `store(blend(load(p), x), p)` into a masked store (`vmaskmovps` with AVX2, `vmovups {k}`
/// with AVX-512); on the Zen 4 a microbenchmark that revisits blocks soon after their store
/// took 127 cycles a block with them against 67 without (docs/BENCHMARKS.md, 2026-12-21). A
/// volatile load is an ordinary load that LLVM may not merge into the store.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn load_kept<E, V>(v: &[E; LANES]) -> V {
    const {
        assert!(
            std::mem::size_of::<[E; LANES]>() == std::mem::size_of::<V>(),
            "load_kept: the lane array and the vector differ in size"
        )
    };
    debug_assert!(
        v.as_ptr().cast::<V>().is_aligned(),
        "lane array not aligned for its vector"
    );
    // SAFETY: `v` has exactly the vector's size (checked above) and is aligned for it (a field
    // of the `repr(C, align(32))` FwdBlock at a multiple of 32 bytes).
    unsafe { std::ptr::read_volatile(v.as_ptr().cast::<V>()) }
}

#[inline]
#[target_feature(enable = "avx2")]
unsafe fn store(v: &mut [f32; LANES], x: __m256) {
    // SAFETY: `v` holds exactly 8 floats.
    unsafe { _mm256_storeu_ps(v.as_mut_ptr(), x) }
}

#[inline]
#[target_feature(enable = "avx2")]
unsafe fn load_u(v: &[u32; LANES]) -> __m256i {
    // SAFETY: `v` holds exactly 8 words.
    unsafe { _mm256_loadu_si256(v.as_ptr().cast()) }
}

#[inline]
#[target_feature(enable = "avx2")]
unsafe fn store_u(v: &mut [u32; LANES], x: __m256i) {
    // SAFETY: `v` holds exactly 8 words.
    unsafe { _mm256_storeu_si256(v.as_mut_ptr().cast(), x) }
}

/// [`composite_block`] in AVX2: masks are all-ones lanes, selects are blends.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn composite_avx2(
    s: &Splat2d<f32>,
    sig: &[f32; LANES],
    vis: &[f32; LANES],
    li1: u32,
    o: &mut FwdBlock<f32>,
) -> u32 {
    // SAFETY (whole body): loads and stores go through the fixed-size arrays above.
    unsafe {
        let sig = load(sig);
        let vis = load(vis);
        let zero = _mm256_setzero_ps();
        let one = _mm256_set1_ps(1.0);
        let amax = _mm256_set1_ps(ALPHA_MAX as f32);
        let raw = _mm256_mul_ps(_mm256_set1_ps(s.opac), vis);
        // `if raw > amax { amax } else { raw }`.
        let alpha = _mm256_blendv_ps(raw, amax, _mm256_cmp_ps::<_CMP_GT_OQ>(raw, amax));
        let live = _mm256_castsi256_ps(_mm256_cmpeq_epi32(load_u(&o.done), _mm256_setzero_si256()));
        let pass = _mm256_and_ps(
            _mm256_and_ps(live, _mm256_cmp_ps::<_CMP_GE_OQ>(sig, zero)),
            _mm256_and_ps(
                _mm256_cmp_ps::<_CMP_LE_OQ>(sig, _mm256_set1_ps(s.sigma_cut)),
                _mm256_cmp_ps::<_CMP_GE_OQ>(alpha, _mm256_set1_ps(ALPHA_THRESHOLD as f32)),
            ),
        );
        let t0 = load_kept(&o.t);
        let next_t = _mm256_mul_ps(t0, _mm256_sub_ps(one, alpha));
        let stop = _mm256_and_ps(
            pass,
            _mm256_cmp_ps::<_CMP_LE_OQ>(next_t, _mm256_set1_ps(T_STOP as f32)),
        );
        let contrib = _mm256_andnot_ps(stop, pass);
        let w = _mm256_and_ps(contrib, _mm256_mul_ps(alpha, t0));
        let acc = |a: &mut [f32; LANES], f: f32| {
            let x = _mm256_add_ps(load(a), _mm256_mul_ps(_mm256_set1_ps(f), w));
            store(a, x)
        };
        acc(&mut o.r, s.col[0]);
        acc(&mut o.g, s.col[1]);
        acc(&mut o.b, s.col[2]);
        acc(&mut o.d, s.z);
        let half = _mm256_set1_ps(0.5);
        let crosses = _mm256_and_ps(
            pass,
            _mm256_and_ps(
                _mm256_cmp_ps::<_CMP_GT_OQ>(t0, half),
                _mm256_cmp_ps::<_CMP_LE_OQ>(next_t, half),
            ),
        );
        let med = _mm256_blendv_ps(load_kept(&o.med), _mm256_set1_ps(s.z), crosses);
        store(&mut o.med, med);
        store(&mut o.t, _mm256_blendv_ps(t0, next_t, contrib));
        let stop_i = _mm256_castps_si256(stop);
        let contrib_i = _mm256_castps_si256(contrib);
        let ones = _mm256_set1_epi32(1);
        let done = _mm256_or_si256(load_u(&o.done), _mm256_and_si256(stop_i, ones));
        store_u(&mut o.done, done);
        // contrib lanes are -1: subtracting adds one.
        let n_contrib = _mm256_sub_epi32(load_u(&o.n_contrib), contrib_i);
        store_u(&mut o.n_contrib, n_contrib);
        let last = _mm256_blendv_epi8(load_kept(&o.last), _mm256_set1_epi32(li1 as i32), contrib_i);
        store_u(&mut o.last, last);
        let stops = _mm256_movemask_ps(stop).count_ones();
        o.n_live -= stops;
        stops
    }
}

#[cfg(test)]
mod tests {
    use super::super::composite_block;
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_block(rng: &mut ChaCha8Rng) -> FwdBlock<f32> {
        let mut arr =
            |lo: f32, hi: f32| -> [f32; LANES] { std::array::from_fn(|_| rng.gen_range(lo..hi)) };
        let (r, g, b, d, t, med) = (
            arr(0.0, 1.0),
            arr(0.0, 1.0),
            arr(0.0, 1.0),
            arr(0.0, 9.0),
            arr(0.0, 1.0),
            arr(0.0, 9.0),
        );
        let done: [u32; LANES] = std::array::from_fn(|_| rng.gen_bool(0.2) as u32);
        let n_contrib: [u32; LANES] = std::array::from_fn(|_| rng.gen_range(0..50));
        let last: [u32; LANES] = std::array::from_fn(|_| rng.gen_range(0..50));
        let n_live = done.iter().filter(|&&d| d == 0).count() as u32;
        FwdBlock {
            r,
            g,
            b,
            d,
            t,
            med,
            done,
            n_contrib,
            last,
            n_live,
        }
    }

    /// The AVX2 step against the plain lane loops, bit for bit, on random blocks that hit every
    /// branch (skips, clamps, stops, median crossings).
    #[test]
    fn composite_avx2_matches_the_lane_loops() {
        if !std::is_x86_feature_detected!("avx2") {
            eprintln!("skipped: this CPU has no AVX2");
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for case in 0..20_000 {
            let mut o = random_block(&mut rng);
            // Transmittances near the stop and the median so that both fire.
            if case % 3 == 0 {
                o.t = std::array::from_fn(|_| rng.gen_range(0.0..3e-4));
            } else if case % 3 == 1 {
                o.t = std::array::from_fn(|_| rng.gen_range(0.45..0.9));
            }
            let s = Splat2d {
                opac: rng.gen_range(0.0..1.2),
                col: [
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(0.0..1.0),
                    rng.gen_range(0.0..1.0),
                ],
                z: rng.gen_range(0.1..10.0),
                sigma_cut: rng.gen_range(0.0..6.0),
                ..Default::default()
            };
            let sig: [f32; LANES] = std::array::from_fn(|_| rng.gen_range(-0.5..7.0));
            let vis: [f32; LANES] = std::array::from_fn(|k| (-sig[k].max(0.0)).exp());
            let li1 = rng.gen_range(1..100);
            let mut a = o;
            let mut b = o;
            let na = composite_block(&s, &sig, &vis, li1, &mut a);
            // SAFETY: AVX2 detected above.
            let nb = unsafe { composite_avx2(&s, &sig, &vis, li1, &mut b) };
            assert_eq!(na, nb, "case {case}: stop counts differ");
            let bits = |o: &FwdBlock<f32>| -> Vec<u32> {
                [o.r, o.g, o.b, o.d, o.t, o.med]
                    .iter()
                    .flatten()
                    .map(|v| v.to_bits())
                    .chain(o.done)
                    .chain(o.n_contrib)
                    .chain(o.last)
                    .chain([o.n_live])
                    .collect()
            };
            assert_eq!(bits(&a), bits(&b), "case {case}: block states differ");
        }
    }
}
