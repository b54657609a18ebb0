//! The live 3D view: a Foxglove WebSocket client in Python
//! (`tests/python/foxglove_client.py`, Foxglove's ws-protocol) connects to a
//! running `teleop`, subscribes to the view's topics, decodes their protobuf
//! messages with the advertised schemas, and fetches the robot's URDF
//! through the asset handler; on the UR5 and on the Franka Panda.

use std::path::Path;
use std::process::{Child, Stdio};
use std::time::Duration;

use crate::common::{bin, free_port, python_with};
use serde_json::Value;

fn teleop(session: &str, port: u16, extra: &[&str]) -> Child {
    teleop_task("lift", session, port, extra)
}

fn teleop_task(task: &str, session: &str, port: u16, extra: &[&str]) -> Child {
    bin()
        .args(["teleop", "--task", task, "--seed", "1", "--json"])
        .args([
            "--session",
            &format!("test-view-{session}-{}", std::process::id()),
        ])
        .args(["--view", &port.to_string()])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn teleop")
}

/// Runs the client against `port` for `seconds`, fetching the UR5's URDF;
/// its JSON summary.
fn client(py: &Path, port: u16, seconds: f64) -> Value {
    client_asset(py, port, seconds, "package://dexbridge/ur5_adapt_hand.urdf")
}

/// Runs the client against `port` for `seconds`, fetching `asset`; its
/// JSON summary.
fn client_asset(py: &Path, port: u16, seconds: f64, asset: &str) -> Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/foxglove_client.py");
    // The server is up once the session has started; retry until then.
    for _ in 0..100 {
        let o = std::process::Command::new(py)
            .arg(&script)
            .arg(format!("ws://127.0.0.1:{port}"))
            .arg(seconds.to_string())
            .args(["/tf", "/scene", "/status", "/joints"])
            .args(["--asset", asset])
            .output()
            .expect("run the client");
        if o.status.success() {
            return serde_json::from_slice(&o.stdout).expect("client JSON");
        }
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("Connect") || err.contains("refused"), "{err}");
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("the view never accepted a connection on port {port}");
}

#[test]
fn a_foxglove_client_sees_the_robot_the_scene_and_the_operators_hand_live() {
    let Some(py) = python_with("websockets, google.protobuf") else {
        return;
    };
    let port = free_port();
    let child = teleop("live", port, &["--episodes", "3"]);
    let v = client(&py, port, 3.0);
    let out = child.wait_with_output().expect("teleop ends");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let topics = &v["topics"];
    for t in ["/tf", "/scene", "/status", "/joints"] {
        assert!(topics[t]["count"].as_u64() > Some(20), "{t}: {v}");
    }
    // Real time: 100 Hz steps, sent at up to 50 Hz.
    let rate = topics["/tf"]["rate_hz"].as_f64().expect("rate");
    assert!(rate > 15.0 && rate <= 55.0, "{rate} Hz");
    let tf = &topics["/tf"]["last"];
    // 36 links and the cube.
    assert_eq!(tf["transforms"], 37, "{tf}");
    assert_eq!(tf["parents"]["base_link"], "world", "{tf}");
    assert_eq!(tf["parents"]["palm"], "wrist_pitch_link", "{tf}");
    assert_eq!(tf["parents"]["cube"], "world", "{tf}");
    let scene = &topics["/scene"]["entities"];
    assert_eq!(scene["cube"]["cubes"], 1, "{scene}");
    assert_eq!(scene["box0"]["cubes"], 1, "{scene}");
    assert_eq!(scene["operator_hand"]["spheres"], 25, "{scene}");
    let status = &topics["/status"]["last"];
    assert!(status["calibrated"].as_bool().unwrap_or(false), "{status}");
    assert!(
        ["following", "holding", "recovering"].contains(&status["safety"].as_str().unwrap_or("")),
        "{status}"
    );
    assert_eq!(
        topics["/joints"]["last"]["commanded"]
            .as_array()
            .map(Vec::len),
        Some(21)
    );
    let asset = &v["asset"];
    assert_eq!(asset["status"], 0, "{asset}");
    assert_eq!(asset["robot"], "ur5_adapt_hand", "{asset}");
    assert_eq!(asset["links"], 36, "{asset}");
    let report: Value = serde_json::from_slice(&out.stdout).expect("report");
    assert_eq!(report["view"]["port"], port, "{report}");
    assert!(report["view"]["updates"].as_u64() > Some(50), "{report}");
}

