//! MCAP session logs: written by `McapLog` through the session's channels,
//! read back with the mcap crate (channels, schemas, counts, JSON content,
//! the SDK's Foxglove messages), replayed through `McapSource` into the
//! same frames, truncated logs replaying their prefix, foreign files
//! refused, a log of the previous format replayed; and, when the test venv
//! has the `mcap` package, read by Python (tests/python/check_mcap.py).

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use dexbridge_bridge::channels::{
    RobotView, SceneSpec, COMMANDS_TOPIC, FRAMES_TOPIC, JOINTS_TOPIC, SCENE_TOPIC, SIM_STATE_TOPIC,
    STATUS_TOPIC, TF_TOPIC,
};
use dexbridge_bridge::mcap_log::{self, McapLog, McapLogError, LOG_FORMAT};
use dexbridge_bridge::shm::payload::{
    CommandFlags, CommandMsg, FrameMsg, HandMsg, StepFlags, StepKind, StepMsg,
};
use dexbridge_bridge::source::mcap::McapSource;
use dexbridge_bridge::source::{FrameSource, Poll};
use dexbridge_bridge::tracking::{Hand, HandStatus, Side, TrackingFrame};
use dexbridge_robot::joints::{ACTION_DIM, FRANKA_ADAPT_HAND, PANDA_READY, UR5_ADAPT_HAND};
use foxglove::messages::{FrameTransforms, SceneUpdate};
use foxglove::Decode;
use nalgebra::{Isometry3, Matrix4, Vector3};

/// The UR5's flange, where the operator's hand is drawn.
const TOOL_LINK: &str = UR5_ADAPT_HAND.flange;

/// Frames (and commands, and step messages: a reset and FRAMES - 1 steps,
/// step k driven by frame k).
const FRAMES: usize = 6;
const T0: u64 = 5_000_000_000;

fn hand(k: usize) -> Hand {
    let wrist = Matrix4::new_translation(&Vector3::new(0.2 + 0.01 * k as f32, 1.0, -0.4));
    let fingers = std::array::from_fn(|i| {
        Matrix4::new_translation(&Vector3::new(0.01 * i as f32, 0.002 * k as f32, 0.0))
    });
    let mut h = Hand::new(wrist, fingers);
    if k % 2 == 1 {
        h.forearm = Some([
            Matrix4::identity(),
            Matrix4::new_translation(&Vector3::new(-0.25, 0.0, 0.0)),
        ]);
    }
    h
}

fn frame_msg(k: usize) -> FrameMsg {
    let mut head = Matrix4::new_translation(&Vector3::new(0.0, 1.6, 0.1 * k as f32));
    head[(0, 0)] = 1.0;
    let mut f = FrameMsg::EMPTY;
    f.seq = k as u64 + 1;
    f.source_seq = 100 + k as u64;
    f.capture_time_s = 10.0 + k as f64 / 90.0;
    f.published_ns = T0 + (k as u64) * 11_111_111;
    f.head = std::array::from_fn(|i| head.as_slice()[i]);
    f.hand = HandMsg::new(Some(&hand(k)), HandStatus::Live);
    f
}

fn expected_frame(k: usize) -> TrackingFrame {
    let f = frame_msg(k);
    let mut t = TrackingFrame::empty(f.source_seq, f.capture_time_s);
    t.head = Matrix4::from_column_slice(&f.head);
    t.right = Some(hand(k));
    t
}

fn scene() -> SceneSpec {
    SceneSpec {
        boxes: vec![([0.6, 0.0, 0.125], [0.25, 0.25, 0.25])],
        cube_size: 0.06,
        target_region: Some(([0.55, 0.65], [-0.05, 0.05])),
        target_z: 0.25,
    }
}

