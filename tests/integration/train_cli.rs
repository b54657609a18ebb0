//! Drives `dexbridge train` and `dexbridge eval` end to end: BC on an HDF5
//! dataset with a TOML config, evaluation as JSON, resume, and clear
//! one-line errors on bad input; and a closed output pipe ending a command
//! quietly.

use std::path::Path;

use dexbridge::sim::{TaskKind, TaskSpec};
use dexbridge::train::demos::{record_expert_dataset, write_expert_dataset};

use crate::common::{bin, fails, ok};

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
    assert_success_schema(&a, 2);
    assert_eq!(a["success"]["episodes"], 2);
    assert!(a["success"]["ci_high"].as_f64().unwrap() > 0.0);
    assert!(a["failures"].is_object());
    assert_eq!(
        a["success_rate"], a["success"]["rate"],
        "deprecated object kept"
    );
    let b = eval("7");
    assert_eq!(a["episodes"], b["episodes"], "same seed, same episodes");
}

/// Asserts the success figures every `--json` report carries at its top
/// level: `successes` of `episodes` run, `success_rate` = their ratio, and
/// `success_ci95` = `[low, high]` around it.
fn assert_success_schema(v: &serde_json::Value, episodes: u64) {
    let successes = v["successes"].as_u64().expect("top-level successes");
    let rate = v["success_rate"].as_f64().expect("top-level success_rate");
    assert!(successes <= episodes, "{v}");
    assert!(
        (rate - successes as f64 / episodes as f64).abs() < 1e-12,
        "{v}"
    );
    let ci = v["success_ci95"]
        .as_array()
        .expect("top-level success_ci95");
    let (lo, hi) = (ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap());
    assert!(lo <= rate && rate <= hi && hi > 0.0, "{v}");
}

#[test]
fn expert_and_teleop_json_share_evals_success_schema() {
    // `eval --json` is checked by `train_bc_then_eval_end_to_end`.
    let e = crate::common::json(&["expert", "--task", "lift", "--episodes", "1", "--json"]);
    assert_success_schema(&e, 1);
    assert_eq!(e["ci95"], e["success_ci95"], "deprecated alias kept");
    let session = format!("test-schema-{}", std::process::id());
    let t = crate::common::json(&[
        "teleop",
        "--task",
        "lift",
        "--episodes",
        "1",
        "--fast",
        "--session",
        &session,
        "--json",
    ]);
    assert_success_schema(&t, 1);
}

