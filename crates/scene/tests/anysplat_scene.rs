//! Parity of unprojection, voxel fusion and activation with AnySplat on every case of
//! `$NEMOSPLAT_FIXTURES/anysplat/` (`tiny_gs` from the stored head output and means,
//! `voxel_synthetic` with exact ties, negative indices and extreme confidences).
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

use nemosplat_scene::gaussian::{raw_channels, GaussianSet};
use nemosplat_scene::unproject::{unproject, PixelCentre};
use nemosplat_scene::voxel::{voxel_indices, voxelize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn fixtures() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let base: PathBuf = match std::env::var_os("NEMOSPLAT_FIXTURES") {
        Some(p) if Path::new(&p).is_absolute() => p.into(),
        Some(p) => root.join(p),
        None => root.join("../shared/fixtures"),
    };
    base.join("anysplat")
}

/// A tensor as (shape, f32 values) or i32 values.
struct St(HashMap<String, (Vec<usize>, Vec<u8>, safetensors::Dtype)>);

impl St {
    fn open(p: &Path) -> St {
        let bytes = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        St(st
            .tensors()
            .into_iter()
            .map(|(k, v)| (k, (v.shape().to_vec(), v.data().to_vec(), v.dtype())))
            .collect())
    }
    fn f(&self, k: &str) -> Vec<f32> {
        let (_, b, d) = self.0.get(k).unwrap_or_else(|| panic!("no tensor {k}"));
        assert_eq!(*d, safetensors::Dtype::F32, "{k} dtype");
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    }
    fn i(&self, k: &str) -> Vec<i32> {
        let (_, b, d) = self.0.get(k).unwrap_or_else(|| panic!("no tensor {k}"));
        assert_eq!(*d, safetensors::Dtype::I32, "{k} dtype");
        b.chunks_exact(4)
            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    }
    fn shape(&self, k: &str) -> Vec<usize> {
        self.0[k].0.clone()
    }
}

fn check(what: &str, a: &[f32], b: &[f32], atol: f32, rtol: f32) {
    assert_eq!(a.len(), b.len(), "{what}: length");
    let mut worst = 0f32;
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let d = (x - y).abs();
        worst = worst.max(d);
        assert!(d <= atol + rtol * y.abs(), "{what}[{i}]: {x} vs {y}");
    }
    eprintln!("{what}: max |diff| {worst:.3e}");
}

/// Voxel indices exactly, fused means and features to the README's tolerances; `inter` is the
/// prefix of the index tensors (`inter.voxel.` or `inter.`).
fn check_voxels(st: &St, vx: &nemosplat_scene::voxel::Voxelized, inter: &str) {
    let ints = |v: &[u32]| v.iter().map(|&x| x as i32).collect::<Vec<_>>();
    let unique: Vec<i32> = vx.unique.iter().flatten().copied().collect();
    assert_eq!(
        unique,
        st.i(&format!("{inter}unique_voxels")),
        "unique voxels, in order"
    );
    assert_eq!(
        ints(&vx.inverse),
        st.i(&format!("{inter}inverse_indices")),
        "inverse"
    );
    assert_eq!(ints(&vx.counts), st.i(&format!("{inter}counts")), "counts");
    check(
        "voxel means",
        &vx.means,
        &st.f("output.voxel.means"),
        2e-6,
        0.0,
    );
    check(
        "voxel feats",
        &vx.feats,
        &st.f("output.voxel.feats"),
        5e-6,
        0.0,
    );
}

fn check_gaussians(st: &St, g: &GaussianSet) {
    check(
        "opacities",
        &g.opacities,
        &st.f("output.gaussians.opacities"),
        1e-6,
        0.0,
    );
    check(
        "scales",
        &g.scales,
        &st.f("output.gaussians.scales"),
        1e-12,
        1e-5,
    );
    check(
        "rotations",
        &g.rotations_xyzw,
        &st.f("output.gaussians.rotations"),
        1e-5,
        0.0,
    );
    check(
        "harmonics",
        &g.harmonics,
        &st.f("output.gaussians.harmonics"),
        1e-5,
        0.0,
    );
    check(
        "covariances",
        &g.covariances(),
        &st.f("output.gaussians.covariances"),
        1e-14,
        1e-5,
    );
}

/// Every case json of the AnySplat fixtures with `inputs_from` (a Gaussian-head case, whatever
/// its name), sorted by name.
fn gs_cases() -> Vec<(PathBuf, serde_json::Value)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(fixtures()).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "json") {
            let j: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            if j.get("inputs_from").is_some() {
                out.push((p, j));
            }
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    assert!(
        !out.is_empty(),
        "no Gaussian-head case in {}",
        fixtures().display()
    );
    out
}

#[test]
fn gs_cases_unprojection_fusion_and_activation() {
    for (path, j) in gs_cases() {
        eprintln!("== {}", path.display());
        gs_case(&path, &j);
    }
}