/// Writes a log of FRAMES step messages, the k-th driven by command k + 1
/// and frame k, the last one ending the episode with a success.
fn write_log(path: &Path) -> mcap_log::McapSummary {
    let mut log = McapLog::create(path, scene(), Side::Right).expect("create");
    let model = log.channels().model().clone();
    for k in 0..FRAMES {
        let f = frame_msg(k);
        let mut c = CommandMsg::EMPTY;
        c.seq = k as u64 + 1;
        c.published_ns = f.published_ns + 1_000_000;
        let mut flags = CommandFlags::CALIBRATED;
        flags.set_if(CommandFlags::HAND_STALE, k == 3);
        c.flags = flags.bits();
        c.targets = std::array::from_fn(|i| i as f32 * 0.01 + k as f32 * 0.001);
        c.frame = f;
        let mut s = StepMsg::EMPTY;
        s.seq = k as u64 + 1;
        s.step = k as u64;
        s.kind = if k == 0 {
            StepKind::Reset
        } else {
            StepKind::Step
        }
        .wire();
        if k == FRAMES - 1 {
            s.flags = (StepFlags::DONE | StepFlags::SUCCESS).bits();
        }
        s.published_ns = c.published_ns + 1_000_000;
        s.reward = k as f32 * 0.5;
        s.obs_len = 3;
        s.obs[..3].copy_from_slice(&[1.0, 2.0, k as f32]);
        s.command = c;
        let measured = [0.1 * k as f32; ACTION_DIM];
        let q: [f64; ACTION_DIM] = measured.map(f64::from);
        let robot = RobotView {
            links: model
                .link_poses(&model.full_joint_positions(&q))
                .expect("link poses"),
            cube: Isometry3::translation(0.6, 0.0, 0.28 + 0.01 * k as f64),
            measured: measured.to_vec(),
        };
        log.step(&s, Some(&robot)).expect("step");
    }
    log.finish().expect("finish")
}

fn messages(path: &Path) -> BTreeMap<String, Vec<mcap::Message<'static>>> {
    let bytes = std::fs::read(path).expect("read log");
    let mut out: BTreeMap<String, Vec<_>> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).expect("mcap") {
        let m = m.expect("message");
        out.entry(m.channel.topic.clone()).or_default().push(m);
    }
    out
}

fn json(m: &mcap::Message) -> serde_json::Value {
    serde_json::from_slice(&m.data).expect("message is JSON")
}

