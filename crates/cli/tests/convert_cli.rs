//! `nemosplat convert`: a PyTorch checkpoint written the way `torch.save` writes it (by a
//! standard-library script, no torch needed) converts to safetensors that load into the case's
//! configuration (read from its json) and reproduce the fixture's depth, for every batch case of
//! the StreamVGGT fixtures; the track head is dropped; junk is refused.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

// The model crate's fixture helpers (case discovery, the configuration of a case's json).
#[path = "../../model/tests/common.rs"]
mod common;

use candle_core::{DType, Device};
use nemosplat_model::GeometryNet;
use std::path::Path;
use std::process::Command;

#[test]
fn pth_converts_and_loads() {
    for (name, j) in common::cases("batch") {
        convert_case(&name, &j);
    }
}

fn convert_case(name: &str, j: &serde_json::Value) {
    let tmp = tempfile::tempdir().unwrap();
    let src = common::fixture_dir().join(format!("{name}.safetensors"));
    let src_tensors = candle_core::safetensors::load(&src, &Device::Cpu).unwrap();
    let weights = src_tensors
        .keys()
        .filter(|k| k.starts_with("weights."))
        .count();
    let pth = tmp.path().join("checkpoints.pth");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/make_pth.py");
    let st = Command::new("python3")
        .arg(&script)
        .arg(&src)
        .arg(&pth)
        .args([
            "weights.",
            "--nest",
            "model",
            "--extra",
            "track_head.fmap.weight",
        ])
        .status()
        .expect("python3 (standard library only) writes the test checkpoint");
    assert!(st.success(), "make_pth.py failed");
    let out = tmp.path().join("ck.safetensors");
    let run = Command::new(env!("CARGO_BIN_EXE_nemosplat"))
        .arg("convert")
        .arg(&pth)
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let msg = String::from_utf8_lossy(&run.stdout);
    assert!(
        msg.contains(&format!("{weights} tensors")) && msg.contains("1 point/track-head"),
        "{name}: {msg}"
    );
    let net = GeometryNet::load(&out, &common::config(j), DType::F32, &Device::Cpu).unwrap();
    let t = src_tensors;
    let o = net.forward_batch(&t["input.images"]).unwrap();
    let d = (o.depth - &t["output.depth"])
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap();
    let d = d.to_scalar::<f32>().unwrap();
    assert!(
        d < 3e-5,
        "depth from the converted checkpoint: max |diff| {d}"
    );

    let junk = tmp.path().join("junk.pth");
    std::fs::write(&junk, b"PK not really").unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_nemosplat"))
        .arg("convert")
        .arg(&junk)
        .arg(tmp.path().join("x.safetensors"))
        .output()
        .unwrap();
    assert!(!run.status.success(), "junk refused");
    assert!(
        String::from_utf8_lossy(&run.stderr).contains("junk.pth"),
        "error names the file"
    );
    assert!(
        !tmp.path().join("x.safetensors").exists(),
        "nothing written"
    );
}

/// A crafted checkpoint whose pickle calls `os.system` is refused without running anything, in
/// one line naming the file (no backtrace unless RUST_BACKTRACE asks for one), writing nothing.
#[test]
fn crafted_pickle_is_refused_in_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    let marker = tmp.path().join("pwned");
    let evil = tmp.path().join("evil.pth");
    let script = format!(
        "import pickle, zipfile\n\
         class E:\n    def __reduce__(self):\n        import os\n        return (os.system, ('touch {}',))\n\
         z = zipfile.ZipFile('{}', 'w')\n\
         z.writestr('archive/data.pkl', pickle.dumps(E(), protocol=2))\n\
         z.writestr('archive/version', b'3\\n')\n\
         z.close()\n",
        marker.display(),
        evil.display()
    );
    let st = Command::new("python3")
        .args(["-c", &script])
        .status()
        .unwrap();
    assert!(st.success(), "writing the crafted checkpoint failed");
    let out = tmp.path().join("x.safetensors");
    let run = Command::new(env!("CARGO_BIN_EXE_nemosplat"))
        .arg("convert")
        .arg(&evil)
        .arg(&out)
        .env_remove("RUST_BACKTRACE")
        .env_remove("RUST_LIB_BACKTRACE")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        !run.status.success(),
        "the crafted checkpoint must be refused"
    );
    assert!(!marker.exists(), "the pickle's call ran");
    assert!(!out.exists(), "nothing may be written");
    assert!(err.contains("evil.pth"), "the error names the file: {err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
}