#[test]
fn train_bc_takes_a_datasets_only_split_or_names_the_flags_to_pass() {
    // What `make demo` writes: no mask/train, one success_train/valid pair.
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("lift.h5");
    let mut spec = TaskSpec::new(TaskKind::Lift);
    spec.max_steps = 80;
    record_expert_dataset(&data, &spec, 3, 1).unwrap();
    let masks = |pairs: &[(&str, &[&str])]| {
        let owned: Vec<(String, Vec<String>)> = pairs
            .iter()
            .map(|(k, d)| (k.to_string(), d.iter().map(|s| s.to_string()).collect()))
            .collect();
        dexbridge_datasets::curation::write_masks(&data, &owned).unwrap();
    };
    masks(&[
        ("success", &["demo_0", "demo_1", "demo_2"]),
        ("success_train", &["demo_0", "demo_1"]),
        ("success_valid", &["demo_2"]),
    ]);
    let cfg = dir.path().join("small.toml");
    std::fs::write(&cfg, "hidden = [32, 32]\nepochs = 1\neval_every = 0\n").unwrap();
    let run = dir.path().join("run");
    let train = || {
        bin()
            .args(["train", "bc", "--task", "lift", "--dataset"])
            .arg(&data)
            .arg("--out")
            .arg(&run)
            .arg("--config")
            .arg(&cfg)
            .output()
            .unwrap()
    };
    let out = train();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("--train-key success_train --valid-key success_valid"),
        "says which split it took: {err}"
    );
    let side: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("checkpoints/last.json")).unwrap())
            .unwrap();
    assert_eq!(side["dataset"]["train_key"], "success_train");
    assert_eq!(side["dataset"]["valid_key"], "success_valid");

    // Two pairs: no guess, the flags for each.
    masks(&[("other_train", &["demo_0"]), ("other_valid", &["demo_1"])]);
    let out = train();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    for flags in [
        "--train-key other_train --valid-key other_valid",
        "--train-key success_train --valid-key success_valid",
    ] {
        assert!(err.contains(flags), "{flags}: {err}");
    }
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

    // `train bc` on the dataset with a config file: its stderr.
    let with_config = |cfg: &Path| {
        let out = bin()
            .args(["train", "bc", "--task", "lift", "--dataset"])
            .arg(&data)
            .arg("--out")
            .arg(dir.path().join("r"))
            .arg("--config")
            .arg(cfg)
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let bad_cfg = dir.path().join("bad.json");
    std::fs::write(&bad_cfg, "{\"epochz\": 3}").unwrap();
    assert!(with_config(&bad_cfg).contains("epochz"));

    // A missing file: its path and the OS's reason, once, on one line.
    let err = with_config(&dir.path().join("nowhere.json"));
    assert!(err.contains("nowhere.json"), "{err}");
    assert_eq!(err.matches("No such file").count(), 1, "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");

    let out = bin()
        .arg("eval")
        .arg(dir.path().join("missing.safetensors"))
        .args(["--task", "lift"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing"));
}

#[test]
fn bench_table_runs_every_method_and_keeps_earlier_results() {
    // The whole chain on a tiny budget: demos through the bridge, the
    // success filter and split, the five trainers, the scarce-demo rows,
    // the final evaluations.
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("tiny.toml");
    let small = "iterations = 1\neval_every = 1\neval_episodes = 2\nnum_envs = 2\n";
    // The fixes run at an absurd rate, unclipped, so it diverges in its
    // first update, after scoring its warm start: the table must carry on.
    let diverging = "lr = 1000.0\nmax_grad_norm = 0.0\n";
    std::fs::write(
        &cfg,
        format!(
            "demos = 3\neval_episodes = 2\n[bc]\nepochs = 1\neval_episodes = 2\nhidden = [32, 32]\n\
             [bc_ppo_thesis]\n{small}[bc_ppo_fixes]\n{small}{diverging}[ppo]\n{small}\
             [wd_gail.generator]\n{small}[[scarce]]\ntask = \"lift\"\ndemos = 1\n"
        ),
    )
    .unwrap();
    let table = dir.path().join("table");
    let (table_s, cfg_s) = (table.display().to_string(), cfg.display().to_string());
    let base = [
        "bench", "table", "--tasks", "lift", "--dir", &table_s, "--config", &cfg_s,
    ];
    ok(&[&base[..], &["--json"]].concat());
    let md = std::fs::read_to_string(table.join("table.md")).unwrap();
    for method in [
        "Pure BC",
        "BC-PPO (thesis)",
        "BC-PPO (fixes)",
        "Pure PPO (dense)",
        "Wd-GAIL",
    ] {
        assert!(
            md.contains(&format!("| lift | {method}")),
            "{method}:\n{md}"
        );
    }
    assert!(md.contains("| lift | BC-PPO (fixes) (diverged) |"), "{md}");
    assert!(md.contains("| lift | Pure BC (1 demos) |"), "{md}");
    assert!(
        md.contains("| lift | BC-PPO (fixes) (1 demos) (diverged) |"),
        "{md}"
    );
    assert!(md.contains("training diverged"), "{md}");
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(table.join("table.json")).unwrap()).unwrap();
    assert_eq!(rows["rows"].as_array().map(Vec::len), Some(7));
    assert_eq!(rows["rows"][5]["demos"], 1);
    assert_eq!(rows["rows"][0]["eval"]["success"]["episodes"], 2);
    // Episodes were recorded until exactly `demos` had succeeded.
    assert_eq!(rows["demos"][0]["successes"], 3, "{}", rows["demos"]);
    assert!(rows["demos"][0]["episodes"].as_u64().unwrap() >= 3);
    // The fixes started from BC's checkpoint, on BC's observation.
    let fixes: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(table.join("lift/bc-ppo-fixes.json")).unwrap(),
    )
    .unwrap();
    assert!(fixes["warm_start"]
        .as_str()
        .unwrap()
        .ends_with("bc/checkpoints/best.json"));
    // The scarce rows train on the first training demo, BC-PPO from their BC.
    let scarce: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(table.join("lift/bc-ppo-fixes-1.json")).unwrap(),
    )
    .unwrap();
    assert!(scarce["warm_start"]
        .as_str()
        .unwrap()
        .ends_with("bc-1/checkpoints/best.json"));
    assert_eq!(scarce["train_key"], "success_train_1");
    let ds = dexbridge_datasets::Dataset::open(table.join("lift.h5")).unwrap();
    assert_eq!(
        ds.mask("success_train_1").unwrap(),
        &ds.mask("success_train").unwrap()[..1]
    );
    drop(ds);
    // A second table in the same folder refuses rather than overwrite.
    let before = std::fs::metadata(table.join("lift.h5")).unwrap().len();
    let config = std::fs::read_to_string(table.join("table-config.json")).unwrap();
    assert!(fails(&base).contains("--reuse-demos"));
    assert!(
        fails(&[&base[..], &["--reuse-demos"]].concat()).contains("exists from an earlier table")
    );
    assert_eq!(
        std::fs::metadata(table.join("lift.h5")).unwrap().len(),
        before
    );
    assert_eq!(
        std::fs::read_to_string(table.join("table.md")).unwrap(),
        md,
        "the earlier table is untouched"
    );
    assert_eq!(
        std::fs::read_to_string(table.join("table-config.json")).unwrap(),
        config
    );
}

