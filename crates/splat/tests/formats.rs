//! PLY and `.splat` I/O against every file in `$NEMOSPLAT_FIXTURES/ply/`: decoded values, byte-exact
//! re-encoding, lossless round trips (ASCII, binary, degree 0 to 4), quantisation bounds of
//! `.splat`, and clear errors for malformed or truncated files.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

mod common;
use common::scenes::random_scene;
use common::*;
use nemosplat_splat::ply::{encode_ply, parse_ply, read_ply, write_ply, PlyFormat};
use nemosplat_splat::splat_format::{
    encode_splat, gaussians_to_records, parse_splat_records, read_splat, records_to_gaussians,
};
use nemosplat_splat::{render, RenderSettings};
use std::path::{Path, PathBuf};

fn ply_cases() -> Vec<PathBuf> {
    let cases: Vec<PathBuf> = cases("ply")
        .into_iter()
        .filter(|b| b.with_extension("ply").exists())
        .collect();
    assert!(!cases.is_empty(), "no PLY fixture cases found");
    cases
}

#[test]
fn ply_fixtures_decode_exactly_and_reencode_byte_identically() {
    for base in ply_cases() {
        let path = base.with_extension("ply");
        let t = load_safetensors(&base.with_extension("safetensors"));
        let g = read_ply(&path).expect("read ply");
        let get = |k: &str| t[k].f32();
        assert_eq!(g.means, get("means"), "{}: means", path.display());
        assert_eq!(g.quats_wxyz, get("quats_wxyz"), "{}: quats", path.display());
        assert_eq!(
            g.log_scales,
            get("log_scales"),
            "{}: log_scales",
            path.display()
        );
        assert_eq!(
            g.opacity_logits,
            get("opacity_logits"),
            "{}: opacity",
            path.display()
        );
        assert_eq!(g.sh, get("sh"), "{}: sh", path.display());
        let bytes = std::fs::read(&path).expect("read");
        let ours = encode_ply(&g, PlyFormat::BinaryLittleEndian).expect("encode");
        assert!(
            ours == bytes,
            "{}: re-encoded file differs from the fixture",
            path.display()
        );
        let meta = load_json(&base.with_extension("json"));
        let names: Vec<String> = meta["property_names"]
            .as_array()
            .expect("property_names")
            .iter()
            .map(|v| v.as_str().expect("name").to_string())
            .collect();
        assert_eq!(
            nemosplat_splat::ply::property_names(g.sh_degree),
            names,
            "property order"
        );
    }
}

#[test]
fn ply_round_trips_are_lossless_for_every_degree_and_format() {
    let dir = tempfile::tempdir().expect("tempdir");
    for degree in 0..=4 {
        let g = random_scene::<f32>(40 + degree as u64, 37, degree);
        for fmt in [
            PlyFormat::Ascii,
            PlyFormat::BinaryLittleEndian,
            PlyFormat::BinaryBigEndian,
        ] {
            let p = dir.path().join(format!("d{degree}_{fmt:?}.ply"));
            write_ply(&p, &g, fmt).expect("write");
            let back = read_ply(&p).expect("read back");
            assert_eq!(back, g, "degree {degree} {fmt:?} round trip");
        }
    }
    // Degree 4 has 72 f_rest properties.
    let text = String::from_utf8_lossy(
        &encode_ply(&random_scene::<f32>(1, 2, 4), PlyFormat::Ascii).expect("enc"),
    )
    .into_owned();
    assert!(
        text.contains("property float f_rest_71\n") && !text.contains("f_rest_72"),
        "degree 4 layout"
    );
}

#[test]
fn ply_properties_are_found_by_name_in_any_order() {
    let g = random_scene::<f32>(3, 5, 1);
    let bytes = encode_ply(&g, PlyFormat::Ascii).expect("enc");
    let text = String::from_utf8(bytes).expect("utf8");
    let (header, body) = text.split_once("end_header\n").expect("header");
    let mut props: Vec<&str> = header
        .lines()
        .filter(|l| l.starts_with("property"))
        .collect();
    let other: Vec<&str> = header
        .lines()
        .filter(|l| !l.starts_with("property"))
        .collect();
    // Reverse the property order and every row with it.
    props.reverse();
    let rows: Vec<String> = body
        .lines()
        .map(|l| l.split(' ').rev().collect::<Vec<_>>().join(" "))
        .collect();
    let shuffled = format!(
        "{}\n{}\nend_header\n{}\n",
        other.join("\n"),
        props.join("\n"),
        rows.join("\n")
    );
    let back = parse_ply(Path::new("shuffled.ply"), shuffled.as_bytes()).expect("parse");
    assert_eq!(back, g, "reordered properties");
}

