//! Means of per-pixel Gaussians: pixels lifted by their depth into the world
//! (AnySplat `batchify_unproject_depth_map_to_point_map`):
//! `X_cam = ((u - cx) d / fx, (v - cy) d / fy, d)`, `X_world = R^T (X_cam - t)` for the
//! `cam_from_world = [R | t]` of the frame. AnySplat takes `(u, v)` as the integer column and
//! row; the rasterizer samples pixel centres at `+0.5`, so [`PixelCentre::Centre`] is offered for
//! pipelines (the oracle) that must re-render exactly what they unprojected.

use crate::{check_len, Result};
use serde::{Deserialize, Serialize};

/// Which image coordinate a pixel's Gaussian is lifted from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PixelCentre {
    /// `(col, row)`: AnySplat's convention (its Gaussian head was trained with it).
    Integer,
    /// `(col + 0.5, row + 0.5)`: the rasterizer's pixel centres.
    Centre,
}

/// World points `[H * W, 3]` (row-major pixels) of a depth map `[H, W]` seen with intrinsics
/// `[fx, fy, cx, cy]` from `cam_from_world` (4x4 or 3x4 rows, rigid). Computed in f32 as the
/// reference: the inverse pose first, then `c2w * X_cam`.
pub fn unproject(
    depth: &[f32],
    width: usize,
    height: usize,
    k: [f32; 4],
    cam_from_world: &[[f32; 4]; 3],
    centre: PixelCentre,
) -> Result<Vec<f32>> {
    check_len("depth [H, W]", depth.len(), width * height)?;
    let r = cam_from_world;
    // c2w = [R^T | -R^T t] (closed-form inverse of a rigid transform).
    let mut rt = [[0f32; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            rt[i][j] = r[j][i];
        }
    }
    let t = [r[0][3], r[1][3], r[2][3]];
    let mut tw = [0f32; 3];
    for i in 0..3 {
        tw[i] = -(rt[i][0] * t[0] + rt[i][1] * t[1] + rt[i][2] * t[2]);
    }
    let off = match centre {
        PixelCentre::Integer => 0.0,
        PixelCentre::Centre => 0.5,
    };
    let [fx, fy, cx, cy] = k;
    let mut out = Vec::with_capacity(3 * width * height);
    for v in 0..height {
        for u in 0..width {
            let d = depth[v * width + u];
            let xc = [
                ((u as f32 + off) - cx) * d / fx,
                ((v as f32 + off) - cy) * d / fy,
                d,
            ];
            for i in 0..3 {
                out.push(rt[i][0] * xc[0] + rt[i][1] * xc[1] + rt[i][2] * xc[2] + tw[i]);
            }
        }
    }
    Ok(out)
}
