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
