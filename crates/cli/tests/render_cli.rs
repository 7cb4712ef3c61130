//! `nemosplat render` end to end: PLY files written by other tools render to the reference
//! images, outputs are complete files, and bad inputs fail before anything is written.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

#[path = "../../splat/tests/common/mod.rs"]
mod common;

use common::*;
use nemosplat_splat::ply::{write_ply, PlyFormat};
use nemosplat_splat::{render, RasterizeMode};
use std::path::Path;
use std::process::Command;

fn nemosplat() -> Command {
    Command::new(env!("CARGO_BIN_EXE_nemosplat"))
}

fn write_camera(
    path: &Path,
    w: usize,
    h: usize,
    k: [f32; 4],
    m: [[f32; 4]; 4],
    near: f32,
    far: f32,
) {
    let cam = serde_json::json!({
        "width": w, "height": h, "fx": k[0], "fy": k[1], "cx": k[2], "cy": k[3],
        "cam_from_world": m, "near": near, "far": far,
    });
    std::fs::write(path, serde_json::to_string_pretty(&cam).unwrap()).unwrap();
}

fn read_raw(path: &Path) -> std::collections::HashMap<String, Arr> {
    load_safetensors(path)
}

#[test]
fn render_of_every_raster_fixture_through_ply_matches_the_reference_image() {
    let dir = tempfile::tempdir().unwrap();
    for base in cases("raster") {
        let case = RasterCase::load(&base);
        let ply = dir.path().join(format!("{}.ply", case.name));
        write_ply(&ply, &case.gaussians, PlyFormat::BinaryLittleEndian).unwrap();
        let cam = dir.path().join(format!("{}.json", case.name));
        let c = &case.camera;
        write_camera(
            &cam,
            c.width,
            c.height,
            [c.fx, c.fy, c.cx, c.cy],
            c.cam_from_world,
            c.near,
            c.far,
        );
        let out = dir.path().join(format!("{}.png", case.name));
        let raw = dir.path().join(format!("{}.safetensors", case.name));
        let bg = case.settings.background;
        let mode = match case.settings.mode {
            RasterizeMode::Classic => "classic",
            RasterizeMode::Antialiased => "antialiased",
        };
        let st = nemosplat()
            .args(["render", "--scene"])
            .arg(&ply)
            .arg("--camera")
            .arg(&cam)
            .arg("--out")
            .arg(&out)
            .arg("--raw")
            .arg(&raw)
            .args([
                "--mode",
                mode,
                "--background",
                &format!("{},{},{}", bg[0], bg[1], bg[2]),
            ])
            .output()
            .unwrap();
        assert!(
            st.status.success(),
            "{}: {}",
            case.name,
            String::from_utf8_lossy(&st.stderr)
        );
        let got = read_raw(&raw);
        for (k, tol) in [("rgb", 1e-5), ("alpha", 1e-5)] {
            let (d, _) = max_diff(&got[k].data, &case.arr(&format!("{k}_f64")).data, None);
            assert!(
                d <= tol,
                "{}: {k} differs from the fixture by {d:.2e}",
                case.name
            );
        }
        let img = image::open(&out).unwrap().to_rgb8();
        assert_eq!(
            (img.width() as usize, img.height() as usize),
            (c.width, c.height),
            "{}: PNG size",
            case.name
        );
    }
}

#[test]
fn render_of_a_ply_written_by_plyfile_equals_the_library_on_its_decoded_arrays() {
    let root = fixtures_root().join("ply");
    let dir = tempfile::tempdir().unwrap();
    for name in ["gaussians_deg0", "gaussians_deg3"] {
        let ply = root.join(format!("{name}.ply"));
        let t = load_safetensors(&root.join(format!("{name}.safetensors")));
        let g = nemosplat_splat::Gaussians {
            means: t["means"].f32(),
            quats_wxyz: t["quats_wxyz"].f32(),
            log_scales: t["log_scales"].f32(),
            opacity_logits: t["opacity_logits"].f32(),
            sh: t["sh"].f32(),
            sh_degree: if name.ends_with('3') { 3 } else { 0 },
        };
        let mut m = [[0f32; 4]; 4];
        for (i, row) in m.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        m[2][3] = 6.0; // the scene sits around the origin; look at it from z = -6
        let cam_path = dir.path().join("cam.json");
        write_camera(&cam_path, 96, 72, [90.0, 90.0, 48.0, 36.0], m, 0.01, 1e10);
        let (out, raw, depth) = (
            dir.path().join("o.png"),
            dir.path().join("o.safetensors"),
            dir.path().join("d.png"),
        );
        let st = nemosplat()
            .args(["render", "--scene"])
            .arg(&ply)
            .arg("--camera")
            .arg(&cam_path)
            .arg("--out")
            .arg(&out)
            .arg("--raw")
            .arg(&raw)
            .arg("--depth")
            .arg(&depth)
            .output()
            .unwrap();
        assert!(
            st.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&st.stderr)
        );
        let cam = nemosplat_splat::Camera::<f64>::read(&cam_path)
            .unwrap()
            .cast::<f32>();
        let want = render(&g, &cam, &Default::default()).unwrap();
        assert!(
            want.num_visible() > 20,
            "{name}: the test camera must see the scene"
        );
        let got = read_raw(&raw);
        assert_eq!(got["rgb"].f32(), want.rgb, "{name}: rgb");
        assert_eq!(got["depth"].f32(), want.depth, "{name}: depth");
        let d = image::open(&depth).unwrap();
        assert!(
            matches!(d, image::DynamicImage::ImageLuma16(_)),
            "{name}: depth PNG must be 16-bit"
        );
    }
}