fn expect_err(bytes: &[u8], needles: &[&str]) {
    let e = parse_ply(Path::new("bad/scene.ply"), bytes).expect_err("must fail");
    let msg = e.to_string();
    assert!(
        msg.contains("bad/scene.ply"),
        "error must name the file: {msg}"
    );
    for n in needles {
        assert!(msg.contains(n), "error must mention `{n}`: {msg}");
    }
}

#[test]
fn malformed_ply_files_give_clear_errors() {
    let g = random_scene::<f32>(4, 6, 3);
    let good = encode_ply(&g, PlyFormat::BinaryLittleEndian).expect("enc");
    // Truncated inside vertex 5: 62 properties of 4 bytes; cut 10 bytes into the last row.
    let header_len = good
        .windows(11)
        .position(|w| w == b"end_header\n")
        .expect("hdr")
        + 11;
    let cut = &good[..header_len + 5 * 248 + 6];
    expect_err(cut, &["truncated", "vertex 5", "property `y`"]);
    let text = String::from_utf8_lossy(&good[..header_len]).into_owned();
    let drop_prop = text.replace("property float opacity\n", "");
    expect_err(drop_prop.as_bytes(), &["opacity"]);
    expect_err(b"plx\nformat ascii 1.0\nend_header\n", &["not a PLY"]);
    expect_err(
        b"ply\nformat ascii 1.0\nelement vertex 1\n",
        &["end_header"],
    );
    let bad_rest = text.replace("property float f_rest_44\n", "");
    expect_err(bad_rest.as_bytes(), &["f_rest"]);
    let bad_type = text.replace("property float x\n", "property quaternion x\n");
    expect_err(bad_type.as_bytes(), &["x", "type"]);
    let ascii = String::from_utf8(encode_ply(&g, PlyFormat::Ascii).expect("enc")).expect("utf8");
    let nan = ascii.replacen("end_header\n", "end_header\nnan ", 1);
    expect_err(nan.as_bytes(), &["vertex 0", "`x`", "not finite"]);
    let word = ascii.replacen("end_header\n", "end_header\nbanana ", 1);
    expect_err(word.as_bytes(), &["banana"]);
    let short = ascii.rsplit_once(' ').expect("space").0.to_string();
    expect_err(short.as_bytes(), &["truncated", "rot_3"]);
    let missing = Path::new("/nonexistent/file.ply");
    let e = read_ply(missing).expect_err("missing");
    assert!(e.to_string().contains("/nonexistent/file.ply"), "{e}");
}

#[test]
fn splat_fixture_decodes_and_our_writer_reproduces_it_byte_for_byte() {
    let root = fixtures_root().join("ply");
    let splat = root.join("gaussians_deg3.splat");
    let expected = load_safetensors(&root.join("gaussians_deg3_splat_expected.safetensors"));
    let bytes = std::fs::read(&splat).expect("read splat");
    let recs = parse_splat_records(&splat, &bytes).expect("parse");
    let n = recs.len();
    assert_eq!(n, expected["position"].shape[0], "record count");
    let rgba = expected["rgba_u8"].i32();
    let rot = expected["rot_u8_wxyz"].i32();
    let pos = expected["position"].f32();
    let scale = expected["scale"].f32();
    let qd = expected["quat_wxyz_decoded"].f32();
    for (i, r) in recs.iter().enumerate() {
        assert_eq!(
            r.position.to_vec(),
            pos[3 * i..3 * i + 3].to_vec(),
            "record {i} position"
        );
        assert_eq!(
            r.scale.to_vec(),
            scale[3 * i..3 * i + 3].to_vec(),
            "record {i} scale"
        );
        assert_eq!(
            r.rgba.map(|b| b as i32).to_vec(),
            rgba[4 * i..4 * i + 4].to_vec(),
            "record {i} rgba"
        );
        assert_eq!(
            r.rot_wxyz.map(|b| b as i32).to_vec(),
            rot[4 * i..4 * i + 4].to_vec(),
            "record {i} rot"
        );
        assert_eq!(
            r.quat_decoded().to_vec(),
            qd[4 * i..4 * i + 4].to_vec(),
            "record {i} decoded quat"
        );
    }
    let g = read_ply(&root.join("gaussians_deg3.ply")).expect("ply");
    let ours = parse_splat_records(
        &splat,
        &encode_splat(&gaussians_to_records(&g).expect("records")),
    )
    .expect("reparse");
    // Every byte is identical except the linear scales: convert.py takes numpy's float32 `exp`
    // (SIMD, up to ~2.5 ulp off), ours is correctly rounded, so they may differ by a few ulp.
    for (i, (a, b)) in ours.iter().zip(&recs).enumerate() {
        assert_eq!(a.position, b.position, "record {i}: position");
        assert_eq!(a.rgba, b.rgba, "record {i}: rgba");
        assert_eq!(a.rot_wxyz, b.rot_wxyz, "record {i}: rotation");
        for k in 0..3 {
            let ulps = (a.scale[k].to_bits() as i64 - b.scale[k].to_bits() as i64).abs();
            assert!(
                ulps <= 3,
                "record {i}: scale {} vs {} ({ulps} ulp)",
                a.scale[k],
                b.scale[k]
            );
        }
    }
    let back = read_splat(&splat).expect("read_splat");
    assert_eq!(back.len(), n, "gaussians from .splat");
}

