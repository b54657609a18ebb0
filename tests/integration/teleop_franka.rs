//! Teleop on the Franka Panda + Adapt Hand (franka-reach-pose): a JSONL
//! stream of a closing, moving hand drives the Panda's flange through its
//! differential IK and the hand through the same map as on the UR5, into a
//! dataset of 22-wide actions and the task's 80 observation values; the
//! virtual operator brings the flange to the episode's target and pinches;
//! the MCAP log draws the Panda (its links in `/tf`, 22 joints) and replays;
//! what only the UR5 has (the hardware output, the fingertip method, DART
//! noise) and franka-lift's gripper are refused in one line.

use std::collections::BTreeMap;

use crate::common::{fails_one_line, json};
use crate::teleop::{read, tmp, write_closing, D};
use dexbridge_bridge::channels::{COMMANDS_TOPIC, FRAMES_TOPIC, JOINTS_TOPIC, TF_TOPIC};
use dexbridge_datasets::Dataset;
use dexbridge_robot::joints::{FRANKA_ADAPT_HAND, PANDA_LIMITS};
use dexbridge_robot::kinematics::RobotModel;
use foxglove::messages::FrameTransforms;
use foxglove::Decode;
use nalgebra::{UnitQuaternion, Vector3};

/// A session name no other test (or run) uses.
fn session(name: &str) -> String {
    format!("test-franka-{name}-{}", std::process::id())
}

/// Row `i` of a matrix of `cols` columns.
fn row(data: &[f32], cols: usize, i: usize) -> &[f32] {
    &data[i * cols..(i + 1) * cols]
}

#[test]
fn a_jsonl_hand_drives_the_panda_flange_and_the_adapt_hand_into_a_22_wide_dataset() {
    let (dir, out) = tmp("franka.h5");
    let jsonl = dir.path().join("close.jsonl");
    write_closing(&jsonl);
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

/// How many doubles each field of a protobuf message of repeated doubles
/// (`dexbridge.Joints`) holds, by field number (one 64-bit record per
/// element, as the SDK writes them, or packed).
fn doubles_per_field(mut b: &[u8]) -> BTreeMap<u64, usize> {
    fn varint(b: &mut &[u8]) -> u64 {
        let mut v = 0;
        for shift in (0..64).step_by(7) {
            let (byte, rest) = b.split_first().expect("a varint");
            *b = rest;
            v |= u64::from(byte & 0x7f) << shift;
            if byte & 0x80 == 0 {
                break;
            }
        }
        v
    }
    let mut out = BTreeMap::new();
    while !b.is_empty() {
        let key = varint(&mut b);
        let len = match key & 7 {
            1 => 8,
            2 => varint(&mut b) as usize,
            w => panic!("field {}: wire type {w} is not a double", key >> 3),
        };
        b = &b[len..];
        *out.entry(key >> 3).or_default() += len / 8;
    }
    out
}

#[test]
fn the_mcap_log_of_a_franka_session_draws_the_panda_and_replays() {
    let (dir, log) = tmp("franka.mcap");
    let jsonl = dir.path().join("close.jsonl");
    write_closing(&jsonl);
    let args = |source: String, name: &str| {
        let mut a: Vec<String> = [
            "teleop",
            "--task",
            "franka-reach-pose",
            "--fast",
            "--no-view",
            "--json",
            "--source",
        ]
        .map(String::from)
        .to_vec();
        a.extend([source, "--session".into(), session(name)]);
        a
    };
    let mut first = args(format!("jsonl:{}", jsonl.display()), "mcap-a");
    first.extend(["--mcap".into(), log.display().to_string()]);
    let first: Vec<&str> = first.iter().map(String::as_str).collect();
    let r = json(&first);
    assert_eq!(r["frames_accepted"], 270, "{r}");
    assert!(r["mcap_error"].is_null(), "{r}");

    let bytes = std::fs::read(&log).expect("the log");
    let mut by_topic: BTreeMap<String, Vec<mcap::Message>> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).expect("an MCAP file") {
        let m = m.expect("a message");
        by_topic.entry(m.channel.topic.clone()).or_default().push(m);
    }
    assert_eq!(by_topic[FRAMES_TOPIC].len(), 270);
    let model = RobotModel::embedded_robot(&FRANKA_ADAPT_HAND).expect("the model");
    let tf = FrameTransforms::decode(&by_topic[TF_TOPIC][0].data[..]).expect("/tf");
    let children: Vec<&str> = tf
        .transforms
        .iter()
        .map(|t| t.child_frame_id.as_str())
        .collect();
    let links: Vec<&str> = model.links().iter().map(|l| l.name.as_str()).collect();
    assert_eq!(children[..links.len()], links[..]);
    assert_eq!(children.last(), Some(&"cube"));
    for link in ["panda_link0", "panda_link8", "palm", "index_tip"] {
        assert!(children.contains(&link), "{link} not in /tf");
    }
    assert!(!children.contains(&"tool0"));
    assert_eq!(tf.transforms[0].parent_frame_id, "world");
    // commanded, applied and measured: 22 joints each.
    let joints = doubles_per_field(&by_topic[JOINTS_TOPIC].last().expect("/joints").data);
    assert_eq!(joints, BTreeMap::from([(1, 22), (2, 22), (3, 22)]));
    let c: serde_json::Value =
        serde_json::from_slice(&by_topic[COMMANDS_TOPIC][0].data).expect("JSON");
    assert_eq!(c["targets"].as_array().map(Vec::len), Some(22));

    // The log replays its frames.
    let mut again = args(format!("mcap:{}", log.display()), "mcap-b");
    let out = dir.path().join("again.h5");
    again.extend(["--out".into(), out.display().to_string()]);
    let again: Vec<&str> = again.iter().map(String::as_str).collect();
    let r = json(&again);
    assert_eq!(r["frames_accepted"], 270, "{r}");
    assert_eq!(r["ik_failures"], 0, "{r}");
}

#[test]
fn what_only_the_ur5_has_is_refused_in_one_line_on_the_franka() {
    let reach = ["teleop", "--task", "franka-reach-pose", "--fast"];
    let cases: [(&[&str], &str); 4] = [
        (
            &["teleop", "--task", "franka-lift", "--fast", "--no-view"],
            "no dexterous hand",
        ),
        (&["--fingers", "optim", "--no-view"], "--fingers optim"),
        (&["--action-noise", "0.05", "--no-view"], "DART noise"),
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