#[test]
fn mcap_log_channels_schemas_and_content() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("session.mcap");
    let summary = write_log(&path);
    assert!(path.exists() && !mcap_log::partial_path(&path).exists());
    let n = FRAMES as u64;
    for topic in [
        FRAMES_TOPIC,
        COMMANDS_TOPIC,
        SIM_STATE_TOPIC,
        TF_TOPIC,
        STATUS_TOPIC,
        JOINTS_TOPIC,
    ] {
        assert_eq!(summary.count(topic), n, "{topic}");
    }
    // The hand on every step; the static scene on the first (the steps are
    // milliseconds apart).
    assert_eq!(summary.count(SCENE_TOPIC), n);

    let by_topic = messages(&path);
    let schema = |topic: &str| {
        let m = &by_topic[topic][0];
        let s = m.channel.schema.as_ref().expect("schema");
        (
            s.name.clone(),
            s.encoding.clone(),
            m.channel.message_encoding.clone(),
        )
    };
    let json_channel = |name: &str| (name.to_string(), "jsonschema".into(), "json".into());
    let proto_channel = |name: &str| (name.to_string(), "protobuf".into(), "protobuf".into());
    assert_eq!(
        schema(FRAMES_TOPIC),
        json_channel("dexbridge.TrackingFrame")
    );
    assert_eq!(schema(COMMANDS_TOPIC), json_channel("dexbridge.Command"));
    assert_eq!(schema(SIM_STATE_TOPIC), json_channel("dexbridge.SimState"));
    assert_eq!(schema(TF_TOPIC), proto_channel("foxglove.FrameTransforms"));
    assert_eq!(schema(SCENE_TOPIC), proto_channel("foxglove.SceneUpdate"));
    for topic in [FRAMES_TOPIC, COMMANDS_TOPIC, SIM_STATE_TOPIC] {
        let s = by_topic[topic][0].channel.schema.as_ref().unwrap();
        let _: serde_json::Value = serde_json::from_slice(&s.data).expect("schema is JSON");
    }

    // One time base: log time - monotonic stamp is the same on every channel.
    let frames = &by_topic[FRAMES_TOPIC];
    let offset = frames[0].log_time as i128 - T0 as i128;
    for (k, m) in frames.iter().enumerate() {
        assert_eq!(
            m.log_time as i128 - offset,
            frame_msg(k).published_ns as i128
        );
        assert_eq!(m.publish_time, m.log_time);
        let text = std::str::from_utf8(&m.data).unwrap();
        let parsed = dexbridge_bridge::tracking::json::parse_frame(text, 0).expect("frame parses");
        assert_eq!(parsed, expected_frame(k));
    }
    let steps = &by_topic[SIM_STATE_TOPIC];
    assert_eq!(
        steps[2].log_time as i128 - offset,
        frame_msg(2).published_ns as i128 + 2_000_000
    );

    let c = json(&by_topic[COMMANDS_TOPIC][3]);
    assert_eq!(c["flags"], serde_json::json!(["calibrated", "hand_stale"]));
    assert_eq!(c["targets"].as_array().unwrap().len(), 21);
    assert_eq!(c["source_seq"], 103);

    let last = FRAMES - 1;
    let s = json(&steps[last]);
    assert_eq!(s["kind"], "step");
    assert_eq!(s["flags"], serde_json::json!(["done", "success"]));
    assert_eq!(s["obs"], serde_json::json!([1.0, 2.0, last as f64]));
    assert_eq!(s["reward"], 2.5);
    assert_eq!(json(&steps[0])["kind"], "reset");

    let tf_msg = &by_topic[TF_TOPIC][1];
    let tf = FrameTransforms::decode(&tf_msg.data[..]).expect("FrameTransforms");
    let model = dexbridge_robot::kinematics::RobotModel::embedded().unwrap();
    assert_eq!(tf.transforms.len(), model.links().len() + 1);
    let tool = model
        .links()
        .iter()
        .position(|l| l.name == TOOL_LINK)
        .unwrap();
    let q = [0.1f64 as f32 as f64; ACTION_DIM];
    let expected = model.link_poses(&model.full_joint_positions(&q)).unwrap()[tool];
    // A tree as in the URDF: base_link in the world, tool0 in wrist_3_link.
    let root = &tf.transforms[0];
    assert_eq!(
        (root.parent_frame_id.as_str(), root.child_frame_id.as_str()),
        ("world", "base_link")
    );
    let t = &tf.transforms[tool];
    assert_eq!(
        (t.parent_frame_id.as_str(), t.child_frame_id.as_str()),
        ("wrist_3_link", TOOL_LINK)
    );
    // Composing the chain from the world gives the link's world pose.
    let pose = |t: &foxglove::messages::FrameTransform| {
        let (p, q) = (t.translation.unwrap(), t.rotation.unwrap());
        Isometry3::from_parts(
            nalgebra::Translation3::new(p.x, p.y, p.z),
            nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                q.w, q.x, q.y, q.z,
            )),
        )
    };
    let mut world = Isometry3::identity();
    let mut frame = TOOL_LINK.to_string();
    while frame != "world" {
        let t = tf
            .transforms
            .iter()
            .find(|t| t.child_frame_id == frame)
            .expect("in the tree");
        world = pose(t) * world;
        frame = t.parent_frame_id.clone();
    }
    let d = (world.translation.vector - expected.translation.vector).norm();
    assert!(d < 1e-9, "tool0 {world:?} vs {expected:?}");
    let cube = tf.transforms.last().unwrap();
    assert_eq!(cube.child_frame_id, "cube");
    assert!((cube.translation.as_ref().unwrap().z - 0.29).abs() < 1e-12);
    let ts = t.timestamp.unwrap();
    assert_eq!(ts.total_nanos(), tf_msg.log_time);

    let scene = SceneUpdate::decode(&by_topic[SCENE_TOPIC][0].data[..]).expect("SceneUpdate");
    let ids: Vec<&str> = scene.entities.iter().map(|e| e.id.as_str()).collect();
    assert_eq!(ids, ["box0", "target", "cube", "operator_hand"]);
    let e = &scene.entities;
    assert!(e[1].cubes[0].color.unwrap().a < 1.0);
    assert_eq!((e[2].frame_id.as_str(), e[2].frame_locked), ("cube", true));
    assert_eq!(e[0].cubes[0].size.unwrap().z, 0.25);
    // The hand: 25 joints, 24 bones; its wrist 25 cm beside the commanded tool.
    assert_eq!(e[3].spheres.len(), 25);
    assert_eq!(e[3].lines[0].points.len(), 48);
    let q0: [f64; ACTION_DIM] = std::array::from_fn(|i| (i as f32 * 0.01) as f64);
    let commanded = model.link_poses(&model.full_joint_positions(&q0)).unwrap()[tool];
    let w = e[3].spheres[0].pose.unwrap().position.unwrap();
    assert!((w.y - commanded.translation.y - 0.25).abs() < 1e-6, "{w:?}");
    let later = SceneUpdate::decode(&by_topic[SCENE_TOPIC][1].data[..]).unwrap();
    let ids: Vec<&str> = later.entities.iter().map(|e| e.id.as_str()).collect();
    assert_eq!(ids, ["operator_hand"]);

    // The metadata record names the format.
    let bytes = std::fs::read(&path).unwrap();
    let sum = mcap::Summary::read(&bytes).unwrap().expect("summary");
    assert_eq!(
        sum.stats.unwrap().message_count,
        summary.messages.values().sum::<u64>()
    );
    let index = sum
        .metadata_indexes
        .iter()
        .find(|m| m.name == mcap_log::SESSION_METADATA)
        .expect("session metadata");
    let meta = mcap::read::metadata(&bytes, index).expect("metadata");
    assert_eq!(meta.metadata["log_format"], LOG_FORMAT.to_string());
    assert_eq!(meta.metadata["side"], "rightHand");
}

