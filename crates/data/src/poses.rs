//! Camera poses on disk: TUM trajectories and COLMAP text models.
//!
//! Conventions (OpenCV / gsplat camera: x right, y down, z forward; a pixel's centre is at
//! `(col + 0.5, row + 0.5)`, as in COLMAP, so `cx, cy` carry over unchanged):
//! - in memory a pose is `cam_from_world`, a rigid 4x4 matrix, row-major;
//! - TUM (`timestamp tx ty tz qx qy qz qw`) stores `world_from_cam`: the camera centre and
//!   orientation in the world, as evo and the TUM RGB-D benchmark expect;
//! - COLMAP `images.txt` stores `cam_from_world` (`QW QX QY QZ TX TY TZ`), `cameras.txt` the
//!   intrinsics (models PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV read;
//!   distortion parameters are kept but not applied).

use crate::error::{DataError, Result};
use nemosplat_splat::quat;
use std::path::Path;

/// Row-major 4x4 matrix.
pub type Mat4 = nemosplat_splat::Mat4<f64>;

/// The 4x4 identity.
pub fn identity() -> Mat4 {
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    m
}

/// Inverse of a rigid transform `[R t; 0 1]`: `[R^T, -R^T t; 0 1]`.
pub fn invert_rigid(m: &Mat4) -> Mat4 {
    let mut out = identity();
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = m[j][i];
        }
        out[i][3] = -(0..3).map(|k| m[k][i] * m[k][3]).sum::<f64>();
    }
    out
}

/// Product `a * b`.
pub fn mul(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut out = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            out[i][j] = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    out
}

/// Unit quaternion `(w, x, y, z)` with `w >= 0` of the rotation block of `m`.
pub fn quat_wxyz_of(m: &Mat4) -> [f64; 4] {
    let r: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| m[i][j]));
    quat::wxyz_from_rotmat(&r)
}

/// The rigid transform of the (normalised) quaternion `q` and translation `t`.
pub fn rigid_from_quat(q_wxyz: [f64; 4], t: [f64; 3]) -> Result<Mat4> {
    let n = q_wxyz.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !(n.is_finite() && n > 1e-12) {
        return Err(DataError::Invalid(format!(
            "quaternion {q_wxyz:?} has no direction"
        )));
    }
    let r = quat::rotmat_from_unit_wxyz(quat::normalize(q_wxyz).0);
    let mut m = identity();
    for i in 0..3 {
        m[i][..3].copy_from_slice(&r[i]);
        m[i][3] = t[i];
    }
    Ok(m)
}

/// TUM text of the trajectory (`world_from_cam` per line), 9 decimals.
pub fn tum_text(stamps: &[f64], cam_from_world: &[Mat4]) -> String {
    let mut s = String::from("# timestamp tx ty tz qx qy qz qw (world_from_cam)\n");
    for (t, m) in stamps.iter().zip(cam_from_world) {
        let w = invert_rigid(m);
        let q = quat_wxyz_of(&w);
        s.push_str(&format!(
            "{t:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}\n",
            w[0][3], w[1][3], w[2][3], q[1], q[2], q[3], q[0]
        ));
    }
    s
}

/// A trajectory: timestamps (seconds), camera positions in the world and orientations, as a TUM
/// file stores them (`world_from_cam`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trajectory {
    pub stamps: Vec<f64>,
    pub positions: Vec<[f64; 3]>,
    /// Orientations (w, x, y, z); not used by the ATE.
    pub quats_wxyz: Vec<[f64; 4]>,
}

impl Trajectory {
    /// Number of poses.
    pub fn len(&self) -> usize {
        self.stamps.len()
    }
    /// Whether there are no poses.
    pub fn is_empty(&self) -> bool {
        self.stamps.is_empty()
    }
}

/// Parses TUM text (`timestamp tx ty tz qx qy qz qw`, `#` comments); `name` is used in errors.
pub fn parse_tum(name: &str, text: &str) -> Result<Trajectory> {
    let mut t = Trajectory::default();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let v: Vec<f64> = line
            .split_whitespace()
            .map(|s| s.parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| DataError::format(name, format!("line {}: {e}", ln + 1)))?;
        if v.len() != 8 || v.iter().any(|x| !x.is_finite()) {
            return Err(DataError::format(
                name,
                format!(
                    "line {}: expected 8 finite numbers (timestamp tx ty tz qx qy qz qw), got {}",
                    ln + 1,
                    v.len()
                ),
            ));
        }
        t.stamps.push(v[0]);
        t.positions.push([v[1], v[2], v[3]]);
        t.quats_wxyz.push([v[7], v[4], v[5], v[6]]);
    }
    Ok(t)
}

