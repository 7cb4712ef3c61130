//! `nemosplat view` in a real browser: a small reconstruction (static scene as `.spz`, read by
//! Spark, an independent reader of our writer) served, loaded in Debian's headless Chromium by
//! `crates/view/browser-test/shot.mjs` (playwright-core; `scripts/ensure_browser.sh` installs
//! both) at input cameras with the water on and off, each screenshot held to our CPU render of
//! that camera (`images/`, `clean/`); and the server's refusals over plain HTTP.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_nemosplat"))
}

fn ok(args: &[&str]) {
    let o = bin().args(args).output().unwrap();
    assert!(
        o.status.success(),
        "nemosplat {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// A child process killed when dropped, so that a failing test leaves no server running.
struct Running(Child);

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `nemosplat view DIR --port 0` and returns it with the address it printed.
fn serve(dir: &Path) -> (Running, String) {
    let mut child = bin()
        .args(["view", dir.to_str().unwrap(), "--port", "0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let running = Running(child);
    let mut line = String::new();
    BufReader::new(stdout).read_line(&mut line).unwrap();
    let addr = line
        .split("http://")
        .nth(1)
        .and_then(|r| r.split('/').next())
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_string();
    (running, addr)
}

/// A raw request's status code.
fn status_of(addr: &str, request: &str) -> u16 {
    let mut s = TcpStream::connect(addr).unwrap();
    s.write_all(request.as_bytes()).unwrap();
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    let head = String::from_utf8_lossy(&out[..out.len().min(64)]).into_owned();
    head.split(' ').nth(1).unwrap_or("0").parse().unwrap_or(0)
}

fn rgb(path: &Path) -> (usize, usize, Vec<f64>) {
    let (w, h, v) = nemosplat_data::io::read_rgb8(path).unwrap();
    (w, h, v.iter().map(|&x| f64::from(x) / 255.0).collect())
}

/// A reconstruction of a short synthetic sequence with the static scene also as `.spz`.
fn small_reconstruction(tmp: &Path) -> PathBuf {
    let gt = tmp.join("gt");
    let rec = tmp.join("rec");
    let (gt_s, rec_s) = (gt.to_str().unwrap(), rec.to_str().unwrap());
    ok(&[
        "synth", "--preset", "boulder", "--frames", "4", "--size", "160x120", "--out", gt_s,
    ]);
    ok(&[
        "reconstruct",
        gt_s,
        "--model",
        "small",
        "--spz",
        "--out",
        rec_s,
    ]);
    assert!(
        rec.join("scene/static.spz").is_file(),
        "reconstruct --spz wrote no scene/static.spz"
    );
    rec
}

#[test]
fn the_viewer_renders_input_cameras_like_our_cpu_renderer_in_chromium() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = small_reconstruction(tmp.path());
    let (_server, addr) = serve(&rec);

    // The server: the page, the manifest, the scene; paths out of the folder and other methods
    // refused.
    for (request, status, what) in [
        ("GET / HTTP/1.1", 200, "the page"),
        ("GET /manifest.json HTTP/1.1", 200, "the manifest"),
        (
            "GET /recon/scene/static.spz HTTP/1.1",
            200,
            "the static scene",
        ),
        (
            "GET /recon/../gt/sequence.json HTTP/1.1",
            403,
            "a path out of the folder",
        ),
        (
            "GET /recon/%2e%2e/gt/sequence.json HTTP/1.1",
            403,
            "an escaped one",
        ),
        ("GET /recon//etc/passwd HTTP/1.1", 403, "an absolute one"),
        ("POST / HTTP/1.1", 405, "another method"),
        ("GET /recon/no-such-file HTTP/1.1", 404, "a missing file"),
    ] {
        let got = status_of(&addr, &format!("{request}\r\n\r\n"));
        assert_eq!(got, status, "{what}: {request:?}");
    }

    // The browser, at input cameras 1 and 3, water on and off.
    let shots = tmp.path().join("shots");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../view/browser-test/shot.mjs");
    let queries: Vec<String> = [1, 3]
        .iter()
        .flat_map(|k| ["on", "off"].map(|w| format!("frame={k}&camera=input&water={w}&ui=off")))
        .collect();
    let node = Command::new("node")
        .arg(&script)
        .arg(format!("http://{addr}"))
        .arg(&shots)
        .args(&queries)
        .output()
        .expect("node (run scripts/ensure_browser.sh)");
    assert!(
        node.status.success(),
        "browser screenshots failed (scripts/ensure_browser.sh installs chromium and playwright-core):\n{}\n{}",
        String::from_utf8_lossy(&node.stdout),
        String::from_utf8_lossy(&node.stderr)
    );
    for k in [1, 3] {
        for (water, cpu_dir) in [("on", "images"), ("off", "clean")] {
            let (w, h, browser) = rgb(&shots.join(format!("{k}-{water}.png")));
            let (cw, ch, cpu) = rgb(&rec.join(cpu_dir).join(format!("{k:06}.png")));
            assert_eq!((w, h), (cw, ch), "the canvas has the input's size");
            let psnr = nemosplat_eval::image::psnr(&browser, &cpu).unwrap();
            eprintln!("camera {k}, water {water}: browser vs CPU render {psnr:.2} dB");
            assert!(
                psnr >= 25.0,
                "camera {k}, water {water}: browser vs CPU render {psnr:.2} dB (< 25)"
            );
        }
    }
}

/// A folder that is not a reconstruction is refused with one line naming it, before serving.
#[test]
fn view_refuses_a_folder_that_is_not_a_reconstruction() {
    let tmp = tempfile::tempdir().unwrap();
    let o = bin()
        .args(["view", tmp.path().to_str().unwrap(), "--port", "0"])
        .output()
        .unwrap();
    assert!(!o.status.success(), "view of an empty folder must fail");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(tmp.path().to_str().unwrap()) && err.trim().lines().count() == 1,
        "one line naming the folder: {err}"
    );
}