#[test]
fn splat_round_trip_is_within_quantisation() {
    let g = random_scene::<f32>(9, 64, 0);
    let recs = gaussians_to_records(&g).expect("records");
    let back = records_to_gaussians(&recs);
    let recs2 = gaussians_to_records(&back).expect("records again");
    // Positions and scales are float32 (lossless up to exp/ln), bytes are stable on a second pass
    // up to one step of the 8-bit quantisation.
    let by_pos = |mut v: Vec<nemosplat_splat::splat_format::SplatRecord>| {
        v.sort_by(|a, b| a.position.partial_cmp(&b.position).expect("finite"));
        v
    };
    // A second pass may reorder records whose quantised sort keys now tie or swap.
    let (recs, recs2) = (by_pos(recs), by_pos(recs2));
    for (a, b) in recs.iter().zip(&recs2) {
        assert_eq!(a.position, b.position, "position");
        for k in 0..3 {
            assert!(
                (a.scale[k] - b.scale[k]).abs() <= 1e-6 * a.scale[k],
                "scale"
            );
        }
        for k in 0..4 {
            assert!(
                (a.rgba[k] as i32 - b.rgba[k] as i32).abs() <= 1,
                "rgba {:?} vs {:?}",
                a.rgba,
                b.rgba
            );
            assert!(
                (a.rot_wxyz[k] as i32 - b.rot_wxyz[k] as i32).abs() <= 1,
                "rot"
            );
        }
    }
    let e = parse_splat_records(Path::new("x.splat"), &[0u8; 45]).expect_err("truncated");
    assert!(
        e.to_string().contains("x.splat") && e.to_string().contains("record 1"),
        "{e}"
    );
}

#[test]
fn sizes_in_headers_are_checked_before_allocating() {
    // A PLY whose header claims ~1e12 vertices: an error naming the file, not an abort.
    let dir = tempfile::tempdir().unwrap();
    for fmt in ["binary_little_endian", "ascii"] {
        let p = dir.path().join(format!("huge_{fmt}.ply"));
        let props: String = [
            "x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
            "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
        ]
        .iter()
        .map(|p| format!("property float {p}\n"))
        .collect();
        let header =
            format!("ply\nformat {fmt} 1.0\nelement vertex 999999999999\n{props}end_header\n");
        let mut bytes = header.into_bytes();
        bytes.extend_from_slice(&[0u8; 64]);
        std::fs::write(&p, &bytes).unwrap();
        let e = nemosplat_splat::ply::read_ply(&p).unwrap_err().to_string();
        assert!(
            e.contains("huge_") && e.contains("999999999999"),
            "{fmt}: {e}"
        );
    }
    // A camera of 1e8 x 1e8 pixels is refused by its size.
    let p = dir.path().join("camera.json");
    std::fs::write(
        &p,
        r#"{"width": 100000000, "height": 100000000, "fx": 1, "fy": 1, "cx": 0, "cy": 0,
            "cam_from_world": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}"#,
    )
    .unwrap();
    let e = nemosplat_splat::Camera::<f64>::read(&p)
        .unwrap_err()
        .to_string();
    assert!(e.contains("camera.json") && e.contains("limit"), "{e}");
}

