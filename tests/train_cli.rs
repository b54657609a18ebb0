//! Drives `dexbridge train` and `dexbridge eval` end to end: BC on an HDF5
//! dataset with a TOML config, evaluation as JSON, resume, and clear
//! one-line errors on bad input.

use std::path::Path;

use dexbridge::sim::{TaskKind, TaskSpec};
use dexbridge::train::demos::write_expert_dataset;

mod common;
use common::bin;

fn dataset(dir: &Path) -> std::path::PathBuf {
    let p = dir.join("demos.h5");
    let mut spec = TaskSpec::new(TaskKind::Lift);
    spec.max_steps = 80;
    write_expert_dataset(&p, &spec, 3, 1, 0.34).unwrap();
    p
}

#[test]
fn train_bc_then_eval_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    let cfg = dir.path().join("small.toml");
    std::fs::write(
        &cfg,
        "loss = \"mse\"\nhidden = [32, 32]\nepochs = 3\nbatch_size = 64\neval_every = 3\neval_episodes = 2\nlr = 0.001\n",
    )
    .unwrap();
    let run = dir.path().join("run");
    let out = bin()
        .args(["train", "bc", "--task", "lift", "--json", "--dataset"])
        .arg(&data)
        .arg("--out")
        .arg(&run)
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["epochs"], 3);
    assert!(s["best_success"].is_array(), "{s}");
    for f in [
        "checkpoints/best.safetensors",
        "checkpoints/best.json",
        "checkpoints/last.optim.safetensors",
        "log.csv",
        "config.json",
    ] {
        assert!(run.join(f).is_file(), "{f}");
    }
    let side: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("checkpoints/best.json")).unwrap())
            .unwrap();
    assert_eq!(side["algorithm"], "bc-mse");
    assert_eq!(side["dataset"]["train_key"], "train");
    assert_eq!(side["obs_keys"][4], "object_pos");

    // Resume to five epochs: two more rows in the log.
    let out = bin()
        .args([
            "train",
            "bc",
            "--task",
            "lift",
            "--json",
            "--resume",
            "--epochs",
            "5",
            "--dataset",
        ])
        .arg(&data)
        .arg("--out")
        .arg(&run)
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let log = std::fs::read_to_string(run.join("log.csv")).unwrap();
    assert_eq!(log.lines().count(), 6, "{log}");

    let eval = |seed: &str| {
        let out = bin()
            .arg("eval")
            .arg(&run)
            .args([
                "--task",
                "lift",
                "--episodes",
                "2",
                "--seed",
                seed,
                "--json",
            ])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        v
    };
    let a = eval("7");
    assert_eq!(a["success"]["episodes"], 2);
    assert!(a["success"]["ci_high"].as_f64().unwrap() > 0.0);
    assert!(a["failures"].is_object());
    let b = eval("7");
    assert_eq!(a["episodes"], b["episodes"], "same seed, same episodes");
}

#[test]
fn bad_input_is_a_one_line_error() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    let out = bin()
        .args([
            "train",
            "bc",
            "--task",
            "lift",
            "--train-key",
            "experts_only",
            "--dataset",
        ])
        .arg(&data)
        .arg("--out")
        .arg(dir.path().join("r"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("experts_only"), "{err}");

    let bad_cfg = dir.path().join("bad.json");
    std::fs::write(&bad_cfg, "{\"epochz\": 3}").unwrap();
    let out = bin()
        .args(["train", "bc", "--task", "lift", "--dataset"])
        .arg(&data)
        .arg("--out")
        .arg(dir.path().join("r"))
        .arg("--config")
        .arg(&bad_cfg)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("epochz"));

    let out = bin()
        .arg("eval")
        .arg(dir.path().join("missing.safetensors"))
        .args(["--task", "lift"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing"));
}
