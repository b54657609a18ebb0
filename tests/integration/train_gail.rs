//! Wd-GAIL: a short seeded run raises hand-pose success from the untrained
//! policy's 0; `dexbridge train gail` end to end logs the discriminator per
//! iteration, writes checkpoints `eval` runs, and resumes; bad input
//! (another task's dataset, another action width, an unknown observation
//! key, a missing filter key) is a one-line error.

use std::path::{Path, PathBuf};

use candle_core::Device;
use dexbridge::sim::{TaskKind, TaskSpec};
use dexbridge::train::demos::{from_expert, write_expert_dataset, DemoSource};
use dexbridge::train::env::SimVecEnv;
use dexbridge::train::gail::{train_gail, ActionColumns, GailConfig, GailRun};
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

/// The hand-pose task at a looser tolerance, 0.25 rad instead of 0.1, so
/// that 40 iterations (half a minute in the test profile) can show the
/// learning: the untrained policy ends about 0.3 rad from the target on its
/// worst joint, these iterations bring it to about 0.2 (the full task takes
/// some 100 to 250, see BENCHMARKS.md, Wd-GAIL).
#[test]
fn a_short_wd_gail_run_raises_hand_pose_success_from_zero() {
    let dir = tempfile::tempdir().unwrap();
    let mut spec = TaskSpec::new(TaskKind::HandPose);
    spec.pose_tolerance = 0.25;
    let cfg = GailConfig::for_task(&spec);
    let keys = cfg.generator.obs_keys.clone();
    let demos = from_expert(&spec, &keys, 80, 0).unwrap();
    let mut cfg = cfg;
    let g = &mut cfg.generator;
    (g.iterations, g.eval_every, g.eval_episodes, g.save_every) = (ITERATIONS, 10, 2, 0);
    let env = SimVecEnv::new(&spec, g.num_envs, &keys, 1, 0).unwrap();
    let columns = ActionColumns::for_task(&spec, env.limits());
    let out = dir.path().join("run");
    let spec2 = spec.clone();
    let summary = train_gail(
        GailRun {
            cfg,
            action: env.action_spec(),
            env,
            spec: Some(spec),
            columns,
            demos: (demos, DemoSource::default()),
            out: out.clone(),
            seed: 1,
            resume: false,
            device: Device::Cpu,
            stop: None,
        },
        &mut |_, _| {},
    )
    .unwrap();
    let success = column(&out, "eval_success");
    assert_eq!(success.first(), Some(&(0.0, 0.0)), "untrained: {success:?}");
    let best = summary.best_success.unwrap();
    let err = final_pose_error(&out.join("checkpoints/best.json"), &spec2);
    assert!(best.0 > 0.0, "{success:?}, best's error {err} rad");
    assert!(err < spec2.pose_tolerance, "{err}");
}

/// The largest hand joint error from the target at the end of one
/// episode of the checkpoint's deterministic policy.
fn final_pose_error(ckpt: &Path, spec: &TaskSpec) -> f32 {
    let policy = dexbridge::train::policy::Policy::load(ckpt).unwrap();
    let keys = policy.meta.obs_keys.clone();
    let mut env = dexbridge::sim::Env::new(spec.clone()).unwrap();
    let limits = env.action_limits().to_vec();
    let mut obs = env.reset(5).unwrap();
    loop {
        let a = policy.mean_actions(obs.flat(&keys).unwrap()).unwrap();
        let raw = dexbridge::train::demos::denormalise_action(&a, &limits);
        let step = env.step(&raw).unwrap();
        obs = step.obs;
        if step.done {
            return spec.pose_error(&obs.hand_joint_pos);
        }
    }
}

/// Iterations of the short run.
const ITERATIONS: usize = 40;

#[test]
fn train_gail_logs_the_discriminator_writes_checkpoints_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let data = hand_pose_demos(dir.path(), 5);
    let cfg = dir.path().join("short.toml");
    std::fs::write(
        &cfg,
        "[generator]\niterations = 3\neval_every = 3\neval_episodes = 2\nsave_every = 0\nnum_envs = 4\n",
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
    // The untrained policy's evaluation, then the last iteration's.
    let success: Vec<f64> = column(&out, "eval_success").iter().map(|p| p.0).collect();
    assert_eq!(success, [0.0, 3.0]);
    // The discriminator's figures, every iteration.
    for name in ["disc_loss", "disc_accuracy", "wasserstein", "grad_penalty"] {
        assert_eq!(column(&out, name).len(), 3, "{name}");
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
    let more = [&args[..], &["--resume", "--iterations", "5"]].concat();
    let summary = json(&more);
    assert_eq!(summary["iterations"], 5, "{summary}");
    assert_eq!(column(&out, "disc_loss").len(), 5);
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
