//! Pinhole camera in OpenCV axes (x right, y down, z forward), as gsplat 1.5.3 takes it:
//! intrinsics `K = [[fx,0,cx],[0,fy,cy],[0,0,1]]` in pixels and a world-to-camera transform
//! `cam_from_world` with `p_in_cam = R * p_in_world + t`. Pixel (row i, column j) has its centre at
//! (j + 0.5, i + 0.5). See `shared/fixtures/raster/README.md`, conventions 2 and 3.

use crate::error::{Result, SplatError};
use crate::scalar::{cast4, invert4, Mat4, Real};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The largest image side a camera may have (a render allocates ~100 bytes a pixel).
pub const MAX_IMAGE_SIDE: usize = 16_384;
/// The most pixels an image may have (8K x 8K).
pub const MAX_IMAGE_PIXELS: usize = 8192 * 8192;

/// gsplat's default near plane.
pub const DEFAULT_NEAR: f64 = 0.01;
/// gsplat's default far plane.
pub const DEFAULT_FAR: f64 = 1e10;

/// Pinhole intrinsics in pixels (pixel centres at `+0.5`), as datasets and reconstructions
/// store them (f64); [`Camera::from_parts`] makes the renderer's camera of them and a pose.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// `[fx, fy, cx, cy]`.
    pub fn to_array(self) -> [f64; 4] {
        [self.fx, self.fy, self.cx, self.cy]
    }
}

/// A pinhole camera with an image size, near/far planes and a world-to-camera pose: the one
/// camera of the workspace, also the `camera.json` file of `nemosplat render`
/// (`{"width", "height", "fx", "fy", "cx", "cy", "cam_from_world": 4x4 row-major, "near"?,
/// "far"?}`, read as `Camera<f64>` by [`Camera::read`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(
    deny_unknown_fields,
    bound(
        serialize = "T: Serialize",
        deserialize = "T: serde::de::DeserializeOwned"
    )
)]
pub struct Camera<T: Real> {
    pub width: usize,
    pub height: usize,
    pub fx: T,
    pub fy: T,
    pub cx: T,
    pub cy: T,
    /// World-to-camera transform, row-major; the last row is expected to be (0,0,0,1).
    pub cam_from_world: Mat4<T>,
    #[serde(default = "default_near")]
    pub near: T,
    #[serde(default = "default_far")]
    pub far: T,
}

fn default_near<T: Real>() -> T {
    T::c(DEFAULT_NEAR)
}
fn default_far<T: Real>() -> T {
    T::c(DEFAULT_FAR)
}

impl<T: Real> Camera<T> {
    /// Checks that every parameter is finite and in range, and that the pose is invertible.
    pub fn validate(&self) -> Result<()> {
        if self.width == 0 || self.height == 0 {
            return Err(SplatError::Camera(format!(
                "image size {}x{} is empty",
                self.width, self.height
            )));
        }
        if self.width > MAX_IMAGE_SIDE
            || self.height > MAX_IMAGE_SIDE
            || self.width * self.height > MAX_IMAGE_PIXELS
        {
            return Err(SplatError::Camera(format!(
                "image size {}x{} is beyond the limit ({MAX_IMAGE_SIDE} a side, {MAX_IMAGE_PIXELS} pixels)",
                self.width, self.height
            )));
        }
        for (name, v) in [
            ("fx", self.fx),
            ("fy", self.fy),
            ("cx", self.cx),
            ("cy", self.cy),
            ("near", self.near),
            ("far", self.far),
        ] {
            if !v.is_finite() {
                return Err(SplatError::Camera(format!("{name} is not finite")));
            }
        }
        if self.fx <= T::zero() || self.fy <= T::zero() {
            return Err(SplatError::Camera("fx and fy must be positive".into()));
        }
        if self.near <= T::zero() || self.far <= self.near {
            return Err(SplatError::Camera(format!(
                "need 0 < near < far, got near={} far={}",
                self.near, self.far
            )));
        }
        if self.cam_from_world.iter().flatten().any(|v| !v.is_finite()) {
            return Err(SplatError::Camera("cam_from_world is not finite".into()));
        }
        if invert4(&self.cam_from_world).is_none() {
            return Err(SplatError::Camera("cam_from_world is singular".into()));
        }
        Ok(())
    }

    /// Camera centre in world coordinates, `inverse(cam_from_world)[:3,3]`, as
    /// `gsplat.rasterization` computes it (not `-R^T t`).
    pub fn centre_in_world(&self) -> Result<[T; 3]> {
        let inv = invert4(&self.cam_from_world)
            .ok_or_else(|| SplatError::Camera("cam_from_world is singular".into()))?;
        Ok([inv[0][3], inv[1][3], inv[2][3]])
    }

    /// `[fx, fy, cx, cy]`.
    pub fn k(&self) -> [T; 4] {
        [self.fx, self.fy, self.cx, self.cy]
    }

    /// The `[R | t]` rows of `cam_from_world`.
    pub fn cam_from_world_3x4(&self) -> [[T; 4]; 3] {
        [
            self.cam_from_world[0],
            self.cam_from_world[1],
            self.cam_from_world[2],
        ]
    }

    /// The same camera in another scalar type.
    pub fn cast<U: Real>(&self) -> Camera<U> {
        Camera {
            width: self.width,
            height: self.height,
            fx: U::c(self.fx.f64()),
            fy: U::c(self.fy.f64()),
            cx: U::c(self.cx.f64()),
            cy: U::c(self.cy.f64()),
            near: U::c(self.near.f64()),
            far: U::c(self.far.f64()),
            cam_from_world: cast4(&self.cam_from_world),
        }
    }

    /// A camera from f64 intrinsics `[fx, fy, cx, cy]` and pose, with gsplat's near and far
    /// planes: how reconstructions and datasets, which store poses in f64, make the renderer's.
    pub fn from_parts(
        width: usize,
        height: usize,
        k: [f64; 4],
        cam_from_world: [[f64; 4]; 4],
    ) -> Self {
        Camera {
            width,
            height,
            fx: T::c(k[0]),
            fy: T::c(k[1]),
            cx: T::c(k[2]),
            cy: T::c(k[3]),
            near: T::c(DEFAULT_NEAR),
            far: T::c(DEFAULT_FAR),
            cam_from_world: cast4(&cam_from_world),
        }
    }

    /// Identity pose camera looking down +z with the principal point at the image centre.
    pub fn looking_forward(width: usize, height: usize, focal: T) -> Self {
        let mut m = [[T::zero(); 4]; 4];
        for (i, row) in m.iter_mut().enumerate() {
            row[i] = T::one();
        }
        Camera {
            width,
            height,
            fx: focal,
            fy: focal,
            cx: T::c(width as f64 / 2.0),
            cy: T::c(height as f64 / 2.0),
            near: T::c(DEFAULT_NEAR),
            far: T::c(DEFAULT_FAR),
            cam_from_world: m,
        }
    }
}

impl Camera<f64> {
    /// Reads and validates a `camera.json` file.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| SplatError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let cam: Camera<f64> = serde_json::from_str(&text)
            .map_err(|e| SplatError::file(path, format!("not a valid camera file: {e}")))?;
        cam.validate()
            .map_err(|e| SplatError::file(path, e.to_string()))?;
        Ok(cam)
    }
}