#[test]
fn bad_inputs_fail_with_the_file_named_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("never.png");
    let cam = dir.path().join("cam.json");
    let mut m = [[0f32; 4]; 4];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    write_camera(&cam, 32, 24, [30.0, 30.0, 16.0, 12.0], m, 0.01, 100.0);
    let run = |scene: &Path, camera: &Path| {
        nemosplat()
            .args(["render", "--scene"])
            .arg(scene)
            .arg("--camera")
            .arg(camera)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap()
    };
    let missing = dir.path().join("missing.ply");
    let r = run(&missing, &cam);
    assert!(!r.status.success(), "missing scene must fail");
    assert!(
        String::from_utf8_lossy(&r.stderr).contains("missing.ply"),
        "{}",
        String::from_utf8_lossy(&r.stderr)
    );
    let bad = dir.path().join("bad.ply");
    std::fs::write(&bad, b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nend_header\n\x00\x00").unwrap();
    let r = run(&bad, &cam);
    let err = String::from_utf8_lossy(&r.stderr).into_owned();
    assert!(!r.status.success() && err.contains("bad.ply"), "{err}");
    let ply = fixtures_root().join("ply/gaussians_deg0.ply");
    let bad_cam = dir.path().join("badcam.json");
    std::fs::write(&bad_cam, br#"{"width": 32, "height": 24, "fx": -1, "fy": 30, "cx": 16, "cy": 12, "cam_from_world": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}"#).unwrap();
    let r = run(&ply, &bad_cam);
    let err = String::from_utf8_lossy(&r.stderr).into_owned();
    assert!(
        !r.status.success() && err.contains("badcam.json") && err.contains("fx"),
        "{err}"
    );
    assert!(
        !out.exists(),
        "no output may be written when an input is bad"
    );
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        3,
        "only the three inputs: no output, no temporary file"
    );
}

/// `convert` between scene formats by extension and `render --scene X.spz`: a scene of the
/// benchmark's kind (`bench scene`: 20k Gaussians, SH degree 3) taken PLY -> .spz -> PLY renders
/// within 35 dB of the original (issue 18), the `.spz` and its PLY alike; a scene to a
/// non-scene extension is refused. (The PLY fixtures' extreme values, DC terms of +-8, are
/// outside what `.spz` stores: +-3.3.)
#[test]
fn scenes_convert_between_ply_splat_and_spz() {
    let dir = tempfile::tempdir().unwrap();
    let ply = dir.path().join("scene.ply");
    let cam = dir.path().join("cam.json");
    let st = nemosplat()
        .args([
            "bench", "scene", "--n", "20000", "--size", "160x120", "--out",
        ])
        .arg(&ply)
        .arg("--camera")
        .arg(&cam)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let spz = dir.path().join("a.spz");
    let back = dir.path().join("b.ply");
    for (from, to) in [(&ply, &spz), (&spz, &back)] {
        let st = nemosplat()
            .arg("convert")
            .arg(from)
            .arg(to)
            .output()
            .unwrap();
        assert!(
            st.status.success(),
            "convert {} {}: {}",
            from.display(),
            to.display(),
            String::from_utf8_lossy(&st.stderr)
        );
    }
    let rgb = |scene: &Path, tag: &str| {
        let raw = dir.path().join(format!("{tag}.safetensors"));
        let st = nemosplat()
            .args(["render", "--scene"])
            .arg(scene)
            .arg("--camera")
            .arg(&cam)
            .arg("--out")
            .arg(dir.path().join(format!("{tag}.png")))
            .arg("--raw")
            .arg(&raw)
            .output()
            .unwrap();
        assert!(
            st.status.success(),
            "{}",
            String::from_utf8_lossy(&st.stderr)
        );
        read_raw(&raw)["rgb"].f32()
    };
    let (a, b, c) = (rgb(&ply, "a"), rgb(&spz, "s"), rgb(&back, "b"));
    assert_eq!(b, c, "the .spz and its PLY conversion render alike");
    let mse = a
        .iter()
        .zip(&b)
        .map(|(x, y)| f64::from(x.clamp(0.0, 1.0) - y.clamp(0.0, 1.0)).powi(2))
        .sum::<f64>()
        / a.len() as f64;
    let psnr = 10.0 * (1.0 / mse.max(1e-20)).log10();
    assert!(psnr >= 35.0, "PLY -> .spz -> PLY renders at {psnr:.2} dB");
    eprintln!("PLY -> .spz -> PLY: {psnr:.2} dB");
    let bad = nemosplat()
        .arg("convert")
        .arg(&ply)
        .arg(dir.path().join("x.safetensors"))
        .output()
        .unwrap();
    assert!(!bad.status.success(), "a scene to .safetensors is refused");
}
