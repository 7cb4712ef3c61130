//! Small geometry helpers and a builder that appends Gaussians from activated parameters
//! (centre, standard deviations, rotation, opacity, RGB) as raw 3DGS parameters (degree-0 SH).

use nemosplat_splat::sh::SH_C0;
use nemosplat_splat::Gaussians;

/// 3-vector.
pub type V3 = [f64; 3];

pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
pub fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
pub fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}
pub fn normalize(a: V3) -> V3 {
    let n = norm(a);
    if n > 1e-12 {
        scale(a, 1.0 / n)
    } else {
        [0.0, 0.0, 1.0]
    }
}

/// A rotation as a 3x3 matrix whose columns are the local axes in the world.
pub type Frame3 = [V3; 3];

/// Applies the rotation: `R * v` with the columns of `f`.
pub fn rotate(f: &Frame3, v: V3) -> V3 {
    add(add(scale(f[0], v[0]), scale(f[1], v[1])), scale(f[2], v[2]))
}

/// An orthonormal frame whose third axis is `z` and first axis is as close to `hint` as possible.
pub fn frame_from_z(z: V3, hint: V3) -> Frame3 {
    let z = normalize(z);
    let mut x = sub(hint, scale(z, dot(hint, z)));
    if norm(x) < 1e-6 {
        x = if z[0].abs() < 0.9 {
            [1.0, 0.0, 0.0]
        } else {
            [0.0, 1.0, 0.0]
        };
        x = sub(x, scale(z, dot(x, z)));
    }
    let x = normalize(x);
    [x, cross(z, x), z]
}

/// An orthonormal frame whose first axis is `x` (heading) with its third axis near world up.
pub fn frame_from_x(x: V3) -> Frame3 {
    let x = normalize(x);
    let up = [0.0, 0.0, 1.0];
    let mut z = sub(up, scale(x, dot(up, x)));
    if norm(z) < 1e-6 {
        z = [1.0, 0.0, 0.0];
    }
    let z = normalize(z);
    [x, cross(z, x), z]
}

/// Rotation about world-relative axis `k` (unit) by `angle` applied to a frame.
pub fn rotate_frame(f: &Frame3, axis: V3, angle: f64) -> Frame3 {
    let r = |v: V3| {
        // Rodrigues.
        let (s, c) = angle.sin_cos();
        add(
            add(scale(v, c), scale(cross(axis, v), s)),
            scale(axis, dot(axis, v) * (1.0 - c)),
        )
    };
    [r(f[0]), r(f[1]), r(f[2])]
}

/// Unit quaternion (w, x, y, z) of the rotation whose columns are `f`.
pub fn quat_of(f: &Frame3) -> [f64; 4] {
    // r[i][j] = f[j][i]
    let r: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| f[j][i]));
    let q = nemosplat_splat::quat::wxyz_from_rotmat(&r);
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
}

/// Appends Gaussians to a degree-0 set.
#[derive(Debug)]
pub struct Builder {
    pub g: Gaussians<f32>,
}

impl Default for Builder {
    fn default() -> Self {
        Builder {
            g: Gaussians::empty(0),
        }
    }
}

impl Builder {
    /// One Gaussian: centre, standard deviations along the columns of `rot`, opacity in (0, 1),
    /// linear RGB in [0, 1].
    pub fn push(&mut self, mean: V3, sigmas: V3, rot: &Frame3, opacity: f64, rgb: V3) {
        let q = quat_of(rot);
        let g = &mut self.g;
        g.means.extend(mean.iter().map(|&v| v as f32));
        g.quats_wxyz.extend(q.iter().map(|&v| v as f32));
        g.log_scales
            .extend(sigmas.iter().map(|&s| s.max(1e-5).ln() as f32));
        let o = opacity.clamp(1e-4, 0.9999);
        g.opacity_logits.push((o / (1.0 - o)).ln() as f32);
        g.sh.extend(
            rgb.iter()
                .map(|&c| ((c.clamp(0.0, 1.0) - 0.5) / SH_C0) as f32),
        );
    }

    /// Number of Gaussians so far.
    pub fn len(&self) -> usize {
        self.g.len()
    }
    /// Whether none were pushed.
    pub fn is_empty(&self) -> bool {
        self.g.is_empty()
    }
}

/// `n` nearly uniform directions (Fibonacci sphere).
pub fn fibonacci_sphere(n: usize) -> Vec<V3> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - z * z).max(0.0).sqrt();
            let phi = golden * i as f64;
            [r * phi.cos(), r * phi.sin(), z]
        })
        .collect()
}

/// Colour `c` times a factor, clamped.
pub fn tint(c: V3, f: f64) -> V3 {
    [
        (c[0] * f).clamp(0.0, 1.0),
        (c[1] * f).clamp(0.0, 1.0),
        (c[2] * f).clamp(0.0, 1.0),
    ]
}

/// Linear blend `a + (b - a) t`.
pub fn mix(a: V3, b: V3, t: f64) -> V3 {
    add(a, scale(sub(b, a), t))
}