/// Reads a TUM trajectory file.
pub fn read_trajectory(path: &Path) -> Result<Trajectory> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::format(path, e.to_string()))?;
    parse_tum(&path.display().to_string(), &text)
}

/// Reads a TUM file as timestamps and `cam_from_world` poses.
pub fn read_tum(path: &Path) -> Result<(Vec<f64>, Vec<Mat4>)> {
    let traj = read_trajectory(path)?;
    let mut poses = Vec::with_capacity(traj.len());
    for (p, q) in traj.positions.iter().zip(&traj.quats_wxyz) {
        let w = rigid_from_quat(*q, *p).map_err(|e| DataError::format(path, e.to_string()))?;
        poses.push(invert_rigid(&w));
    }
    Ok((traj.stamps, poses))
}

/// One COLMAP camera (`cameras.txt` line).
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapCamera {
    pub id: u32,
    pub model: String,
    pub width: usize,
    pub height: usize,
    pub params: Vec<f64>,
}

impl ColmapCamera {
    /// `(fx, fy, cx, cy)` of the camera, whatever its model; distortion is not included.
    pub fn pinhole(&self) -> Result<[f64; 4]> {
        let p = &self.params;
        let need = |n: usize| -> Result<()> {
            if p.len() < n {
                return Err(DataError::Invalid(format!(
                    "COLMAP camera {} ({}) has {} parameters, expected at least {n}",
                    self.id,
                    self.model,
                    p.len()
                )));
            }
            Ok(())
        };
        match self.model.as_str() {
            "SIMPLE_PINHOLE"
            | "SIMPLE_RADIAL"
            | "RADIAL"
            | "SIMPLE_RADIAL_FISHEYE"
            | "RADIAL_FISHEYE" => {
                need(3)?;
                Ok([p[0], p[0], p[1], p[2]])
            }
            "PINHOLE" | "OPENCV" | "FULL_OPENCV" | "OPENCV_FISHEYE" => {
                need(4)?;
                Ok([p[0], p[1], p[2], p[3]])
            }
            m => Err(DataError::Invalid(format!(
                "COLMAP camera {}: unsupported model {m}",
                self.id
            ))),
        }
    }
}

/// One COLMAP image (`images.txt` pose line).
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapImage {
    pub id: u32,
    pub camera_id: u32,
    pub name: String,
    pub cam_from_world: Mat4,
}

/// A COLMAP text model (`points3D.txt` is not read: only its presence is noted).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ColmapModel {
    pub cameras: Vec<ColmapCamera>,
    /// Sorted by image name (COLMAP's own order is arbitrary).
    pub images: Vec<ColmapImage>,
}

fn content_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.starts_with('#'))
}

fn parse_num<T: std::str::FromStr>(path: &Path, ln: usize, s: &str, what: &str) -> Result<T> {
    s.parse::<T>()
        .map_err(|_| DataError::format(path, format!("line {ln}: cannot read {what} from `{s}`")))
}

