//! Training unprojects and activates the Gaussian head's channels on tensors (so gradients flow);
//! inference does it on slices in `scene` (AnySplat-exact, checked against the fixtures). The two
//! must give the same Gaussians, or the model is trained for a scene it never builds.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use candle_core::{Device, Tensor};
use nemosplat_scene::gaussian::{raw_channels, GaussianSet};
use nemosplat_scene::unproject::{unproject, PixelCentre};
use nemosplat_splat::quat;
use nemosplat_train::objective::{frame_gaussians, half_grid_rays};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn assert_close(what: &str, a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len(), "{what}: lengths differ");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= tol * (1.0 + y.abs()),
            "{what}[{i}]: training {x} vs inference {y}"
        );
    }
}

#[test]
fn training_and_inference_build_the_same_gaussians() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (hh, wh) = (6usize, 9usize);
    let n = hh * wh;
    let c = raw_channels(0);
    // Full-resolution intrinsics; the half grid samples pixel (2x, 2y).
    let k = [41.0f32, 39.5, 17.3, 11.9];
    let raw: Vec<f32> = (0..n * c).map(|_| rng.gen_range(-3.0..3.0)).collect();
    let depth: Vec<f32> = (0..n).map(|_| rng.gen_range(0.4..3.0)).collect();
    let q = quat::normalize([0.9f64, 0.2, -0.3, 0.1]).0;
    let r = quat::rotmat_from_unit_wxyz(q);
    let t = [0.3f64, -0.1, 0.25];
    let mut m = [[0f32; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = r[i][j] as f32;
        }
        m[i][3] = t[i] as f32;
    }
    m[3][3] = 1.0;

    let dev = Device::Cpu;
    let g = frame_gaussians(
        &Tensor::from_vec(raw.clone(), (n, c), &dev).unwrap(),
        &Tensor::from_vec(depth.clone(), (n, 1), &dev).unwrap(),
        &half_grid_rays(k, hh, wh).unwrap(),
        &m,
    )
    .unwrap();

    let pts = unproject(
        &depth,
        wh,
        hh,
        k.map(|v| v / 2.0),
        &[m[0], m[1], m[2]],
        PixelCentre::Integer,
    )
    .unwrap();
    let set = GaussianSet::activate(&pts, &raw, 0, 0.0).unwrap();
    let splat = set.to_splat();

    assert_close("means", &values(&g.means), &splat.means, 2e-5);
    assert_close(
        "quats_wxyz",
        &values(&g.quats_wxyz),
        &splat.quats_wxyz,
        1e-6,
    );
    assert_close(
        "log_scales",
        &values(&g.log_scales),
        &splat.log_scales,
        1e-5,
    );
    assert_close("opacities", &values(&g.opacities), &set.opacities, 1e-6);
    assert_close("sh_dc", &values(&g.sh_dc), &splat.sh, 1e-6);
}