/// PSNR (dB) of two renders in [0, 1] (the metrics crate is above this one; a plain one here).
fn render_psnr(a: &[f32], b: &[f32]) -> f64 {
    let mse = a
        .iter()
        .zip(b)
        .map(|(x, y)| f64::from(x.clamp(0.0, 1.0) - y.clamp(0.0, 1.0)).powi(2))
        .sum::<f64>()
        / a.len() as f64;
    10.0 * (1.0 / mse.max(1e-20)).log10()
}

/// PLY -> .spz -> PLY: the scene renders within 35 dB of the original (issue 18's bar), from
/// several views, at every SH degree; the attributes are within the format's quantisation.
#[test]
fn spz_round_trip_renders_like_the_original() {
    use nemosplat_splat::spz::{read_spz, write_spz};
    let dir = tempfile::tempdir().unwrap();
    for degree in [0usize, 1, 3] {
        let g = nemosplat_splat::bench::scene_of_degree(4000, 7 + degree as u64, degree);
        let ply = dir.path().join(format!("a{degree}.ply"));
        write_ply(&ply, &g, PlyFormat::BinaryLittleEndian).unwrap();
        let spz = dir.path().join(format!("a{degree}.spz"));
        write_spz(&spz, &read_ply(&ply).unwrap()).unwrap();
        let back = read_spz(&spz).unwrap();
        assert_eq!(back.len(), g.len(), "count");
        assert_eq!(back.sh_degree, degree, "degree");
        for (a, b) in g.means.iter().zip(&back.means) {
            assert!((a - b).abs() <= 0.5 / 4096.0 + 1e-6, "position {a} vs {b}");
        }
        for (a, b) in g.log_scales.iter().zip(&back.log_scales) {
            if *a > -10.0 && *a < 5.9 {
                assert!((a - b).abs() <= 1.0 / 32.0 + 1e-5, "log-scale {a} vs {b}");
            }
        }
        let size = std::fs::metadata(&spz).unwrap().len();
        let ply_size = std::fs::metadata(&ply).unwrap().len();
        assert!(
            size * 3 < ply_size,
            ".spz {size} bytes against PLY {ply_size}"
        );
        let s = RenderSettings::default();
        for (w, h, yaw) in [(160usize, 120usize, 0.0f32), (200, 150, 0.25)] {
            let mut cam = nemosplat_splat::bench::camera(w, h);
            let (sn, cs) = yaw.sin_cos();
            cam.cam_from_world[0][0] = cs;
            cam.cam_from_world[0][2] = sn;
            cam.cam_from_world[2][0] = -sn;
            cam.cam_from_world[2][2] = cs;
            let ra = render(&g, &cam, &s).unwrap();
            let rb = render(&back, &cam, &s).unwrap();
            let p = render_psnr(&ra.rgb, &rb.rgb);
            assert!(
                p >= 35.0,
                "degree {degree}, view {w}x{h} yaw {yaw}: {p:.2} dB"
            );
        }
    }
}

/// Bad `.spz` files are refused naming the file: not gzip, wrong magic, a count that lies,
/// a gzip bomb.
#[test]
fn bad_spz_files_are_refused() {
    use nemosplat_splat::spz::{pack, read_spz};
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let gz = |name: &str, raw: &[u8]| {
        let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
        e.write_all(raw).unwrap();
        let p = dir.path().join(name);
        std::fs::write(&p, e.finish().unwrap()).unwrap();
        p
    };
    let expect = |p: &Path, needle: &str| {
        let e = read_spz(p).unwrap_err().to_string();
        assert!(
            e.contains(p.file_name().unwrap().to_str().unwrap()) && e.contains(needle),
            "{e}"
        );
    };
    let plain = dir.path().join("plain.spz");
    std::fs::write(&plain, b"not gzip").unwrap();
    expect(&plain, "gzip");
    expect(&gz("magic.spz", &[0u8; 32]), "NGSP");
    let mut raw = pack(&nemosplat_splat::bench::scene(10, 1)).unwrap();
    raw[8..12].copy_from_slice(&4_000_000_000u32.to_le_bytes());
    expect(&gz("lying.spz", &raw), "claims");
    let short = pack(&nemosplat_splat::bench::scene(10, 1)).unwrap();
    expect(&gz("short.spz", &short[..short.len() - 5]), "claims");
    expect(&gz("bomb.spz", &vec![0u8; 64 << 20]), "times its size");
}