fn gs_case(path: &Path, j: &serde_json::Value) {
    let st = St::open(&path.with_extension("safetensors"));
    let from = j["inputs_from"]["file"]
        .as_str()
        .unwrap()
        .split_whitespace()
        .next()
        .unwrap();
    let inp = St::open(&fixtures().join(from));
    let map = &j["inputs_from"]["mapping"];
    let depth = inp.f(map["input.depth"].as_str().unwrap());
    let ext = inp.f(map["input.extrinsics"].as_str().unwrap());
    let intr = inp.f(map["input.intrinsics"].as_str().unwrap());
    let s = inp.shape(map["input.depth"].as_str().unwrap());
    let (v, h, w) = (s[1], s[2], s[3]);
    let mut means = Vec::new();
    for f in 0..v {
        let e = &ext[12 * f..12 * f + 12];
        let pose = [
            [e[0], e[1], e[2], e[3]],
            [e[4], e[5], e[6], e[7]],
            [e[8], e[9], e[10], e[11]],
        ];
        let k = &intr[9 * f..9 * f + 9];
        means.extend(
            unproject(
                &depth[h * w * f..h * w * (f + 1)],
                w,
                h,
                [k[0], k[4], k[2], k[5]],
                &pose,
                PixelCentre::Integer,
            )
            .unwrap(),
        );
    }
    check("means", &means, &st.f("output.means"), 1e-6, 0.0);

    // Voxelisation from the stored means (bit-exact input) and raw channels, (v, h, w) order:
    // it needs every frame's raw channels, which a case may store for some frames only.
    let stored_means = st.f("output.means");
    let frames_stored: Vec<u64> = j["raw_gs_frames_stored"]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x.as_u64()).collect())
        .unwrap_or_default();
    if !(0..v as u64).all(|f| frames_stored.contains(&f)) {
        eprintln!(
            "{}: voxelisation skipped (raw channels stored for frames {frames_stored:?} of {v})",
            path.display()
        );
    } else {
        voxel_stages(&st, j, &stored_means, v, h * w);
    }
    let sh_degree = j["config"]["gaussian_adapter"]["sh_degree"]
        .as_u64()
        .unwrap_or(4) as usize;
    let g = GaussianSet::activate(
        &st.f("output.voxel.means"),
        &st.f("output.voxel.feats"),
        sh_degree,
        0.0,
    )
    .unwrap();
    check_gaussians(&st, &g);
}

fn voxel_stages(st: &St, j: &serde_json::Value, stored_means: &[f32], v: usize, hw: usize) {
    let c = st.f("output.raw_gs.frame0").len() / hw;
    let (mut feats, mut conf) = (Vec::new(), Vec::new());
    for f in 0..v {
        let raw = st.f(&format!("output.raw_gs.frame{f}"));
        for p in 0..hw {
            for ch in 0..c - 1 {
                feats.push(raw[ch * hw + p]);
            }
            conf.push(raw[(c - 1) * hw + p]);
        }
    }
    let vs = j["config"]["voxel_size_fixture"].as_f64().unwrap() as f32;
    let vx = voxelize(stored_means, &feats, &conf, vs).unwrap();
    check_voxels(st, &vx, "inter.voxel.");
    let repo = j["config"]["voxel_size_repo"].as_f64().unwrap() as f32;
    let vr = voxelize(stored_means, &feats, &conf, repo).unwrap();
    assert_eq!(
        vr.inverse.iter().map(|&x| x as i32).collect::<Vec<_>>(),
        st.i("inter.voxel_repo_size.inverse_indices"),
        "repo voxel size, with ties"
    );
}

#[test]
fn voxel_cases_ties_negative_indices_and_extreme_confidences() {
    let mut n = 0;
    for e in std::fs::read_dir(fixtures()).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_none_or(|x| x != "json") {
            continue;
        }
        let j: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        // A voxel-only case: points, features and confidences in, voxels out.
        if j.get("voxel_size").is_some() && j.get("inputs_from").is_none() {
            eprintln!("== {}", p.display());
            voxel_case(&p, &j);
            n += 1;
        }
    }
    assert!(n > 0, "no voxel case in {}", fixtures().display());
}

fn voxel_case(path: &Path, j: &serde_json::Value) {
    let st = St::open(&path.with_extension("safetensors"));
    let vs = j["voxel_size"].as_f64().unwrap() as f32;
    let pts = st.f("input.points");
    let idx: Vec<i32> = voxel_indices(&pts, vs).into_iter().flatten().collect();
    assert_eq!(
        idx,
        st.i("inter.voxel_indices"),
        "round half to even, -0 to 0"
    );
    let vx = voxelize(&pts, &st.f("input.feats"), &st.f("input.conf"), vs).unwrap();
    check_voxels(&st, &vx, "inter.");
    // The activation's degree from the feature width: 3 (d + 1)^2 colour channels + 8.
    let f = vx.feats.len() / (vx.means.len() / 3).max(1);
    let degree = (0..=4)
        .find(|&d| raw_channels(d) == f)
        .unwrap_or_else(|| panic!("{}: {f} feature channels fit no SH degree", path.display()));
    let g = GaussianSet::activate(&vx.means, &vx.feats, degree, 0.0).unwrap();
    check_gaussians(&st, &g);
}
