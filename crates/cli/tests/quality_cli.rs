//! `nemosplat quality`: scores of the fixture PNGs through the binary, and a named error for a
//! missing file.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

use std::path::Path;
use std::process::Command;

#[test]
fn quality_json_reports_the_fixture_scores() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let fixtures = match std::env::var_os("NEMOSPLAT_FIXTURES") {
        Some(p) if Path::new(&p).is_absolute() => p.into(),
        Some(p) => root.join(p),
        None => root.join("../shared/fixtures"),
    };
    let dir = fixtures.join("metrics/uciqe_uiqm");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("uciqe_uiqm.json")).unwrap())
            .unwrap();
    let key = "syn/syn_u8_cast_noise_64x48";
    let e = &meta["images"][key];
    let png = dir.join(e["file"].as_str().unwrap());
    let out = Command::new(env!("CARGO_BIN_EXE_nemosplat"))
        .args(["quality", "--json"])
        .arg(&png)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rows: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for k in ["uciqe", "uiqm"] {
        let (got, want) = (rows[0][k].as_f64().unwrap(), e[k].as_f64().unwrap());
        assert!((got - want).abs() <= 1e-4, "{k}: {got} vs {want}");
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
