//! The 9-number pose encoding `absT_quaR_FoV` and its decoding to `cam_from_world` and pinhole
//! intrinsics (`pose_encoding_to_extri_intri`, `streamvggt/README.md` section 5):
//! `[tx, ty, tz, qx, qy, qz, qw, fov_h, fov_w]`, quaternion scalar-last and not necessarily unit,
//! `fx = (W/2) / tan(fov_w/2)`, `fy = (H/2) / tan(fov_h/2)`, principal point `(W/2, H/2)`,
//! W and H the model-input size. The first frame is the world (identity) by training.

/// A decoded camera.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DecodedCamera {
    /// `[R | t]`, camera from world, OpenCV axes.
    pub cam_from_world: [[f64; 4]; 3],
    /// `[fx, fy, cx, cy]` in model-input pixels.
    pub intrinsics: [f64; 4],
}

/// Rotation of the (possibly non-unit) quaternion `(x, y, z, w)`, with `s = 2 / |q|^2`.
pub fn quat_xyzw_to_matrix(q: [f64; 4]) -> [[f64; 3]; 3] {
    let [x, y, z, w] = q;
    let n = x * x + y * y + z * z + w * w;
    let s = if n > 0.0 { 2.0 / n } else { 0.0 };
    [
        [
            1.0 - s * (y * y + z * z),
            s * (x * y - z * w),
            s * (x * z + y * w),
        ],
        [
            s * (x * y + z * w),
            1.0 - s * (x * x + z * z),
            s * (y * z - x * w),
        ],
        [
            s * (x * z - y * w),
            s * (y * z + x * w),
            1.0 - s * (x * x + y * y),
        ],
    ]
}

/// Decodes one encoding for a model input of `height x width` pixels. The intrinsics are
/// computed in f32 as the reference builds K.
pub fn decode(enc: &[f32; 9], height: usize, width: usize) -> DecodedCamera {
    let e: Vec<f64> = enc.iter().map(|&v| v as f64).collect();
    let r = quat_xyzw_to_matrix([e[3], e[4], e[5], e[6]]);
    let mut m = [[0.0; 4]; 3];
    for i in 0..3 {
        m[i][..3].copy_from_slice(&r[i]);
        m[i][3] = e[i];
    }
    let (h, w) = (height as f32, width as f32);
    let fy = (h / 2.0) / (enc[7] / 2.0).tan();
    let fx = (w / 2.0) / (enc[8] / 2.0).tan();
    DecodedCamera {
        cam_from_world: m,
        intrinsics: [fx as f64, fy as f64, (w / 2.0) as f64, (h / 2.0) as f64],
    }
}

/// Intrinsics of model-input pixels mapped to the original image: the input was the original
/// scaled by `scale` (input = scale * original) and then cropped by `crop_top` rows.
pub fn intrinsics_in_original(k: [f64; 4], scale_x: f64, scale_y: f64, crop_top: f64) -> [f64; 4] {
    [
        k[0] / scale_x,
        k[1] / scale_y,
        k[2] / scale_x,
        (k[3] + crop_top) / scale_y,
    ]
}

/// The inverse of [`decode`] (VGGT's `extri_intri_to_pose_encoding`), for training targets:
/// `cam_from_world` (`[R | t]`, relative to the first frame) and focal lengths in model-input
/// pixels of a `height x width` input to `[t, q_xyzw, fov_h, fov_w]`, the quaternion unit with
/// `w >= 0` (the sign the reference's `mat_to_quat` picks).
pub fn encode(
    cam_from_world: &[[f64; 4]; 3],
    fx: f64,
    fy: f64,
    height: usize,
    width: usize,
) -> [f32; 9] {
    let r = |i: usize, j: usize| cam_from_world[i][j];
    // Shepperd's method: the largest of the four squared components first, for stability.
    let tr = r(0, 0) + r(1, 1) + r(2, 2);
    let cands = [
        1.0 + tr,
        1.0 + r(0, 0) - r(1, 1) - r(2, 2),
        1.0 - r(0, 0) + r(1, 1) - r(2, 2),
        1.0 - r(0, 0) - r(1, 1) + r(2, 2),
    ];
    let k = (0..4)
        .max_by(|&a, &b| cands[a].total_cmp(&cands[b]))
        .unwrap_or(0);
    let s = 2.0 * cands[k].max(1e-12).sqrt();
    let (mut x, mut y, mut z, mut w) = match k {
        0 => (
            (r(2, 1) - r(1, 2)) / s,
            (r(0, 2) - r(2, 0)) / s,
            (r(1, 0) - r(0, 1)) / s,
            s / 4.0,
        ),
        1 => (
            s / 4.0,
            (r(0, 1) + r(1, 0)) / s,
            (r(0, 2) + r(2, 0)) / s,
            (r(2, 1) - r(1, 2)) / s,
        ),
        2 => (
            (r(0, 1) + r(1, 0)) / s,
            s / 4.0,
            (r(1, 2) + r(2, 1)) / s,
            (r(0, 2) - r(2, 0)) / s,
        ),
        _ => (
            (r(0, 2) + r(2, 0)) / s,
            (r(1, 2) + r(2, 1)) / s,
            s / 4.0,
            (r(1, 0) - r(0, 1)) / s,
        ),
    };
    if w < 0.0 {
        (x, y, z, w) = (-x, -y, -z, -w);
    }
    let fov_h = 2.0 * ((height as f64 / 2.0) / fy).atan();
    let fov_w = 2.0 * ((width as f64 / 2.0) / fx).atan();
    [
        r(0, 3) as f32,
        r(1, 3) as f32,
        r(2, 3) as f32,
        x as f32,
        y as f32,
        z as f32,
        w as f32,
        fov_h as f32,
        fov_w as f32,
    ]
}
