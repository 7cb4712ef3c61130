//! `nemosplat quality`: the scores of every fixture image through the binary (the cases the
//! fixture json lists, whatever their names), an image whose name lies about its format, and a
//! named error for a missing file.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

use std::path::{Path, PathBuf};
use std::process::Command;

fn fixtures() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    match std::env::var_os("NEMOSPLAT_FIXTURES") {
        Some(p) if Path::new(&p).is_absolute() => p.into(),
        Some(p) => root.join(p),
        None => root.join("../shared/fixtures"),
    }
}

fn quality(images: &[PathBuf]) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_nemosplat"))
        .args(["quality", "--json"])
        .args(images)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn quality_json_reports_the_fixture_scores() {
    let dir = fixtures().join("metrics/uciqe_uiqm");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("uciqe_uiqm.json")).unwrap())
            .unwrap();
    // Synthetic files lie beside the json; real ones are read as their decoded PNGs (the
    // fixture's decoder), relative to the shared folder above the fixtures.
    let shared = fixtures().join("..");
    let mut cases = Vec::new();
    let mut skipped = 0;
    for (key, e) in meta["images"].as_object().unwrap() {
        let file = match (e["kind"].as_str(), e["decoded_png"].as_str()) {
            (Some("synthetic"), _) => dir.join(e["file"].as_str().unwrap()),
            (_, Some(png)) => shared.join(png),
            _ => dir.join(e["file"].as_str().unwrap()),
        };
        if file.is_file() {
            cases.push((key.clone(), file, e.clone()));
        } else {
            skipped += 1;
        }
    }
    assert!(
        !cases.is_empty(),
        "no UCIQE / UIQM case found in {}",
        dir.display()
    );
    if skipped > 0 {
        eprintln!("{skipped} cases skipped: their image files are not present");
    }
    let files: Vec<PathBuf> = cases.iter().map(|c| c.1.clone()).collect();
    let rows = quality(&files);
    for (i, (key, _, e)) in cases.iter().enumerate() {
        for k in ["uciqe", "uiqm"] {
            let (got, want) = (rows[i][k].as_f64().unwrap(), e[k].as_f64().unwrap());
            assert!((got - want).abs() <= 1e-4, "{key} {k}: {got} vs {want}");
        }
    }

    let bad = Command::new(env!("CARGO_BIN_EXE_nemosplat"))
        .args(["quality", "/no/such/image.png"])
        .output()
        .unwrap();
    assert!(!bad.status.success(), "a missing image must fail");
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("/no/such/image.png"),
        "the error names the file"
    );
}

/// Real data sets hold JPEGs named `.png` (U45's `29.png`): read by content, they score as the
/// same file named `.jpg`.
#[test]
fn the_format_comes_from_the_content_not_the_name() {
    let tmp = tempfile::tempdir().unwrap();
    let (w, h) = (48u32, 40u32);
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 5) as u8, (y * 6) as u8, ((x + y) * 3) as u8])
    });
    let jpg = tmp.path().join("a.jpg");
    img.save_with_format(&jpg, image::ImageFormat::Jpeg)
        .unwrap();
    let lying = tmp.path().join("a.png");
    std::fs::copy(&jpg, &lying).unwrap();
    let rows = quality(&[jpg, lying]);
    for k in ["uciqe", "uiqm"] {
        assert_eq!(
            rows[0][k], rows[1][k],
            "{k}: .jpg and the JPEG named .png differ"
        );
    }
}
