//! `teleop --hardware ros2:NAMESPACE`: the joint targets the simulator
//! applied go out as ROS 2 `sensor_msgs/msg/JointState` (CDR) over zenoh,
//! with a heartbeat, as zenoh-bridge-ros2dds expects them. A Python zenoh
//! peer (bridge/tests/python/ros2_listener.py) decodes them with `rosbags`
//! and the test checks names, count, rate, the values against the recorded
//! actions and the hand's hardware speed limit.

use std::io::{BufRead, BufReader, Read};
use std::path::Path;
use std::process::{Command, Stdio};

use dexbridge_datasets::Dataset;
use dexbridge_robot::joints::{ARM_DOF, ARM_JOINTS, HAND_JOINTS};

use crate::common::{json, python_with};

#[test]
fn the_applied_targets_go_to_the_hardware_as_ros2_joint_states_with_a_heartbeat() {
    let Some(py) = python_with("zenoh, rosbags") else {
        return;
    };
    let port = crate::common::free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("bridge/tests/python/ros2_listener.py");
    let mut listener = Command::new(&py)
        .arg(&script)
        .args([endpoint.as_str(), "lab/robot1", "8"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start ros2_listener.py");
    let mut stdout = BufReader::new(listener.stdout.take().expect("stdout"));
    let mut first = String::new();
    stdout
        .read_line(&mut first)
        .expect("the listener's first line");
    assert!(first.contains("listening"), "{first}");

    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("hw.h5");
    let r = json(&[
        "teleop",
        "--task",
        "lift",
        "--episodes",
        "1",
        "--no-view",
        "--session",
        &format!("test-hw-{}", std::process::id()),
        "--json",
        "--out",
        out.to_str().expect("path"),
        "--hardware",
        "ros2:lab/robot1",
        "--hardware-connect",
        &endpoint,
    ]);
    let mut rest = String::new();
    stdout
        .read_to_string(&mut rest)
        .expect("the listener's summary");
    listener.wait().expect("the listener ends");
    let seen: serde_json::Value = serde_json::from_str(rest.trim()).expect("summary JSON");
    let arm = &seen["lab/robot1/ur5/joint_commands"];
    let hand = &seen["lab/robot1/adapt_hand/joint_commands"];
    let beat = &seen["lab/robot1/dexbridge/heartbeat"];
    assert_eq!(arm["names"], serde_json::json!(ARM_JOINTS), "{arm}");
    assert_eq!(hand["names"], serde_json::json!(HAND_JOINTS), "{hand}");
    let steps = r["steps"].as_u64().expect("steps");
    assert_eq!(r["hardware_steps"], steps, "{r}");
    // Every step, give or take the first ones before the link was up.
    let n = arm["count"].as_u64().expect("count");
    assert!(
        n + 5 >= steps && n <= steps,
        "{n} messages for {steps} steps"
    );
    let rate = arm["rate_hz"].as_f64().expect("rate");
    assert!((80.0..=120.0).contains(&rate), "{rate} Hz");
    assert!(beat["count"].as_u64() >= Some(steps / 10 - 3), "{beat}");
    assert_eq!(beat["frame_id"], "dexbridge");

    // The arm's targets are what the simulator applied (the recorded
    // actions); the hand's move at most the hardware speed.
    let ds = Dataset::open(&out).expect("dataset");
    let m = ds
        .read_key(&ds.demos()[0].name, "next_obs/prev_action")
        .expect("actions");
    let rows = m.data.len() / m.cols;
    let sent = arm["positions"].as_array().expect("positions");
    for k in 1..=50 {
        let p = sent[sent.len() - k].as_array().expect("row");
        for (j, v) in p.iter().enumerate().take(ARM_DOF) {
            let applied = f64::from(m.data[(rows - k) * m.cols + j]);
            assert!(
                (v.as_f64().unwrap_or(f64::NAN) - applied).abs() < 1e-6,
                "step -{k} joint {j}"
            );
        }
    }
    let hand_rows = hand["positions"].as_array().expect("positions");
    for w in hand_rows.windows(2) {
        let (a, b) = (w[0].as_array().unwrap(), w[1].as_array().unwrap());
        for (x, y) in a.iter().zip(b) {
            let d = (x.as_f64().unwrap() - y.as_f64().unwrap()).abs();
            // 2 rad/s, steps 10 ms apart (some scheduling slack).
            assert!(d <= 2.0 * 0.03, "a hand target jumped {d} rad");
        }
    }
}

#[test]
fn hardware_output_refuses_fast_sessions_and_unknown_outputs() {
    let e = crate::common::fails_one_line(&[
        "teleop",
        "--task",
        "lift",
        "--fast",
        "--hardware",
        "ros2",
    ]);
    assert!(e.contains("not with --fast"), "{e}");
    let e = crate::common::fails_one_line(&["teleop", "--task", "lift", "--hardware", "can0"]);
    assert!(e.contains("ros2[:NAMESPACE]"), "{e}");
    let e =
        crate::common::fails_one_line(&["node", "source", "--task", "lift", "--hardware", "ros2"]);
    assert!(e.contains("--hardware belongs to the sim stage"), "{e}");
}
