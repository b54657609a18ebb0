//! Interop: our files read with Python h5py the way robomimic's loader reads
//! them (tests/python/check_robomimic.py). Python comes from
//! `DEXBRIDGE_PYTHON` or `build/venv/bin/python`; when it is missing the
//! test is skipped, except under `CI=true`, where it fails.
use std::path::Path;
use std::process::Command;

use crate::common::{ok, python_with, record_synthetic};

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
    let Some(py) = python_with("h5py, numpy") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.h5");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    // 12 episodes so that demo_10 sorts after demo_9 only by integer.
    record_synthetic(&a, 12, 20);
    ok(&["dataset", "filter", &s(&a), "--name", "good", "--success"]);
    ok(&[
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
    record_synthetic(&b, 3, 20);
    let m = dir.path().join("m.h5");
    ok(&["dataset", "merge", &s(&a), &s(&b), "--out", &s(&m)]);
    check(&py, &m, 15);
    let p = dir.path().join("p.h5");
    ok(&["dataset", "pack", &s(&m), "--out", &s(&p)]);
    // The packed file stands alone: move it away from every sidecar folder.
    let alone = tempfile::tempdir().unwrap();
    let moved = alone.path().join("packed.h5");
    std::fs::copy(&p, &moved).unwrap();
    check(&py, &moved, 15);
}
