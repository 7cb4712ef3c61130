//! Interrupted runs (`kill -9`, SIGKILL, which no handler sees): `reconstruct` killed while it
//! works leaves the previous complete output, or nothing where there was none, and the next run
//! clears the killed run's staging folder; `train` killed after a checkpoint resumes with
//! `--resume`, ends with each step logged once and exports its model.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_nemosplat"))
}

fn ok<S: AsRef<std::ffi::OsStr> + std::fmt::Debug>(args: &[S]) -> String {
    let o = bin().args(args).output().unwrap();
    assert!(
        o.status.success(),
        "nemosplat {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

/// A child process that is killed when dropped, so that a failing test leaves none running.
struct Running(Child);

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> Running {
    Running(
        bin()
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

/// Waits until `cond` holds (polling every 10 ms), at most `limit`; whether it did.
fn wait_for(limit: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        if cond() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    false
}

/// SIGKILLs `child` and reaps it; false when it had already exited.
fn kill9(child: &mut Running) -> bool {
    let running = child.0.try_wait().unwrap().is_none();
    let _ = child.0.kill();
    let _ = child.0.wait();
    running
}

/// The staging folders beside `dest` (`.NAME.partial-PID`).
fn staging(dest: &Path) -> Vec<PathBuf> {
    let name = dest.file_name().unwrap().to_string_lossy().into_owned();
    std::fs::read_dir(dest.parent().unwrap())
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with(&format!(".{name}.partial-"))
        })
        .collect()
}

/// Every file under `dir` with its bytes, sorted by path.
fn tree(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(dir).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn reconstruct_killed_leaves_the_previous_output_or_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = tmp.path().join("gt");
    ok(&[
        "synth",
        "--preset",
        "coral",
        "--frames",
        "8",
        "--size",
        "112x84",
        "--out",
        &s(&gt),
    ]);
    let out = tmp.path().join("rec");
    let args = |dest: &Path, force: bool| -> Vec<String> {
        let mut v = vec![
            "reconstruct".to_string(),
            s(&gt),
            "--model".into(),
            "tiny".into(),
        ];
        v.extend(["--out".into(), s(dest)]);
        if force {
            v.push("--force".into());
        }
        v
    };
    // How long a whole run takes here: the kills below come at fractions of it, so that they
    // land in the network, in the scene and in the writing.
    // The shorter of two runs: the first one also pays for cold caches, and a kill timed from
    // it can come after a warm run has finished.
    let whole = (0..2)
        .map(|k| {
            let t0 = Instant::now();
            ok(&args(&tmp.path().join(format!("timing{k}")), false));
            t0.elapsed()
        })
        .min()
        .unwrap();

    // No output yet: killed mid-way, nothing is at the destination. A run that this loaded
    // machine finished before the kill is removed and the kill tried earlier.
    let mut killed = false;
    for f in [0.6, 0.3, 0.15] {
        let mut child = spawn(&args(&out, false));
        std::thread::sleep(whole.mul_f64(f));
        if kill9(&mut child) {
            killed = true;
            break;
        }
        if out.exists() {
            std::fs::remove_dir_all(&out).unwrap();
        }
    }
    assert!(killed, "reconstruct ended before every kill");
    assert!(
        !out.exists(),
        "a killed first run left {} behind",
        out.display()
    );

    // A complete output (the next run also clears the killed run's staging folder), then
    // --force runs killed mid-way: the complete output stays, byte for byte.
    ok(&args(&out, false));
    assert!(
        staging(&out).is_empty(),
        "the next run removes a killed run's staging folder: {:?}",
        staging(&out)
    );
    let before = tree(&out);
    assert!(before.iter().any(|(p, _)| p.ends_with("summary.json")));
    let mut hits = 0;
    for f in [0.2, 0.5, 0.8, 0.95] {
        let mut child = spawn(&args(&out, true));
        std::thread::sleep(whole.mul_f64(f));
        if kill9(&mut child) {
            hits += 1;
            // The previous output byte for byte, or, where the kill came after the run had
            // swapped its finished output in (late kills on a loaded machine), that complete
            // output: the same files with the same bytes but for the two that carry timings.
            let now = tree(&out);
            let timed = |p: &Path| p.ends_with("summary.json") || p.ends_with("report.md");
            let same_but_timings = now.len() == before.len()
                && now
                    .iter()
                    .zip(&before)
                    .all(|((p, a), (q, b))| p == q && (a == b || timed(p)));
            assert!(
                same_but_timings,
                "killed at {f} of a run, the previous output changed"
            );
        }
    }
    assert!(
        hits >= 2,
        "only {hits} of 4 kills found reconstruct still running"
    );
}

#[test]
fn train_killed_after_a_checkpoint_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    ok(&[
        "synth",
        "--preset",
        "boulder",
        "--frames",
        "6",
        "--size",
        "112x84",
        "--seed",
        "3",
        "--out",
        &s(&data),
    ]);
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/smoke.toml");
    let run = tmp.path().join("run");
    let train = |resume: bool| -> Vec<String> {
        let mut v: Vec<String> = ["train", "--config"]
            .iter()
            .map(|x| x.to_string())
            .collect();
        v.extend([
            s(&config),
            "--data".into(),
            s(&data),
            "--out".into(),
            s(&run),
        ]);
        if resume {
            v.push("--resume".into());
        }
        v
    };
    let first = train(false);
    let mut child = spawn(&first);
    let checkpointed = wait_for(Duration::from_secs(300), || {
        run.join("checkpoint.json").is_file()
    });
    assert!(checkpointed, "train wrote no checkpoint");
    assert!(
        kill9(&mut child),
        "train ended before the kill (smoke.toml is too short)"
    );
    assert!(
        !run.join("model.safetensors").exists(),
        "a killed run exported no model"
    );
    let pos: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("checkpoint.json")).unwrap())
            .unwrap();
    let tensors = pos["tensors"]
        .as_str()
        .expect("checkpoint.json names its tensors file");
    assert!(
        run.join(tensors).is_file(),
        "{tensors} is beside checkpoint.json"
    );
    let at = pos["global_step"].as_u64().unwrap();

    let again = train(true);
    ok(&again);
    let log: Vec<serde_json::Value> = std::fs::read_to_string(run.join("log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let steps: Vec<u64> = log.iter().map(|r| r["step"].as_u64().unwrap()).collect();
    assert_eq!(
        steps,
        (0..8).collect::<Vec<u64>>(),
        "each of smoke.toml's 8 steps logged once (resumed from step {at})"
    );
    assert!(
        run.join("model.safetensors").is_file(),
        "the resumed run exported its model"
    );
    let left: Vec<String> = std::fs::read_dir(&run)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("checkpoint-"))
        .collect();
    assert_eq!(left.len(), 1, "one tensors file is kept: {left:?}");
}
