//! Teleop on the Franka Panda + Adapt Hand (franka-reach-pose): a JSONL
//! stream of a closing, moving hand drives the Panda's flange through its
//! differential IK and the hand through the same map as on the UR5, into a
//! dataset of 22-wide actions and the task's 80 observation values; the
//! virtual operator brings the flange to the episode's target and pinches;
//! what only the
//! UR5 has (the live view, the MCAP log, the hardware output, the fingertip
//! method, DART noise) and franka-lift's gripper are refused in one line.

use std::path::PathBuf;

use crate::common::{fails_one_line, json};
use crate::teleop::{closing_hand_lines, write_jsonl, D};
use dexbridge_datasets::Dataset;
use dexbridge_robot::joints::{FRANKA_ADAPT_HAND, PANDA_LIMITS};
use nalgebra::{UnitQuaternion, Vector3};

/// A session name no other test (or run) uses.
fn session(name: &str) -> String {
    format!("test-franka-{name}-{}", std::process::id())
}

fn tmp(name: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join(name);
    (dir, p)
}

fn read(ds: &Dataset, demo: &str, key: &str) -> (usize, Vec<f32>) {
    let m = ds.read_key(demo, key).expect(key);
    (m.cols, m.data)
}

/// Row `i` of a matrix of `cols` columns.
fn row(data: &[f32], cols: usize, i: usize) -> &[f32] {
    &data[i * cols..(i + 1) * cols]
}

#[test]
fn a_jsonl_hand_drives_the_panda_flange_and_the_adapt_hand_into_a_22_wide_dataset() {
    let (dir, out) = tmp("franka.h5");
    let jsonl = dir.path().join("close.jsonl");
    let lines: Vec<String> = closing_hand_lines().iter().map(|v| v.to_string()).collect();
    write_jsonl(&jsonl, &lines);
    let r = json(&[
        "teleop",
        "--task",
        "franka-reach-pose",
        "--source",
        &format!("jsonl:{}", jsonl.display()),
        "--fast",
        "--no-view",
        "--session",
        &session("jsonl"),
        "--json",
        "--out",
        out.to_str().expect("path"),
    ]);
    assert_eq!(r["frames_accepted"], 270, "{r}");
    assert_eq!(r["ended_early"], "the source ended");
    assert_eq!(r["ik_failures"], 0, "{r}");
    let ds = Dataset::open(&out).expect("dataset");
    assert_eq!(ds.env_args().env_kwargs.robot, "franka_adapt_hand");
    let dims: usize = ds.obs_keys().expect("keys").iter().map(|k| k.dim).sum();
    assert_eq!(dims, 80);
    let demo = &ds.demos()[0].name;
    let (cols, actions) = read(&ds, demo, "actions_raw");
    assert_eq!(cols, 22);
    let n = actions.len() / cols;
    assert!(n > 200, "{n} steps");
    // The arm stays inside the Panda's limits and moves.
    for i in 0..n {
        for (j, (lo, hi)) in PANDA_LIMITS.iter().enumerate() {
            let q = f64::from(row(&actions, cols, i)[j]);
            assert!(q >= lo - 1e-6 && q <= hi + 1e-6, "step {i} joint {j}: {q}");
        }
    }
    let moved = (0..7)
        .map(|j| (row(&actions, cols, n - 1)[j] - row(&actions, cols, 0)[j]).abs())
        .fold(0.0f32, f32::max);
    assert!(moved > 0.02, "the arm moved at most {moved} rad");
    // The hand closes as on the UR5, one column later.
    let (pc, applied) = read(&ds, demo, "next_obs/prev_action");
    assert_eq!(pc, 22);
    for name in [
        "thumb_mcp_joint",
        "index_mcp_joint",
        "index_pip_joint",
        "ring_mcp_joint",
    ] {
        let j = FRANKA_ADAPT_HAND.action_index(name).expect("joint");
        let (first, last) = (row(&applied, pc, 0)[j], row(&applied, pc, n - 1)[j]);
        assert!(last - first > 0.3, "{name} rose only {first} -> {last}");
    }
    // The wrist moved D; the flange (simulated, at the end) moved D too,
    // and kept its orientation as the wrist did.
    let (c, eef) = read(&ds, demo, "obs/eef_pose");
    let (start, end) = (row(&eef, c, 0), row(&eef, c, n - 1));
    let p = |v: &[f32]| Vector3::new(v[0], v[1], v[2]);
    let err = (p(end) - p(start) - Vector3::from(D)).norm();
    assert!(
        err < 0.01,
        "flange moved {:?}, the wrist {D:?}: off by {err} m",
        p(end) - p(start)
    );
    let q = |v: &[f32]| {
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(v[3], v[4], v[5], v[6]))
    };
    let turned = q(start).angle_to(&q(end));
    assert!(turned < 0.05, "the flange turned {turned} rad");
}

#[test]
fn the_virtual_operator_reaches_the_target_pose_and_pinches() {
    let (_d, out) = tmp("vo.h5");
    let r = json(&[
        "teleop",
        "--task",
        "franka-reach-pose",
        "--episodes",
        "4",
        "--seed",
        "3",
        "--fast",
        "--no-view",
        "--session",
        &session("vo"),
        "--json",
        "--out",
        out.to_str().expect("path"),
    ]);
    assert_eq!(r["episodes"], 4, "{r}");
    assert!(r["successes"].as_u64() >= Some(3), "{r}");
    assert_eq!(r["ik_failures"], 0, "{r}");
    let ds = Dataset::open(&out).expect("dataset");
    assert_eq!(ds.demos().len(), 4);
    for d in ds.demos() {
        let (c, eef) = read(&ds, &d.name, "next_obs/eef_pose");
        let (gc, goal) = read(&ds, &d.name, "obs/goal_pose");
        let n = eef.len() / c;
        let (e, g) = (row(&eef, c, n - 1), row(&goal, gc, n - 1));
        let dp = (Vector3::new(e[0] - g[0], e[1] - g[1], e[2] - g[2])).norm();
        let s = row(&eef, c, 0);
        let start = (Vector3::new(s[0] - g[0], s[1] - g[1], s[2] - g[2])).norm();
        assert!(
            dp < 0.01,
            "{}: the flange ends {dp} m from its target (started {start} m away)",
            d.name
        );
    }
}

#[test]
fn what_only_the_ur5_has_is_refused_in_one_line_on_the_franka() {
    let reach = ["teleop", "--task", "franka-reach-pose", "--fast"];
    let cases: [(&[&str], &str); 6] = [
        (
            &["teleop", "--task", "franka-lift", "--fast", "--no-view"],
            "no dexterous hand",
        ),
        (&["--fingers", "optim", "--no-view"], "--fingers optim"),
        (&["--action-noise", "0.05", "--no-view"], "DART noise"),
        (&["--mcap", "/tmp/never.mcap", "--no-view"], "MCAP log"),
        (&["--view", "9999"], "live view draws the UR5"),
        (&["--hardware", "ros2", "--no-view"], "--hardware"),
    ];
    for (extra, says) in cases {
        let args: Vec<&str> = match extra[0] {
            "teleop" => extra.to_vec(),
            // --hardware refuses --fast first: without it, the robot.
            "--hardware" => reach[..3].iter().chain(extra).copied().collect(),
            _ => reach.iter().chain(extra).copied().collect(),
        };
        let e = fails_one_line(&args);
        assert!(e.contains(says), "{args:?}: {e}");
    }
}