#[test]
fn a_franka_log_draws_the_panda_its_22_joints_and_the_hand_at_its_flange() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("franka.mcap");
    let robot = &FRANKA_ADAPT_HAND;
    let mut log = McapLog::create_robot(&path, robot, scene(), Side::Right).expect("create");
    let model = log.channels().model().clone();
    assert_eq!(model.table().name, robot.name);
    let targets: Vec<f32> = PANDA_READY
        .iter()
        .map(|q| *q as f32)
        .chain(std::iter::repeat_n(0.1, robot.hand_joints.len()))
        .collect();
    let f = frame_msg(0);
    let mut c = CommandMsg::EMPTY;
    c.seq = 1;
    c.published_ns = f.published_ns + 1_000_000;
    c.flags = CommandFlags::CALIBRATED.bits();
    c.targets[..targets.len()].copy_from_slice(&targets);
    c.frame = f;
    let mut s = StepMsg::EMPTY;
    s.seq = 1;
    s.kind = StepKind::Reset.wire();
    s.published_ns = c.published_ns + 1_000_000;
    s.action = c.targets;
    s.command = c;
    let q: Vec<f64> = targets.iter().map(|v| f64::from(*v)).collect();
    let links = model
        .link_poses(&model.full_positions(&q).expect("22 joints"))
        .expect("link poses");
    let flange = model
        .links()
        .iter()
        .position(|l| l.name == robot.flange)
        .expect("the flange");
    let view = RobotView {
        links: links.clone(),
        cube: Isometry3::translation(0.5, 0.0, 0.03),
        measured: targets.clone(),
    };
    log.step(&s, Some(&view)).expect("step");
    let summary = log.finish().expect("finish");
    assert_eq!(summary.count(TF_TOPIC), 1);

    let by_topic = messages(&path);
    let tf = FrameTransforms::decode(&by_topic[TF_TOPIC][0].data[..]).expect("FrameTransforms");
    assert_eq!(tf.transforms.len(), model.links().len() + 1);
    let edge = |i: usize| {
        let t = &tf.transforms[i];
        (t.parent_frame_id.as_str(), t.child_frame_id.as_str())
    };
    assert_eq!(edge(0), ("world", "panda_link0"));
    assert_eq!(edge(flange), ("panda_link7", "panda_link8"));
    assert!(tf.transforms.iter().any(|t| t.child_frame_id == "palm"));
    // 22 targets in the JSON channels and their schema.
    let c = json(&by_topic[COMMANDS_TOPIC][0]);
    assert_eq!(c["targets"].as_array().map(Vec::len), Some(22));
    let st = json(&by_topic[SIM_STATE_TOPIC][0]);
    assert_eq!(st["action"].as_array().map(Vec::len), Some(22));
    let schema = &by_topic[COMMANDS_TOPIC][0]
        .channel
        .schema
        .as_ref()
        .unwrap()
        .data;
    let schema: serde_json::Value = serde_json::from_slice(schema).expect("JSON schema");
    let targets_schema = &schema["properties"]["targets"];
    assert_eq!(targets_schema["maxItems"], 22);
    let described = targets_schema["description"].as_str().unwrap_or_default();
    assert!(
        described.contains("panda_joint7, wrist_pitch_joint"),
        "{described}"
    );
    // The calibrated hand's wrist is drawn 25 cm beside the commanded flange.
    let scene = SceneUpdate::decode(&by_topic[SCENE_TOPIC][0].data[..]).expect("SceneUpdate");
    let hand = scene
        .entities
        .iter()
        .find(|e| e.id == "operator_hand")
        .expect("the hand");
    let w = hand.spheres[0].pose.unwrap().position.unwrap();
    let at = links[flange].translation.vector;
    let d = Vector3::new(w.x - at.x, w.y - at.y - 0.25, w.z - at.z).norm();
    assert!(d < 1e-6, "the wrist is {d} m off the flange's spot");
    // The frames still replay.
    let mut src = McapSource::open(&path).expect("open");
    assert_eq!(replay_all(&mut src), vec![expected_frame(0)]);
}