#[test]
fn demo_records_once_and_reuses_its_datasets() {
    // A second demo in the same folder must not append the same seeded
    // episodes again (BC would train on duplicates).
    let dir = tempfile::tempdir().unwrap();
    let dir_s = dir.path().display().to_string();
    let demo = || {
        ok(&[
            "demo",
            "--episodes",
            "3",
            "--bc-epochs",
            "0",
            "--dir",
            &dir_s,
        ])
    };
    let first = demo();
    assert!(first.contains("at noise 0.01"), "{first}");
    let episodes = |task: &str| {
        let ds = dexbridge_datasets::Dataset::open(dir.path().join(task)).unwrap();
        dexbridge_datasets::curation::info(&ds).unwrap().episodes
    };
    assert_eq!(episodes("lift.h5"), 3);
    let second = demo();
    assert!(second.contains("reused"), "{second}");
    assert_eq!(episodes("lift.h5"), 3);
    assert_eq!(episodes("pick-place.h5"), 3);
}

#[test]
fn a_reader_that_goes_away_ends_the_output_quietly() {
    use std::process::Stdio;
    // `dexbridge COMMAND | head -0`: the pipe is closed before anything is
    // printed (println! used to panic on the broken pipe). `expert` has no
    // peers (SIGPIPE ends it); `bench` has (it keeps ignoring SIGPIPE).
    let commands: [&[&str]; 2] = [
        &["expert", "--task", "lift", "--episodes", "1"],
        &[
            "bench",
            "train",
            "--steps",
            "1",
            "--warmup",
            "0",
            "--shards",
            "1",
            "--skip-pytorch",
            "--ppo-iterations",
            "0",
        ],
    ];
    for args in commands {
        let mut child = bin()
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        drop(child.stdout.take());
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert_ne!(out.status.code(), Some(101), "{args:?}: {err}");
        assert!(
            !out.status.success(),
            "{args:?}: the output never reached its reader"
        );
    }
}
