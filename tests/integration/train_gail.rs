//! `dexbridge train gail` end to end: a short seeded Wd-GAIL run on the
//! hand-pose task raises its success from the untrained policy's 0, logs
//! the discriminator per iteration and resumes; bad input (another task's
//! dataset, another action width, an unknown observation key) is a one-line
//! error.

use std::path::{Path, PathBuf};

use dexbridge::sim::{TaskKind, TaskSpec};
use dexbridge::train::demos::write_expert_dataset;
use dexbridge::train::log::read_csv;
use dexbridge_datasets::{ActionLayout, Dataset, Recorder};

use crate::common::{fails_one_line, json};

fn hand_pose_demos(dir: &Path, episodes: usize) -> PathBuf {
    let p = dir.join("hand-pose.h5");
    write_expert_dataset(&p, &TaskSpec::new(TaskKind::HandPose), episodes, 7, 0.2).unwrap();
    p
}

fn column(out: &Path, name: &str) -> Vec<(f64, f64)> {
    read_csv(&out.join("log.csv"))
        .unwrap()
        .into_iter()
        .find(|(n, _)| n == name)
        .map(|(_, pts)| pts)
        .unwrap_or_default()
}

#[test]
fn gail_raises_hand_pose_success_from_zero_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let data = hand_pose_demos(dir.path(), 20);
    let cfg = dir.path().join("short.toml");
    std::fs::write(
        &cfg,
        "[generator]\niterations = 30\neval_every = 10\neval_episodes = 5\nsave_every = 0\n",
    )
    .unwrap();
    let out = dir.path().join("run");
    let (data_s, cfg_s, out_s) = (
        data.display().to_string(),
        cfg.display().to_string(),
        out.display().to_string(),
    );
    let args = [
        "train",
        "gail",
        "--task",
        "hand-pose",
        "--dataset",
        &data_s,
        "--out",
        &out_s,
        "--config",
        &cfg_s,
        "--seed",
        "1",
        "--json",
    ];
    let summary = json(&args);
    assert_eq!(summary["variant"], "wasserstein", "{summary}");
    let success = column(&out, "eval_success");
    assert_eq!(success.first(), Some(&(0.0, 0.0)), "untrained: {success:?}");
    let best = summary["best_success"][0].as_f64().unwrap();
    assert!(best > 0.0, "{summary}");
    // The discriminator's figures, every iteration.
    for name in ["disc_loss", "disc_accuracy", "wasserstein", "grad_penalty"] {
        assert_eq!(column(&out, name).len(), 30, "{name}");
    }
    assert!(out.join("curves.png").is_file());
    // Its checkpoints are full 21-joint policies, which eval loads as any other.
    let ck = out.join("checkpoints/best.json").display().to_string();
    let eval = json(&[
        "eval",
        &ck,
        "--task",
        "hand-pose",
        "--episodes",
        "5",
        "--json",
    ]);
    assert_eq!(eval["episodes"].as_array().map(Vec::len), Some(5));
    // Resume: two more iterations, appended to the log.
    let more = [&args[..], &["--resume", "--iterations", "32"]].concat();
    let summary = json(&more);
    assert_eq!(summary["iterations"], 32, "{summary}");
    assert_eq!(column(&out, "disc_loss").len(), 32);
}

/// A copy of `src` whose action layout and actions keep only the hand's 15
/// joints: a dataset of another robot's action width.
fn hand_only_copy(src: &Path, dst: &Path) {
    let ds = Dataset::open(src).unwrap();
    let mut args = ds.env_args().clone();
    let l = &args.env_kwargs.action_layout;
    let keep = 6..l.len();
    args.env_kwargs.action_layout = ActionLayout {
        names: l.names[keep.clone()].to_vec(),
        lower: l.lower[keep.clone()].to_vec(),
        upper: l.upper[keep.clone()].to_vec(),
    };
    let mut rec = Recorder::create(dst, args).unwrap();
    for name in ds.mask("train").unwrap().to_vec() {
        let mut ep = ds.read_episode(&name).unwrap();
        let a = &ep.actions_raw;
        let rows: Vec<f32> = (0..a.rows())
            .flat_map(|i| a.row(i)[keep.clone()].to_vec())
            .collect();
        ep.actions_raw = dexbridge_datasets::Matrix::new(keep.len(), rows);
        rec.append(&ep).unwrap();
    }
    drop(rec);
    dexbridge_datasets::curation::split(dst, 0.2, 0, None).unwrap();
}

#[test]
fn gail_refuses_bad_input_in_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let data = hand_pose_demos(dir.path(), 5);
    let out = dir.path().join("run").display().to_string();
    let data_s = data.display().to_string();
    // Another task's demos.
    let e = fails_one_line(&[
        "train",
        "gail",
        "--task",
        "lift",
        "--dataset",
        &data_s,
        "--out",
        &out,
    ]);
    assert!(e.contains("hand-pose") && e.contains("not lift"), "{e}");
    // Another action width.
    let narrow = dir.path().join("narrow.h5");
    hand_only_copy(&data, &narrow);
    let e = fails_one_line(&[
        "train",
        "gail",
        "--task",
        "hand-pose",
        "--dataset",
        &narrow.display().to_string(),
        "--out",
        &out,
    ]);
    assert!(e.contains("15 joints, the task 21"), "{e}");
    // An observation key the dataset does not have.
    let cfg = dir.path().join("keys.toml");
    std::fs::write(&cfg, "[generator]\nobs_keys = [\"fingertip_forces\"]\n").unwrap();
    let e = fails_one_line(&[
        "train",
        "gail",
        "--task",
        "hand-pose",
        "--dataset",
        &data_s,
        "--out",
        &out,
        "--config",
        &cfg.display().to_string(),
    ]);
    assert!(e.contains("fingertip_forces"), "{e}");
    // A missing filter key names the flag.
    let e = fails_one_line(&[
        "train",
        "gail",
        "--task",
        "hand-pose",
        "--dataset",
        &data_s,
        "--out",
        &out,
        "--train-key",
        "experts",
    ]);
    assert!(e.contains("experts"), "{e}");
}

#[test]
fn teleop_refuses_the_hand_pose_task() {
    let e = fails_one_line(&[
        "teleop",
        "--task",
        "hand-pose",
        "--source",
        "synthetic",
        "--fast",
        "--episodes",
        "1",
    ]);
    assert!(e.contains("dexbridge expert --task hand-pose"), "{e}");
}