#[test]
fn mcap_log_refuses_to_overwrite() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.mcap");
    std::fs::write(&path, b"precious").unwrap();
    let e = McapLog::create(&path, scene(), Side::Right)
        .err()
        .expect("refused");
    assert!(matches!(e, McapLogError::Exists(_)), "{e}");
    assert!(!e.to_string().contains('\n'));
    assert_eq!(std::fs::read(&path).unwrap(), b"precious");

    // A leftover partial log is kept too.
    let other = dir.path().join("t.mcap");
    std::fs::write(mcap_log::partial_path(&other), b"half").unwrap();
    let e = McapLog::create(&other, scene(), Side::Right)
        .err()
        .expect("refused");
    assert!(matches!(e, McapLogError::PartialExists(_)), "{e}");

    // PATH appearing during the session: finish() keeps both files.
    let late = dir.path().join("late.mcap");
    let log = McapLog::create(&late, scene(), Side::Right).unwrap();
    std::fs::write(&late, b"someone else").unwrap();
    let e = log.finish().expect_err("refused");
    assert!(matches!(e, McapLogError::Exists(_)), "{e}");
    assert_eq!(std::fs::read(&late).unwrap(), b"someone else");
    assert!(mcap_log::partial_path(&late).exists());
}

/// Replays every frame of `src`, the clock jumping a second ahead whenever
/// nothing is due (every log here spans less than a second).
fn replay_all(src: &mut McapSource) -> Vec<TrackingFrame> {
    let mut out = Vec::new();
    let mut now = 1000.0;
    let mut idle = 0;
    loop {
        match src.poll(now, Duration::ZERO).expect("poll") {
            Poll::Frame(inc) => out.push(inc.decoded.expect("decodes")),
            Poll::Idle => {
                idle += 1;
                assert!(idle < 3, "idle a second after the last frame");
                now += 1.0;
            }
            Poll::End => return out,
        }
    }
}

#[test]
fn mcap_source_replays_the_same_frames_at_recorded_timing() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("session.mcap");
    write_log(&path);
    let mut src = McapSource::open(&path).expect("open");
    assert_eq!(src.describe(), format!("mcap:{}", path.display()));
    // Paced: the first frame at once, the second 11.1 ms later.
    assert!(matches!(
        src.poll(100.0, Duration::ZERO).unwrap(),
        Poll::Frame(_)
    ));
    assert!(matches!(
        src.poll(100.005, Duration::ZERO).unwrap(),
        Poll::Idle
    ));
    let Poll::Frame(second) = src.poll(100.012, Duration::ZERO).unwrap() else {
        panic!("second frame due");
    };
    assert_eq!(second.decoded.unwrap(), expected_frame(1));
    let rest = replay_all(&mut src);
    let expected: Vec<_> = (2..FRAMES).map(expected_frame).collect();
    assert_eq!(rest, expected);
    assert!(src.truncated().is_none());
    assert!(matches!(src.poll(1e4, Duration::ZERO).unwrap(), Poll::End));
}

#[test]
fn a_log_of_the_first_format_replays() {
    // Written by the previous version (hand-written JSON `/tf` and `/scene`,
    // no `log_format` key), trimmed to its first 30 frames.
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/session-format1.mcap");
    let mut src = McapSource::open(&path).expect("open a format-1 log");
    let frames = replay_all(&mut src);
    assert_eq!(frames.len(), 30);
    assert!(frames.windows(2).all(|w| w[1].seq > w[0].seq));
    assert!(frames.iter().all(|f| f.right.is_some()));
    assert!(src.truncated().is_none());
}

