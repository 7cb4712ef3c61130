//! The inference convolution (`nn::conv::conv2d`, implicit GEMM) against candle's im2col
//! `conv2d`, its reference, and the fallback that keeps gradients for tracked inputs.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

use candle_core::{Device, Tensor};
use nemosplat_model::nn::conv::conv2d;

fn rand(shape: &[usize], seed: u64) -> Tensor {
    let n: usize = shape.iter().product();
    let mut s = seed;
    let v: Vec<f32> = (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

#[test]
fn shifted_convolution_matches_candles() {
    for (n, ci, co, h, w, k, p) in [
        (1, 3, 5, 7, 9, 3, 1),
        (2, 4, 6, 5, 8, 3, 1),
        (1, 8, 3, 6, 6, 1, 0),
        (3, 2, 4, 9, 4, 3, 0),
        (1, 5, 7, 4, 5, 7, 3),
        (1, 16, 32, 12, 16, 3, 1),
    ] {
        let x = rand(&[n, ci, h, w], 1 + h as u64);
        let wt = rand(&[co, ci, k, k], 2 + k as u64);
        let b = rand(&[co], 3);
        let want = x
            .conv2d(&wt, p, 1, 1, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, co, 1, 1)).unwrap())
            .unwrap();
        let got = conv2d(&x, &wt, Some(&b), p, 1).unwrap();
        assert_eq!(
            got.dims(),
            want.dims(),
            "shape of case {n} {ci} {co} {h} {w} {k} {p}"
        );
        let d = (got - &want)
            .and_then(|t| t.abs())
            .and_then(|t| t.max_all())
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(
            d < 1e-5,
            "case {n} {ci} {co} {h} {w} {k} {p}: max |diff| {d}"
        );
    }
}

#[test]
fn a_tracked_input_keeps_candles_convolution_and_its_gradient() {
    let x = candle_core::Var::from_tensor(&rand(&[1, 2, 5, 5], 9)).unwrap();
    let w = rand(&[3, 2, 3, 3], 10);
    let y = conv2d(x.as_tensor(), &w, None, 1, 1).unwrap();
    let g = y.sum_all().unwrap().backward().unwrap();
    assert!(
        g.get(x.as_tensor()).is_some(),
        "the input's gradient must flow through the fallback"
    );
}
