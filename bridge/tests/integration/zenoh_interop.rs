//! Interop: bridge/python/avp_forward.py (eclipse-zenoh, Python) publishes
//! a JSONL recording of a closing hand; `ZenohSource` (Rust zenoh, listening
//! on a free loopback port with scouting off, from a JSON5 config file)
//! receives it, and every frame decodes, validates and retargets, with the
//! finger flexion targets rising.
//!
//! Python comes from `DEXBRIDGE_PYTHON` or build/venv/bin/python; without
//! one that has `zenoh` the test is skipped, except under `CI=true`, where
//! it fails (`make pydeps`, part of `make test`, installs it).
//!
//! Rust to Rust (no Python): the default session caps zenoh messages,
//! payloads over the frame size limit are counted `oversized` unparsed, and
//! frames are stamped on arrival, so a backlog that waited in the queue is
//! dropped as `late` instead of passing as fresh.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use dexbridge_bridge::retarget::{
    FingerMethod, HandAngles, HandSkeleton, RetargetConfig, Retargeter,
};
use dexbridge_bridge::source::zenoh::{session_config, ZenohSource, DEFAULT_KEY};
use dexbridge_bridge::source::{FrameSource, Poll};
use dexbridge_bridge::tracking::json::write_frame;
use dexbridge_bridge::tracking::{FrameValidator, Hand, Side, TrackingFrame, ValidatorConfig};
use dexbridge_robot::joints::{action_index, ACTION_DIM};
use dexbridge_robot::kinematics::RobotModel;
use nalgebra::{Matrix4, Vector3};

/// Frames of the closing hand.
pub(crate) const FRAMES: usize = 40;

use crate::common::python_with;

/// Frame `k` of a right hand closing from open (k = 0) to a fist.
pub(crate) fn closing_frame(k: usize) -> TrackingFrame {
    let s = k as f32 / (FRAMES - 1) as f32;
    let mut a = HandAngles::default();
    for f in &mut a.fingers {
        f.mcp = 1.2 * s;
        f.pip = 1.3 * s;
        f.dip = 0.7 * s;
    }
    a.thumb.mcp = 0.5 * s;
    a.thumb.ip = 0.6 * s;
    let fingers = HandSkeleton::default().joints(&a, Side::Right);
    // Native Y-up world: the wrist in front of the operator at desk height.
    let wrist = Matrix4::new_translation(&Vector3::new(0.2, 1.0, -0.4));
    let mut f = TrackingFrame::empty(k as u64 + 1, 100.0 + k as f64 / 90.0);
    f.head = Matrix4::new_translation(&Vector3::new(0.0, 1.6, 0.0));
    f.right = Some(Hand::new(wrist, fingers));
    f
}

/// Writes the closing hand's FRAMES frames as a JSONL recording.
pub(crate) fn write_closing_jsonl(path: &Path) {
    let mut f = std::fs::File::create(path).unwrap();
    for k in 0..FRAMES {
        writeln!(f, "{}", write_frame(&closing_frame(k))).unwrap();
    }
}

/// A right-hand retargeter (the embedded map, linear fingers) and the UR5
/// reference pose it calibrates at (elbow up, tool down, as `dexbridge
/// robot ik` uses).
pub(crate) fn retargeter_at_home() -> (Retargeter, [f32; ACTION_DIM]) {
    let model = RobotModel::embedded().expect("robot model");
    let retargeter = Retargeter::new(
        RetargetConfig::embedded().expect("retarget map"),
        FingerMethod::Linear,
        Side::Right,
        &model,
    )
    .expect("retargeter");
    let h = std::f32::consts::FRAC_PI_2;
    let mut home = [0.0f32; ACTION_DIM];
    home[..6].copy_from_slice(&[0.0, -h, h, -h, -h, 0.0]);
    (retargeter, home)
}

pub(crate) fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind a free port");
    l.local_addr().expect("local addr").port()
}