#[test]
fn mcap_source_replays_the_readable_prefix_of_a_truncated_log() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("session.mcap");
    write_log(&path);
    let bytes = std::fs::read(&path).unwrap();
    let footer = mcap::read::footer(&bytes).unwrap();
    // Killed while writing the data-end record: no summary, no end magic,
    // half a record at the end.
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..footer.summary_start as usize - 5]).unwrap();
    let mut src = McapSource::open(&cut).expect("open truncated");
    let all: Vec<_> = (0..FRAMES).map(expected_frame).collect();
    assert_eq!(replay_all(&mut src), all);
    assert!(src.truncated().is_some());

    // Cut inside the only chunk: nothing readable, one line saying so.
    let cut2 = dir.path().join("cut2.mcap");
    let sum = mcap::Summary::read(&bytes).unwrap().expect("summary");
    let chunk = &sum.chunk_indexes[0];
    let mid = chunk.chunk_start_offset + chunk.chunk_length / 2;
    std::fs::write(&cut2, &bytes[..mid as usize]).unwrap();
    let e = McapSource::open(&cut2).err().expect("no frames");
    let msg = e.to_string();
    assert!(msg.contains("no readable /tracking/frames"), "{msg}");
    assert!(!msg.contains('\n'));
}

/// Writes an MCAP file of one message `data` on `topic` in `encoding`,
/// with the schema (name, encoding) when given.
fn one_message_mcap(
    path: &Path,
    schema: Option<(&str, &str)>,
    topic: &str,
    encoding: &str,
    data: &[u8],
) {
    let f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = mcap::Writer::new(f).unwrap();
    let schema = schema.map_or(0, |(name, enc)| w.add_schema(name, enc, b"").unwrap());
    let ch = w
        .add_channel(schema, topic, encoding, &BTreeMap::new())
        .unwrap();
    let header = mcap::records::MessageHeader {
        channel_id: ch,
        sequence: 1,
        log_time: 1,
        publish_time: 1,
    };
    w.write_to_known_channel(&header, data).unwrap();
    w.finish().unwrap();
}

#[test]
fn mcap_source_refuses_foreign_and_non_mcap_files() {
    let dir = tempfile::tempdir().unwrap();
    let foreign = dir.path().join("foreign.mcap");
    one_message_mcap(&foreign, None, "/camera/info", "json", b"{}");
    let e = McapSource::open(&foreign).err().expect("foreign");
    assert!(e.to_string().contains("no /tracking/frames channel"), "{e}");

    // Frames in an encoding this version does not replay: one line naming it.
    let other = dir.path().join("other-format.mcap");
    one_message_mcap(
        &other,
        Some(("dexbridge.TrackingFrameV9", "protobuf")),
        FRAMES_TOPIC,
        "protobuf",
        b"\x08\x01",
    );
    let e = McapSource::open(&other)
        .err()
        .expect("other format")
        .to_string();
    assert!(
        e.contains("`dexbridge.TrackingFrameV9` encoded as protobuf"),
        "{e}"
    );
    assert!(e.contains("session log formats 1 to"), "{e}");
    assert!(!e.contains('\n'));

    let text = dir.path().join("frames.jsonl");
    std::fs::write(&text, b"{\"timestamp\": 1}\n").unwrap();
    let e = McapSource::open(&text).err().expect("not mcap");
    assert!(e.to_string().ends_with("not an MCAP file"), "{e}");
    let empty = dir.path().join("empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    assert!(McapSource::open(&empty).is_err());
    let missing = dir.path().join("missing.mcap");
    assert!(McapSource::open(&missing).is_err());
}

use crate::common::python_with;

#[test]
fn mcap_log_reads_in_python() {
    let Some(py) = python_with("mcap") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("session.mcap");
    write_log(&path);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/check_mcap.py");
    let o = Command::new(&py).arg(&script).arg(&path).output().unwrap();
    assert!(
        o.status.success(),
        "python mcap check failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("check prints JSON");
    assert_eq!(v["counts"][FRAMES_TOPIC], FRAMES);
    assert_eq!(v["counts"][TF_TOPIC], FRAMES);
    assert_eq!(v["counts"][STATUS_TOPIC], FRAMES);
    assert_eq!(v["schemas"][SCENE_TOPIC], "foxglove.SceneUpdate");
    assert_eq!(v["first_frame_seq"], 100);
    let children = v["tf_children"].as_array().expect("tf children");
    assert_eq!(children.last(), Some(&serde_json::json!("cube")));
    assert!(children.contains(&serde_json::json!(TOOL_LINK)));
    assert_eq!(v["first_status"]["safety"], "following");
}
