//! `teleop --source avp:HOST:PORT`: a session fed by the Vision Pro app's
//! gRPC stream (the stand-in server bridge/tests/python/avp_server.py,
//! grpcio, which streams a closing hand at 139 messages a second with 90 Hz
//! of new data) closes the robot's fingers, counts the app's repeats as
//! duplicates and never as a frozen hand.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, ChildStdout, Command, Stdio};

use dexbridge_bridge::retarget::HandSkeleton;
use dexbridge_bridge::tracking::json::write_frame;
use dexbridge_bridge::tracking::{Hand, Side, TrackingFrame};
use dexbridge_datasets::Dataset;
use nalgebra::{Matrix4, Vector3};

use crate::common::{closing_hand_angles, json, python_with};

/// Frames of the recording: a second of closing at 90 Hz.
const FRAMES: usize = 90;

/// The server, killed when dropped.
struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        self.0.kill().ok();
        self.0.wait().ok();
    }
}

/// A TCP port that was free a moment ago.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port()
}

/// Writes the closing hand's FRAMES frames (a second at 90 Hz) as JSONL.
fn write_closing(path: &Path) {
    let mut f = std::fs::File::create(path).expect("jsonl");
    for k in 0..FRAMES {
        let c = k as f32 / (FRAMES - 1) as f32;
        let fingers = HandSkeleton::default().joints(&closing_hand_angles(c), Side::Right);
        let wrist = Matrix4::new_translation(&Vector3::new(0.2, 1.0, -0.4));
        let mut frame = TrackingFrame::empty(k as u64 + 1, k as f64 / 90.0);
        frame.head = Matrix4::new_translation(&Vector3::new(0.0, 1.6, 0.0));
        frame.right = Some(Hand::new(wrist, fingers));
        writeln!(f, "{}", write_frame(&frame)).expect("write");
    }
}

/// Starts the stand-in server on `port` (an open hand held 2 s, then the
/// recording); its stdout once it listens.
fn server(py: &Path, jsonl: &Path, port: u16) -> (Server, BufReader<ChildStdout>) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("bridge/tests/python/avp_server.py");
    let mut child = Command::new(py)
        .arg(&script)
        .arg(jsonl)
        .arg(port.to_string())
        // An open hand held for the session's start-up and calibration.
        .args(["--lead", "2"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start avp_server.py");
    let mut stdout = BufReader::new(child.stdout.take().expect("stdout"));
    let mut first = String::new();
    stdout
        .read_line(&mut first)
        .expect("the server's first line");
    assert!(first.contains("listening"), "{first}");
    (Server(child), stdout)
}

#[test]
fn a_session_from_the_vision_pro_app_closes_the_fingers_and_drops_repeats_as_duplicates() {
    let Some(py) = python_with("grpc, grpc_tools") else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let jsonl = dir.path().join("closing.jsonl");
    write_closing(&jsonl);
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
        r["frames_accepted"].as_u64() >= Some(FRAMES as u64 / 2),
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
