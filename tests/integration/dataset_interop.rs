//! Interop: our files read with Python h5py the way robomimic's loader reads
//! them (tests/python/check_robomimic.py). Python comes from
//! `DEXBRIDGE_PYTHON` or `build/venv/bin/python`; when it is missing the
//! test is skipped, except under `CI=true`, where it fails.
use std::path::{Path, PathBuf};
use std::process::Command;

fn python() -> Option<PathBuf> {
    let p = std::env::var_os("DEXBRIDGE_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("build/venv/bin/python"));
    let works = Command::new(&p)
        .args(["-c", "import h5py, numpy"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if works {
        return Some(p);
    }
    if std::env::var("CI").as_deref() == Ok("true") {
        panic!(
            "{} with h5py is required under CI=true (make test creates it)",
            p.display()
        );
    }
    eprintln!("skipping: no python with h5py at {}", p.display());
    None
}

fn dexbridge(args: &[&str]) {
    let o = Command::new(env!("CARGO_BIN_EXE_dexbridge"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn check(py: &Path, file: &Path, episodes: usize) -> serde_json::Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/check_robomimic.py");
    let o = Command::new(py)
        .arg(&script)
        .arg(file)
        .arg(episodes.to_string())
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "h5py check of {} failed:\n{}",
        file.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn dataset_h5py_reads_like_robomimic() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.h5");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    // 12 episodes so that demo_10 sorts after demo_9 only by integer.
    dexbridge(&[
        "dataset",
        "record-synthetic",
        &s(&a),
        "--episodes",
        "12",
        "--steps",
        "20",
    ]);
    dexbridge(&["dataset", "filter", &s(&a), "--name", "good", "--success"]);
    dexbridge(&[
        "dataset",
        "split",
        &s(&a),
        "--val-ratio",
        "0.25",
        "--seed",
        "3",
    ]);
    let j = check(&py, &a, 12);
    assert_eq!(j["masks"]["valid"].as_array().unwrap().len(), 3);
    let b = dir.path().join("b.h5");
    dexbridge(&[
        "dataset",
        "record-synthetic",
        &s(&b),
        "--episodes",
        "3",
        "--steps",
        "20",
    ]);
    let m = dir.path().join("m.h5");
    dexbridge(&["dataset", "merge", &s(&a), &s(&b), "--out", &s(&m)]);
    check(&py, &m, 15);
    let p = dir.path().join("p.h5");
    dexbridge(&["dataset", "pack", &s(&m), "--out", &s(&p)]);
    // The packed file stands alone: move it away from every sidecar folder.
    let alone = tempfile::tempdir().unwrap();
    let moved = alone.path().join("packed.h5");
    std::fs::copy(&p, &moved).unwrap();
    check(&py, &moved, 15);
}
