//! `teleop --source avp:HOST:PORT`: a session fed by the Vision Pro app's
//! gRPC stream (the stand-in server bridge/tests/python/avp_server.py,
//! grpcio, which streams a closing hand at 139 messages a second with 90 Hz
//! of new data) closes the robot's fingers, counts the app's repeats as
//! duplicates and never as a frozen hand.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{ChildStdout, Stdio};

use avp_server::AvpServer;
use dexbridge_datasets::Dataset;

use crate::common::{free_port, json, python_with};
use crate::teleop::write_closing;

#[path = "../../bridge/tests/integration/support/avp_server.rs"]
mod avp_server;

/// Starts the stand-in server on `port` (an open hand held 2 s for the
/// session's start-up and calibration, then the recording); its stdout
/// once it listens.
fn server(py: &Path, jsonl: &Path, port: u16) -> (AvpServer, BufReader<ChildStdout>) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("bridge/tests/python/avp_server.py");
    avp_server::start(py, &script, jsonl, port, &["--lead", "2"])
}

#[test]
fn a_session_from_the_vision_pro_app_closes_the_fingers_and_drops_repeats_as_duplicates() {
    let Some(py) = python_with("grpc, grpc_tools") else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let jsonl = dir.path().join("closing.jsonl");
    let frames = write_closing(&jsonl);
    let port = free_port();
    let (_server, mut stdout) = server(&py, &jsonl, port);
    let out = dir.path().join("avp.h5");
    let source = format!("avp:127.0.0.1:{port}");
    let r = json(&[
        "teleop",
        "--task",
        "lift",
        "--source",
        &source,
        "--episodes",
        "1",
        "--no-view",
        "--session",
        &format!("test-avp-{}", std::process::id()),
        "--json",
        "--out",
        out.to_str().expect("path"),
    ]);
    let mut handshake = String::new();
    stdout
        .read_line(&mut handshake)
        .expect("the handshake line");
    assert!(handshake.contains("\"code\": 888.0"), "{handshake}");
    assert_eq!(r["source"], source.as_str(), "{r}");
    assert!(
        r["frames_accepted"].as_u64() >= Some(frames as u64 / 2),
        "{r}"
    );
    assert!(r["frames_dropped"]["duplicate"].as_u64() > Some(20), "{r}");
    assert_eq!(r["frames_stale"], 0, "{r}");
    assert_eq!(r["source_reconnects"], 0, "{r}");
    let ds = Dataset::open(&out).expect("dataset");
    let demo = &ds.demos()[0].name;
    let m = ds.read_key(demo, "next_obs/prev_action").expect("actions");
    crate::common::assert_joints_close(
        &m.data,
        m.cols,
        &["index_mcp_joint", "middle_mcp_joint", "ring_pip_joint"],
    );
}

#[test]
fn a_session_outlives_the_headset_going_away_and_coming_back() {
    let Some(py) = python_with("grpc, grpc_tools") else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let jsonl = dir.path().join("closing.jsonl");
    write_closing(&jsonl);
    let port = free_port();
    let (first, _out) = server(&py, &jsonl, port);
    let teleop = crate::common::bin()
        // Pick-and-place: a 7 s episode, long enough to see the headset return.
        .args(["-v", "teleop", "--task", "pick-place", "--episodes", "1"])
        .args(["--no-view", "--json"])
        .args(["--source", &format!("avp:127.0.0.1:{port}")])
        .args([
            "--session",
            &format!("test-avp-lost-{}", std::process::id()),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start teleop");
    // The headset leaves mid-episode and comes back half a second later.
    std::thread::sleep(std::time::Duration::from_millis(1500));
    drop(first);
    std::thread::sleep(std::time::Duration::from_millis(500));
    let (_second, _out2) = server(&py, &jsonl, port);
    let out = teleop.wait_with_output().expect("teleop ends");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("lost"), "{stderr}");
    assert_eq!(stderr.matches("avp: connected to").count(), 2, "{stderr}");
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).expect("report");
    assert_eq!(r["source_reconnects"], 1, "{r}");
    assert_eq!(r["episodes"], 1, "{r}");
    // The robot held while no frames came.
    assert!(r["hold_steps"].as_u64() > Some(20), "{r}");
    assert_eq!(r["frames_stale"], 0, "{r}");
}
