//! A stride-1 2D convolution for inference as matrix products over shifted views of the
//! zero-padded input ("implicit GEMM"): `out[:, p] = sum_(dy, dx) W[:, :, dy, dx] ·
//! x_pad[:, p + dy * W_pad + dx]`, computed over the padded width and cropped. The output is cut
//! into blocks of 256 positions; for each, the `k * k * Ci` shifted input rows it needs are
//! contiguous runs of the padded input, copied into an L2-sized panel, and one product with all
//! the weights gives the block (rayon over blocks). Candle's im2col instead writes the whole
//! `[H W, k k Ci]` matrix (43 MB for a 3x3 convolution of 32 channels at 224x168) and copies
//! the product's layout afterwards.
//!
//! The plain reference is candle's `Tensor::conv2d` (tests compare the two). [`conv2d`] takes
//! this path only where no gradient is tracked (candle records no backward for it) and the
//! input is f32 on the CPU; otherwise it calls candle's.

use crate::Result;
use candle_core::{DType, Device, Tensor};

/// `x: [N, Ci, H, W]` convolved with `w: [Co, Ci, k, k]` (stride 1, zero padding `padding`) plus
/// `bias: [Co]`: `[N, Co, H + 2p - k + 1, W + 2p - k + 1]`.
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    padding: usize,
    stride: usize,
) -> Result<Tensor> {
    let fast = stride == 1
        && x.dtype() == DType::F32
        && matches!(x.device(), Device::Cpu)
        && !x.track_op()
        && !w.track_op()
        && !bias.is_some_and(|b| b.track_op());
    if fast {
        return conv2d_shifted(x, w, bias, padding);
    }
    let y = x.conv2d(w, padding, stride, 1, 1)?;
    Ok(match bias {
        Some(b) => y.broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?)?,
        None => y,
    })
}

/// Output positions (on the padded grid) one panel covers: its `[k * k * Ci, BLOCK]` slice of
/// the input stays in L2 (288 rows of 1 KiB for a 3x3 kernel over 32 channels).
const BLOCK: usize = 256;

/// The implicit-GEMM convolution (see the module docs), `bias: [Co]` added.
pub fn conv2d_shifted(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    padding: usize,
) -> Result<Tensor> {
    let (n, ci, h, wd) = x.dims4()?;
    let (co, wci, kh, kw) = w.dims4()?;
    if wci != ci {
        return Err(crate::ModelError::from(nemosplat_splat::ShapeError::new(
            "conv2d weight",
            format!("[Co, {ci}, k, k]"),
            format!("{:?}", w.dims()),
        )));
    }
    let (hp, wp) = (h + 2 * padding, wd + 2 * padding);
    if hp < kh || wp < kw || ci == 0 || co == 0 {
        return Err(crate::ModelError::Invalid(format!(
            "conv2d: a {co}x{ci}x{kh}x{kw} kernel over a {hp}x{wp} padded input"
        )));
    }
    let (oh, ow) = (hp - kh + 1, wp - kw + 1);
    let x = x.contiguous()?;
    let (xs, xl) = x.storage_and_layout();
    let xv = match &*xs {
        candle_core::Storage::Cpu(c) => &c.as_slice::<f32>()?[xl.start_offset()..],
        _ => {
            return Err(crate::ModelError::Invalid(
                "conv2d_shifted: the input is not on the CPU".into(),
            ))
        }
    };
    let wv = w.flatten_all()?.to_vec1::<f32>()?;
    let bv = match bias {
        Some(b) => b.to_vec1::<f32>()?,
        None => vec![0.0; co],
    };
    if bv.len() != co {
        return Err(crate::ModelError::from(nemosplat_splat::ShapeError::new(
            "conv2d bias",
            format!("[{co}]"),
            format!("[{}]", bv.len()),
        )));
    }
    let taps = kh * kw;
    let k = taps * ci;
    // The weights as one `[Co, taps * Ci]` matrix, row (t, i) matching the panel's rows.
    let mut lhs = vec![0f32; co * k];
    for o in 0..co {
        for i in 0..ci {
            for t in 0..taps {
                lhs[o * k + t * ci + i] = wv[(o * ci + i) * taps + t];
            }
        }
    }
    let plane = hp * wp;
    // Output positions j of the padded grid in 0..span; position (y, x) is j = y * Wp + x.
    let span = (oh - 1) * wp + ow;
    let blocks = span.div_ceil(BLOCK);
    // Zero tail so that every panel row reads BLOCK values without a bound of its own.
    let tail = (kh - 1) * wp + kw + BLOCK;
    let mut out = vec![0f32; n * co * oh * ow];
    // Reused across the batch: each image overwrites the interior of `xpad` (its borders and
    // tail stay zero) and every value of `acc` (gemm does not read it).
    let mut xpad = vec![0f32; ci * plane + tail];
    let mut acc = vec![0f32; blocks * co * BLOCK];
    for b in 0..n {
        for i in 0..ci {
            for y in 0..h {
                let src = &xv[((b * ci + i) * h + y) * wd..][..wd];
                xpad[i * plane + (y + padding) * wp + padding..][..wd].copy_from_slice(src);
            }
        }
        {
            use rayon::prelude::*;
            acc.par_chunks_mut(co * BLOCK).enumerate().for_each_init(
                || vec![0f32; k * BLOCK],
                |panel, (bi, dst)| {
                    let j0 = bi * BLOCK;
                    for t in 0..taps {
                        let off = (t / kw) * wp + t % kw;
                        for i in 0..ci {
                            let at = i * plane + off + j0;
                            panel[(t * ci + i) * BLOCK..][..BLOCK]
                                .copy_from_slice(&xpad[at..at + BLOCK]);
                        }
                    }
                    gemm_block(dst, &lhs, panel, co, k);
                },
            );
        }
        for o in 0..co {
            for y in 0..oh {
                let row = &mut out[((b * co + o) * oh + y) * ow..][..ow];
                // The row's positions y * Wp .. y * Wp + ow, in runs that stay in one block.
                let mut xx = 0;
                while xx < ow {
                    let j = y * wp + xx;
                    let run = (BLOCK - j % BLOCK).min(ow - xx);
                    let src = &acc[((j / BLOCK) * co + o) * BLOCK + j % BLOCK..][..run];
                    for (v, &a) in row[xx..xx + run].iter_mut().zip(src) {
                        *v = a + bv[o];
                    }
                    xx += run;
                }
            }
        }
    }
    Ok(Tensor::from_vec(out, (n, co, oh, ow), x.device())?)
}

/// `dst[Co, BLOCK] = lhs[Co, K] · panel[K, BLOCK]`, all row-major, on this thread.
fn gemm_block(dst: &mut [f32], lhs: &[f32], panel: &[f32], co: usize, k: usize) {
    assert!(
        dst.len() >= co * BLOCK && lhs.len() >= co * k && panel.len() >= k * BLOCK,
        "conv2d: buffer sizes (dst {}, lhs {}, panel {}) against Co {co}, K {k}",
        dst.len(),
        lhs.len(),
        panel.len()
    );
    #[allow(unsafe_code)]
    // SAFETY: the three matrices are row-major with column stride 1 and the row strides given,
    // and lie within their slices (checked above); `dst` is borrowed mutably, so it overlaps
    // neither input. With `read_dst = false` gemm only writes `dst`.
    unsafe {
        gemm::gemm(
            co,
            BLOCK,
            k,
            dst.as_mut_ptr(),
            1,
            BLOCK as isize,
            false,
            lhs.as_ptr(),
            1,
            k as isize,
            panel.as_ptr(),
            1,
            BLOCK as isize,
            0.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}