#[test]
fn avp_forward_to_zenoh_source_retargets_a_closing_hand() {
    let Some(py) = python_with("zenoh") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let jsonl = dir.path().join("closing.jsonl");
    write_closing_jsonl(&jsonl);
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let conf = dir.path().join("zenoh.json5");
    std::fs::write(
        &conf,
        format!(
            "{{\n  // the bridge side: a peer on one loopback port, no scouting\n  \
             mode: \"peer\",\n  listen: {{ endpoints: [\"{endpoint}\"] }},\n  \
             scouting: {{ multicast: {{ enabled: false }} }},\n}}\n"
        ),
    )
    .unwrap();
    let config = session_config(Some(&conf)).expect("config file loads");
    // Interop, not timing: a loaded test machine may fall behind by more
    // than the live age limit.
    let mut source = ZenohSource::open(DEFAULT_KEY, config)
        .expect("zenoh source")
        .with_max_queue_age(Duration::from_secs(30));

    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/avp_forward.py");
    let mut child = Command::new(&py)
        .arg(&script)
        .arg("--from-jsonl")
        .arg(&jsonl)
        .args(["--connect", &endpoint, "--rate", "200"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start avp_forward.py");

    let (mut retargeter, home) = retargeter_at_home();
    let mut validator = FrameValidator::new(ValidatorConfig::default());
    let mut targets = Vec::new();
    let mut received = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    while received.len() < FRAMES && Instant::now() < deadline {
        match source.poll(0.0, Duration::from_millis(50)).expect("poll") {
            Poll::Frame(inc) => {
                let frame = inc.decoded.expect("every frame decodes");
                let accepted = validator
                    .push(frame.clone())
                    .expect("every frame validates");
                let hand = accepted.frame.right.as_ref().expect("right hand");
                if targets.is_empty() {
                    retargeter
                        .calibrate(hand, &home, frame.capture_time_s)
                        .expect("calibrates");
                }
                targets.push(
                    retargeter
                        .retarget(hand, frame.capture_time_s)
                        .expect("retargets"),
                );
                received.push(frame);
            }
            Poll::Idle => {}
            Poll::End => break,
        }
        if let Ok(Some(status)) = child.try_wait() {
            if !status.success() {
                break;
            }
        }
    }
    let out = child.wait_with_output().expect("avp_forward.py ends");
    assert!(
        out.status.success(),
        "avp_forward.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        received.len(),
        FRAMES,
        "frames received (forwarder said: {})",
        String::from_utf8_lossy(&out.stderr).trim()
    );
    let expected: Vec<_> = (0..FRAMES).map(closing_frame).collect();
    assert_eq!(received, expected, "frames arrive unchanged and in order");
    assert_eq!(validator.stats().accepted, FRAMES as u64);
    assert_eq!(retargeter.stats().angle_failures, 0);
    for joint in [
        "index_mcp_joint",
        "index_pip_joint",
        "middle_mcp_joint",
        "ring_pip_joint",
    ] {
        let i = action_index(joint).expect("joint");
        let first = targets[0][i];
        let last = targets[FRAMES - 1][i];
        assert!(last > first + 0.3, "{joint}: {first} -> {last}");
        for w in targets.windows(2) {
            assert!(
                w[1][i] >= w[0][i] - 1e-4,
                "{joint} fell: {} -> {}",
                w[0][i],
                w[1][i]
            );
        }
    }
}

/// A `ZenohSource` on a free loopback port with the default (capped)
/// config, and a publisher session connected to it, once a probe frame has
/// made it through.
fn connected_pair() -> (ZenohSource, zenoh::Session) {
    use zenoh::Wait;
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut config = session_config(None).expect("default config");
    config
        .insert_json5("listen/endpoints", &format!("[\"{endpoint}\"]"))
        .expect("listen endpoint");
    let mut source = ZenohSource::open(DEFAULT_KEY, config).expect("zenoh source");
    let mut pc = zenoh::Config::default();
    for (k, v) in [
        ("mode", "\"peer\"".to_string()),
        ("connect/endpoints", format!("[\"{endpoint}\"]")),
        ("listen/endpoints", "[]".to_string()),
        ("scouting/multicast/enabled", "false".to_string()),
    ] {
        pc.insert_json5(k, &v).expect("publisher config");
    }
    let publisher = zenoh::open(pc).wait().expect("publisher session");
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        assert!(Instant::now() < deadline, "the publisher never got through");
        publisher
            .put(DEFAULT_KEY, write_frame(&closing_frame(0)))
            .wait()
            .expect("put");
        if let Poll::Frame(_) = source.poll(0.0, Duration::from_millis(100)).expect("poll") {
            break;
        }
    }
    // Drain the probes still on their way.
    std::thread::sleep(Duration::from_millis(200));
    while let Poll::Frame(_) = source.poll(0.0, Duration::from_millis(50)).expect("poll") {}
    (source, publisher)
}

/// Polls until a frame comes (at most 10 s).
fn next_frame(source: &mut ZenohSource) -> dexbridge_bridge::source::Incoming {
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline {
        if let Poll::Frame(inc) = source.poll(0.0, Duration::from_millis(50)).expect("poll") {
            return *inc;
        }
    }
    panic!("no frame arrived");
}

#[test]
fn the_default_session_caps_zenoh_messages_and_oversized_payloads_are_counted() {
    use dexbridge_bridge::source::zenoh::ZENOH_MAX_MESSAGE_BYTES;
    use dexbridge_bridge::tracking::{DropKind, MAX_FRAME_BYTES};
    use zenoh::Wait;
    let config = session_config(None).expect("default config");
    assert_eq!(
        config
            .get_json("transport/link/rx/max_message_size")
            .expect("the key exists in zenoh 1.10"),
        ZENOH_MAX_MESSAGE_BYTES.to_string()
    );
    let (mut source, publisher) = connected_pair();
    let mut validator = FrameValidator::default();
    // Over our limit, under zenoh's: arrives, counted, never parsed (it is
    // valid JSON padding that would otherwise decode as a frame).
    let good = write_frame(&closing_frame(1));
    let padded = format!("{good}{}", " ".repeat(MAX_FRAME_BYTES));
    let block = zenoh::qos::CongestionControl::Block;
    publisher
        .put(DEFAULT_KEY, padded)
        .congestion_control(block)
        .wait()
        .expect("put");
    let inc = next_frame(&mut source);
    assert_eq!(
        validator.push_decoded(inc.decoded).map_err(|r| r.kind()),
        Err(DropKind::Oversized)
    );
    assert_eq!(validator.drops().oversized, 1);
    // Over zenoh's cap: dropped by the transport; the next frame is the
    // next one that arrives.
    let huge = format!("{}{good}", " ".repeat(ZENOH_MAX_MESSAGE_BYTES + 1));
    publisher
        .put(DEFAULT_KEY, huge)
        .congestion_control(block)
        .wait()
        .expect("put");
    publisher
        .put(DEFAULT_KEY, good)
        .congestion_control(block)
        .wait()
        .expect("put");
    let inc = next_frame(&mut source);
    let frame = inc.decoded.expect("the small frame decodes");
    assert_eq!(frame, closing_frame(1));
}

#[test]
fn frames_are_stamped_on_arrival_and_a_stale_backlog_is_dropped_as_late() {
    use dexbridge_bridge::clock::now_ns;
    use zenoh::Wait;
    let (mut source, publisher) = connected_pair();
    let late_before = source.decode_drops().late;
    // A backlog the bridge did not take in time (it was busy).
    for k in 1..=10 {
        publisher
            .put(DEFAULT_KEY, write_frame(&closing_frame(k)))
            .wait()
            .expect("put");
    }
    std::thread::sleep(Duration::from_millis(400));
    let sent_ns = now_ns();
    publisher
        .put(DEFAULT_KEY, write_frame(&closing_frame(11)))
        .wait()
        .expect("put");
    // Polled 70 ms after it was sent: within the 100 ms queue age, and long
    // enough that delivery delayed by a loaded machine still leaves 35 ms.
    std::thread::sleep(Duration::from_millis(70));
    let inc = next_frame(&mut source);
    let polled_ns = now_ns();
    assert_eq!(inc.decoded.expect("decodes"), closing_frame(11));
    // Stamped when it arrived, well before it was polled.
    assert!(inc.received_ns >= sent_ns, "stamped before it was sent");
    assert!(
        polled_ns - inc.received_ns >= 35_000_000,
        "stamped at the poll, not on arrival ({} ms before the poll)",
        (polled_ns - inc.received_ns) / 1_000_000
    );
    assert_eq!(source.decode_drops().late - late_before, 10);
}
