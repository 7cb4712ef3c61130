//! Fixture loading shared by the integration tests.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use nemosplat_splat::{Camera, Gaussians, RasterizeMode, RenderSettings};
use safetensors::{Dtype, SafeTensors};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Root of the fixtures: `$NEMOSPLAT_FIXTURES` (relative paths are taken from the workspace root),
/// else `../shared/fixtures` beside the checkout.
pub fn fixtures_root() -> PathBuf {
    let ws = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    match std::env::var_os("NEMOSPLAT_FIXTURES") {
        Some(p) => {
            let p = PathBuf::from(p);
            if p.is_absolute() {
                p
            } else {
                ws.join(p)
            }
        }
        None => ws.join("../shared/fixtures"),
    }
}

/// Every `NAME` with both `NAME.json` and `NAME.safetensors` in `root/kind`, sorted.
pub fn cases(kind: &str) -> Vec<PathBuf> {
    let dir = fixtures_root().join(kind);
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir(&dir) {
        for e in rd.flatten() {
            let p = e.path();
            if p.extension().is_some_and(|x| x == "safetensors")
                && p.with_extension("json").exists()
            {
                out.push(p.with_extension(""));
            }
        }
    }
    out.sort();
    assert!(
        !out.is_empty(),
        "no fixture cases found in {}",
        dir.display()
    );
    out
}

/// A tensor read from a safetensors file, widened to f64.
#[derive(Clone, Debug)]
pub struct Arr {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

impl Arr {
    pub fn f32(&self) -> Vec<f32> {
        self.data.iter().map(|&v| v as f32).collect()
    }
    pub fn i32(&self) -> Vec<i32> {
        self.data.iter().map(|&v| v as i32).collect()
    }
}

pub fn load_safetensors(path: &Path) -> HashMap<String, Arr> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let st = SafeTensors::deserialize(&bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        let b = view.data();
        let data: Vec<f64> = match view.dtype() {
            Dtype::F32 => b
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
                .collect(),
            Dtype::F64 => b
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect(),
            Dtype::I32 => b
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
                .collect(),
            Dtype::I64 => b
                .chunks_exact(8)
                .map(|c| {
                    i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f64
                })
                .collect(),
            Dtype::U8 => b.iter().map(|&v| v as f64).collect(),
            other => panic!("{}: unsupported dtype {other:?} for {name}", path.display()),
        };
        out.insert(
            name.to_string(),
            Arr {
                shape: view.shape().to_vec(),
                data,
            },
        );
    }
    out
}

pub fn load_json(path: &Path) -> serde_json::Value {
    let s = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&s).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// One rasterizer fixture case.
pub struct RasterCase {
    pub name: String,
    pub t: HashMap<String, Arr>,
    pub json: serde_json::Value,
    pub gaussians: Gaussians<f32>,
    pub camera: Camera<f32>,
    pub settings: RenderSettings<f32>,
}

impl RasterCase {
    pub fn load(base: &Path) -> Self {
        let t = load_safetensors(&base.with_extension("safetensors"));
        let json = load_json(&base.with_extension("json"));
        let get = |k: &str| {
            t.get(k)
                .unwrap_or_else(|| panic!("{}: missing key {k}", base.display()))
        };
        let sh_degree = json["sh_degree"].as_u64().expect("sh_degree") as usize;
        let gaussians = Gaussians {
            means: get("means").f32(),
            quats_wxyz: get("quats_wxyz").f32(),
            log_scales: get("log_scales").f32(),
            opacity_logits: get("opacity_logits").f32(),
            sh: get("sh").f32(),
            sh_degree,
        };
        let v = get("viewmat_cam_from_world").f32();
        let k = get("K").f32();
        let mut m = [[0f32; 4]; 4];
        for i in 0..4 {
            for j in 0..4 {
                m[i][j] = v[4 * i + j];
            }
        }
        let camera = Camera {
            width: json["width"].as_u64().expect("width") as usize,
            height: json["height"].as_u64().expect("height") as usize,
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
            near: json["near_plane"].as_f64().expect("near") as f32,
            far: json["far_plane"].as_f64().expect("far") as f32,
            cam_from_world: m,
        };
        let bg = get("background").f32();
        let settings = RenderSettings {
            mode: json["rasterize_mode"]
                .as_str()
                .expect("mode")
                .parse::<RasterizeMode>()
                .expect("mode"),
            background: [bg[0], bg[1], bg[2]],
            eps2d: json["eps2d"].as_f64().expect("eps2d") as f32,
            radius_clip: json["radius_clip"].as_f64().expect("radius_clip") as f32,
            tile_size: 16,
        };
        RasterCase {
            name: base
                .file_name()
                .expect("name")
                .to_string_lossy()
                .into_owned(),
            t,
            json,
            gaussians,
            camera,
            settings,
        }
    }

    pub fn arr(&self, k: &str) -> &Arr {
        self.t
            .get(k)
            .unwrap_or_else(|| panic!("{}: missing key {k}", self.name))
    }
}

/// max |a - b| over the (optionally masked) elements, and max |b|.
pub fn max_diff(a: &[f64], b: &[f64], mask: Option<&[bool]>) -> (f64, f64) {
    assert_eq!(a.len(), b.len(), "length mismatch");
    let mut d = 0f64;
    let mut m = 0f64;
    for i in 0..a.len() {
        if mask.is_some_and(|mk| !mk[i]) {
            continue;
        }
        d = d.max((a[i] - b[i]).abs());
        m = m.max(b[i].abs());
    }
    (d, m)
}

/// The fixture README's gradient test: |a - r| <= 1e-3 |r| + 1e-4 max|r| for every element.
pub fn grad_close(name: &str, case: &str, a: &[f64], r: &[f64], rel: f64, floor: f64) {
    assert_eq!(
        a.len(),
        r.len(),
        "{case}/{name}: length {} vs {}",
        a.len(),
        r.len()
    );
    let m = r.iter().fold(0f64, |acc, v| acc.max(v.abs()));
    let mut worst = (0usize, 0f64);
    for i in 0..a.len() {
        let tol = rel * r[i].abs() + floor * m;
        let e = (a[i] - r[i]).abs();
        if e > tol {
            panic!(
                "{case}/{name}[{i}]: port {} vs reference {} (|diff| {e:.3e} > tol {tol:.3e}, max|ref| {m:.3e})",
                a[i], r[i]
            );
        }
        if m > 0.0 && e / m > worst.1 {
            worst = (i, e / m);
        }
    }
}
pub mod scenes;