/// Reads `cameras.txt` and `images.txt` of a COLMAP text model folder (e.g. `sparse/0`).
pub fn read_colmap_text(dir: &Path) -> Result<ColmapModel> {
    let read = |name: &str| -> Result<(std::path::PathBuf, String)> {
        let p = dir.join(name);
        let t = std::fs::read_to_string(&p).map_err(|e| DataError::io(&p, e))?;
        Ok((p, t))
    };
    let (cpath, ctext) = read("cameras.txt")?;
    let mut model = ColmapModel::default();
    for (ln, line) in content_lines(&ctext) {
        if line.is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() < 4 {
            return Err(DataError::format(
                &cpath,
                format!("line {ln}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]"),
            ));
        }
        let params = f[4..]
            .iter()
            .map(|s| parse_num::<f64>(&cpath, ln, s, "a parameter"))
            .collect::<Result<Vec<_>>>()?;
        model.cameras.push(ColmapCamera {
            id: parse_num(&cpath, ln, f[0], "CAMERA_ID")?,
            model: f[1].to_string(),
            width: parse_num(&cpath, ln, f[2], "WIDTH")?,
            height: parse_num(&cpath, ln, f[3], "HEIGHT")?,
            params,
        });
    }
    let (ipath, itext) = read("images.txt")?;
    // Pose lines alternate with 2D-point lines, which may be empty: as COLMAP's own reader, take
    // the line after each pose line as its points, whatever it holds.
    let mut lines = content_lines(&itext);
    while let Some((ln, line)) = lines.next() {
        if line.is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() < 10 {
            return Err(DataError::format(
                &ipath,
                format!(
                    "line {ln}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {} fields",
                    f.len()
                ),
            ));
        }
        let v = |k: usize, what: &str| parse_num::<f64>(&ipath, ln, f[k], what);
        let q = [v(1, "QW")?, v(2, "QX")?, v(3, "QY")?, v(4, "QZ")?];
        let t = [v(5, "TX")?, v(6, "TY")?, v(7, "TZ")?];
        let cam_from_world = rigid_from_quat(q, t)
            .map_err(|e| DataError::format(&ipath, format!("line {ln}: {e}")))?;
        let camera_id: u32 = parse_num(&ipath, ln, f[8], "CAMERA_ID")?;
        if !model.cameras.iter().any(|c| c.id == camera_id) {
            return Err(DataError::format(
                &ipath,
                format!("line {ln}: camera {camera_id} is not in cameras.txt"),
            ));
        }
        model.images.push(ColmapImage {
            id: parse_num(&ipath, ln, f[0], "IMAGE_ID")?,
            camera_id,
            name: f[9..].join(" "),
            cam_from_world,
        });
        let _points = lines.next();
    }
    model.images.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(model)
}

/// Writes a COLMAP text model (`cameras.txt`, `images.txt`, empty `points3D.txt`) with one PINHOLE
/// camera per distinct intrinsics. `intrinsics[i] = [fx, fy, cx, cy]`.
pub fn write_colmap_text(
    dir: &Path,
    width: usize,
    height: usize,
    names: &[String],
    intrinsics: &[[f64; 4]],
    cam_from_world: &[Mat4],
) -> Result<()> {
    if names.len() != cam_from_world.len() || intrinsics.len() != names.len() {
        return Err(DataError::Invalid(format!(
            "COLMAP export: {} names, {} intrinsics, {} poses",
            names.len(),
            intrinsics.len(),
            cam_from_world.len()
        )));
    }
    let mut cams: Vec<[f64; 4]> = Vec::new();
    let mut cam_of = Vec::with_capacity(names.len());
    for k in intrinsics {
        let id = match cams.iter().position(|c| c == k) {
            Some(i) => i,
            None => {
                cams.push(*k);
                cams.len() - 1
            }
        };
        cam_of.push(id + 1);
    }
    let mut c = String::from("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
    c.push_str(&format!("# Number of cameras: {}\n", cams.len()));
    for (i, k) in cams.iter().enumerate() {
        c.push_str(&format!(
            "{} PINHOLE {width} {height} {:.9} {:.9} {:.9} {:.9}\n",
            i + 1,
            k[0],
            k[1],
            k[2],
            k[3]
        ));
    }
    let mut im = String::from("# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n");
    im.push_str(&format!(
        "# Number of images: {}, mean observations per image: 0\n",
        names.len()
    ));
    for (i, (name, m)) in names.iter().zip(cam_from_world).enumerate() {
        let q = quat_wxyz_of(m);
        im.push_str(&format!(
            "{} {:.12} {:.12} {:.12} {:.12} {:.9} {:.9} {:.9} {} {name}\n\n",
            i + 1,
            q[0],
            q[1],
            q[2],
            q[3],
            m[0][3],
            m[1][3],
            m[2][3],
            cam_of[i]
        ));
    }
    crate::io::write_atomic(&dir.join("cameras.txt"), c.as_bytes())?;
    crate::io::write_atomic(&dir.join("images.txt"), im.as_bytes())?;
    crate::io::write_atomic(
        &dir.join("points3D.txt"),
        b"# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n# Number of points: 0, mean track length: 0\n",
    )
}