#[test]
fn a_foxglove_client_sees_the_franka_panda_and_its_22_joints_live() {
    let Some(py) = python_with("websockets, google.protobuf") else {
        return;
    };
    let port = free_port();
    let child = teleop_task("franka-reach-pose", "franka", port, &["--episodes", "1"]);
    let v = client_asset(&py, port, 2.0, "package://dexbridge/franka_adapt_hand.urdf");
    let out = child.wait_with_output().expect("teleop ends");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let topics = &v["topics"];
    assert!(topics["/tf"]["count"].as_u64() > Some(20), "{v}");
    let tf = &topics["/tf"]["last"];
    // 37 links and the cube.
    assert_eq!(tf["transforms"], 38, "{tf}");
    assert_eq!(tf["parents"]["panda_link0"], "world", "{tf}");
    assert_eq!(tf["parents"]["panda_link8"], "panda_link7", "{tf}");
    assert_eq!(tf["parents"]["palm"], "wrist_pitch_link", "{tf}");
    assert!(tf["parents"]["tool0"].is_null(), "{tf}");
    assert_eq!(
        topics["/scene"]["entities"]["operator_hand"]["spheres"], 25,
        "{v}"
    );
    let joints = &topics["/joints"]["last"];
    for k in ["commanded", "applied", "measured"] {
        assert_eq!(
            joints[k].as_array().map(Vec::len),
            Some(22),
            "{k}: {joints}"
        );
    }
    let asset = &v["asset"];
    assert_eq!(asset["status"], 0, "{asset}");
    assert_eq!(asset["robot"], "franka_adapt_hand", "{asset}");
    assert_eq!(asset["links"], 37, "{asset}");
    let report: Value = serde_json::from_slice(&out.stdout).expect("report");
    assert_eq!(report["view"]["port"], port, "{report}");
}

#[test]
fn a_fast_session_serves_the_view_at_a_bounded_rate() {
    let Some(py) = python_with("websockets, google.protobuf") else {
        return;
    };
    let port = free_port();
    let child = teleop("fast", port, &["--episodes", "20", "--fast"]);
    let v = client(&py, port, 1.0);
    let out = child.wait_with_output().expect("teleop ends");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let tf = &v["topics"]["/tf"];
    assert!(tf["count"].as_u64() > Some(10), "{v}");
    // Steps run at thousands a second; the view still sends at most 50
    // updates a second, plus each episode's reset (always sent: a fast
    // episode lasts a fraction of a second).
    let rate = tf["rate_hz"].as_f64().expect("rate");
    assert!(rate <= 70.0, "{rate} Hz");
    let report: Value = serde_json::from_slice(&out.stdout).expect("report");
    assert_eq!(report["episodes"], 20, "{report}");
}

#[test]
fn a_taken_view_port_is_a_warning_and_the_session_runs_without_a_view() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let port = taken.local_addr().expect("addr").port();
    let out = teleop("taken", port, &["--episodes", "1", "--fast"])
        .wait_with_output()
        .expect("teleop ends");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("without the live view"), "{stderr}");
    let report: Value = serde_json::from_slice(&out.stdout).expect("report");
    assert!(report["view"].is_null(), "{report}");
    assert_eq!(report["successes"], 1, "{report}");
}

