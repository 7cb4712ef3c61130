//! Seeded random scenes for the property tests.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use nemosplat_splat::{num_sh_coeffs, Camera, Gaussians, Real};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `n` random Gaussians in front of a camera at the origin looking down +z, about 2 to 6 units away,
/// with footprints of a few pixels at focal `f` and the given SH degree.
pub fn random_scene<T: Real>(seed: u64, n: usize, degree: usize) -> Gaussians<T> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let k = num_sh_coeffs(degree);
    let mut g = Gaussians::empty(degree);
    for _ in 0..n {
        let z: f64 = rng.gen_range(2.0..6.0);
        g.means.extend([
            T::c(rng.gen_range(-0.45..0.45) * z),
            T::c(rng.gen_range(-0.35..0.35) * z),
            T::c(z),
        ]);
        g.quats_wxyz
            .extend((0..4).map(|_| T::c(rng.gen_range(-1.0..1.0))));
        g.log_scales
            .extend((0..3).map(|_| T::c(rng.gen_range(-2.6..-1.2))));
        g.opacity_logits.push(T::c(rng.gen_range(-1.5..2.5)));
        for kk in 0..k {
            for _ in 0..3 {
                let s = if kk == 0 { 1.2 } else { 0.3 };
                g.sh.push(T::c(rng.gen_range(-s..s)));
            }
        }
    }
    g
}

/// A camera slightly rotated and translated from the identity.
pub fn tilted_camera<T: Real>(w: usize, h: usize) -> Camera<T> {
    let mut cam = Camera::looking_forward(w, h, T::c(w as f64 * 0.9));
    let (a, b) = (0.05f64, -0.08f64);
    let (ca, sa, cb, sb) = (a.cos(), a.sin(), b.cos(), b.sin());
    // R = Rx(a) * Ry(b)
    let r = [
        [cb, 0.0, sb],
        [sa * sb, ca, -sa * cb],
        [-ca * sb, sa, ca * cb],
    ];
    let t = [0.05, -0.03, 0.1];
    for i in 0..3 {
        for j in 0..3 {
            cam.cam_from_world[i][j] = T::c(r[i][j]);
        }
        cam.cam_from_world[i][3] = T::c(t[i]);
    }
    cam.cx = T::c(w as f64 * 0.47);
    cam.cy = T::c(h as f64 * 0.52);
    cam
}

/// Standard-normal-ish cotangent images.
pub fn cotangents<T: Real>(seed: u64, n: usize) -> Vec<T> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| T::c(rng.gen_range(-1.0..1.0))).collect()
}
