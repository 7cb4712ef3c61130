//! The 9-number pose encoding `absT_quaR_FoV` and its decoding to `cam_from_world` and pinhole
//! intrinsics (`pose_encoding_to_extri_intri`, `streamvggt/README.md` section 5):
//! `[tx, ty, tz, qx, qy, qz, qw, fov_h, fov_w]`, quaternion scalar-last and not necessarily unit,
//! `fx = (W/2) / tan(fov_w/2)`, `fy = (H/2) / tan(fov_h/2)`, principal point `(W/2, H/2)`,
//! W and H the model-input size. The first frame is the world (identity) by training.

use nemosplat_splat::{quat, Camera};

/// Decodes one encoding for a model input of `height x width` pixels: the camera of the model
/// input (intrinsics in model-input pixels, `cam_from_world` with the last row `0 0 0 1`,
/// gsplat's near and far). The intrinsics are computed in f32 as the reference builds K.
pub fn decode(enc: &[f32; 9], height: usize, width: usize) -> Camera<f64> {
    let e: Vec<f64> = enc.iter().map(|&v| v as f64).collect();
    let r = quat::rotmat_from_xyzw_unnormalised([e[3], e[4], e[5], e[6]]);
    let mut m = [[0.0; 4]; 4];
    for i in 0..3 {
        m[i][..3].copy_from_slice(&r[i]);
        m[i][3] = e[i];
    }
    m[3][3] = 1.0;
    let (h, w) = (height as f32, width as f32);
    let fy = (h / 2.0) / (enc[7] / 2.0).tan();
    let fx = (w / 2.0) / (enc[8] / 2.0).tan();
    let k = [fx as f64, fy as f64, (w / 2.0) as f64, (h / 2.0) as f64];
    Camera::from_parts(width, height, k, m)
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
    let rot: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| cam_from_world[i][j]));
    let [w, x, y, z] = quat::wxyz_from_rotmat(&rot);
    let r = |i: usize, j: usize| cam_from_world[i][j];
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