#[test]
fn node_sim_serves_the_view_of_a_multi_process_session() {
    let Some(py) = python_with("websockets, google.protobuf") else {
        return;
    };
    let port = free_port();
    let session = format!("test-view-nodes-{}", std::process::id());
    let node = |stage: &str, extra: &[&str]| {
        crate::common::lift_node(stage, &session, 2, extra, false)
            .spawn()
            .expect("spawn a node")
    };
    let port_s = port.to_string();
    let children = [
        node("recorder", &[]),
        node("retarget", &[]),
        node("source", &[]),
        node("sim", &["--view", &port_s]),
    ];
    let v = client(&py, port, 2.0);
    for c in children {
        let o = c.wait_with_output().expect("a node ends");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    assert!(v["topics"]["/tf"]["count"].as_u64() > Some(20), "{v}");
    assert_eq!(v["topics"]["/tf"]["last"]["transforms"], 37, "{v}");
    assert_eq!(v["asset"]["links"], 36, "{v}");
    let e = crate::common::fails_one_line(&["node", "source", "--task", "lift", "--view", "9"]);
    assert!(e.contains("--view belongs to the sim stage"), "{e}");
}

#[test]
fn the_saved_layout_shows_the_robot_and_plots_only_what_the_session_publishes() {
    use dexbridge_bridge::channels::TOPICS;
    use dexbridge_robot::joints::action_joints;
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/foxglove/teleop-layout.json");
    let text = std::fs::read_to_string(&path).expect("the layout");
    let layout: Value = serde_json::from_str(&text).expect("the layout is JSON");
    let panels = layout["configById"].as_object().expect("configById");
    // The 3D panel draws the URDF the view's asset handler serves.
    let three_d = panels
        .iter()
        .find(|(id, _)| id.starts_with("3D!"))
        .map(|(_, c)| c)
        .expect("a 3D panel");
    let urdf = three_d["layers"]
        .as_object()
        .and_then(|l| l.values().find(|l| l["layerId"] == "foxglove.Urdf"))
        .expect("a URDF layer");
    assert_eq!(
        urdf["url"],
        dexbridge::teleop::stages::view::urdf_uri(&dexbridge_robot::joints::UR5_ADAPT_HAND)
    );
    assert_eq!(three_d["followTf"], "world");
    // Every message path names a published topic; joint plots index the
    // action joints their labels name.
    let mut paths = Vec::new();
    for c in panels.values() {
        if let Some(p) = c["topicPath"].as_str() {
            paths.push((p.to_string(), None));
        }
        for p in c["paths"].as_array().into_iter().flatten() {
            let label = p["label"].as_str().map(str::to_string);
            paths.push((p["value"].as_str().expect("path").to_string(), label));
        }
    }
    assert!(paths.len() >= 10, "{paths:?}");
    let joints: Vec<&str> = action_joints().collect();
    for (p, label) in &paths {
        let topic = p.split('.').next().unwrap_or_default();
        assert!(TOPICS.contains(&topic), "{p}: not a published topic");
        if let Some(i) = p.strip_suffix(']').and_then(|s| s.rsplit_once('[')) {
            let i: usize = i.1.parse().expect("an index");
            let name = label
                .as_deref()
                .and_then(|l| l.split(' ').next())
                .expect("a label");
            assert_eq!(joints[i], format!("{name}_joint"), "{p}");
        }
    }
    // The layout tree names only panels it configures.
    fn leaves(v: &Value, out: &mut Vec<String>) {
        match v {
            Value::String(s) => out.push(s.clone()),
            Value::Object(o) => {
                for k in ["first", "second"] {
                    if let Some(c) = o.get(k) {
                        leaves(c, out);
                    }
                }
            }
            _ => {}
        }
    }
    let mut ids = Vec::new();
    leaves(&layout["layout"], &mut ids);
    assert_eq!(ids.len(), panels.len());
    assert!(ids.iter().all(|id| panels.contains_key(id)), "{ids:?}");
}

#[test]
fn expert_episodes_show_in_the_view_at_real_time() {
    let Some(py) = python_with("websockets, google.protobuf") else {
        return;
    };
    let port = free_port();
    let child = bin()
        .args(["expert", "--task", "lift", "--episodes", "1", "--json"])
        .args(["--view", &format!("127.0.0.1:{port}")])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn expert");
    let v = client(&py, port, 1.5);
    let out = child.wait_with_output().expect("expert ends");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let tf = &v["topics"]["/tf"];
    assert!(tf["count"].as_u64() > Some(20), "{v}");
    let rate = tf["rate_hz"].as_f64().expect("rate");
    assert!(rate > 15.0 && rate <= 55.0, "{rate} Hz");
    assert_eq!(v["topics"]["/scene"]["entities"]["cube"]["cubes"], 1, "{v}");
    let summary: Value = serde_json::from_slice(&out.stdout).expect("summary");
    assert_eq!(summary["successes"], 1, "{summary}");
    // Real time: the episode's steps took at least their 10 ms each.
    let steps = summary["mean_steps"].as_f64().expect("steps");
    let seconds = summary["seconds"].as_f64().expect("seconds");
    assert!(
        seconds >= steps * 0.01 * 0.95,
        "{seconds} s for {steps} steps"
    );
}
