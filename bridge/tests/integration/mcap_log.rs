//! MCAP session logs: written by `McapLog`, read back with the mcap crate
//! (channels, schemas, counts, JSON content, Foxglove transforms), replayed
//! through `McapSource` into the same frames, truncated logs replaying their
//! prefix, foreign files refused; and, when the test venv has the `mcap`
//! package, read by Python (tests/python/check_mcap.py).

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use dexbridge_bridge::mcap_log::{
    self, McapLog, McapLogError, SceneSpec, COMMANDS_TOPIC, FRAMES_TOPIC, SCENE_TOPIC,
    SIM_STATE_TOPIC, TF_TOPIC,
};
use dexbridge_bridge::shm::payload::{
    CommandFlags, CommandMsg, FrameMsg, HandMsg, StepFlags, StepKind, StepMsg,
};
use dexbridge_bridge::source::mcap::McapSource;
use dexbridge_bridge::source::{FrameSource, Poll};
use dexbridge_bridge::tracking::{Hand, HandStatus, Side, TrackingFrame};
use nalgebra::{Isometry3, Matrix4, Vector3};

const FRAMES: usize = 6;
const STEPS: usize = 4;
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

/// Writes a log of FRAMES frames, FRAMES commands and a reset + STEPS steps.
fn write_log(path: &Path) -> mcap_log::McapSummary {
    let mut log = McapLog::create(path, scene(), Side::Right).expect("create");
    for k in 0..FRAMES {
        let f = frame_msg(k);
        log.frame(&f).expect("frame");
        let mut c = CommandMsg::EMPTY;
        c.seq = k as u64 + 1;
        c.published_ns = f.published_ns + 1_000_000;
        let mut flags = CommandFlags::CALIBRATED;
        flags.set_if(CommandFlags::HAND_STALE, k == 3);
        c.flags = flags.bits();
        c.targets = std::array::from_fn(|i| i as f32 * 0.01 + k as f32);
        c.frame = f;
        log.command(&c).expect("command");
    }
    for k in 0..=STEPS {
        let mut s = StepMsg::EMPTY;
        s.seq = k as u64 + 1;
        s.step = k as u64;
        s.kind = if k == 0 {
            StepKind::Reset
        } else {
            StepKind::Step
        }
        .wire();
        if k == STEPS {
            s.flags = (StepFlags::DONE | StepFlags::SUCCESS).bits();
        }
        s.published_ns = T0 + k as u64 * 10_000_000;
        s.reward = k as f32 * 0.5;
        s.obs_len = 3;
        s.obs[..3].copy_from_slice(&[1.0, 2.0, k as f32]);
        let links = [
            ("base_link", Isometry3::identity()),
            (
                "tool0",
                Isometry3::new(Vector3::new(0.5, 0.1, 0.3), Vector3::new(0.0, 0.0, 0.5)),
            ),
        ];
        let cube = Isometry3::translation(0.6, 0.0, 0.28 + 0.01 * k as f64);
        log.step(&s, &links, cube).expect("step");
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
    assert_eq!(summary.count(FRAMES_TOPIC), FRAMES as u64);
    assert_eq!(summary.count(COMMANDS_TOPIC), FRAMES as u64);
    assert_eq!(summary.count(SIM_STATE_TOPIC), STEPS as u64 + 1);
    assert_eq!(summary.count(TF_TOPIC), STEPS as u64 + 1);
    // First step (the reset) only: the steps are 10 ms apart.
    assert_eq!(summary.count(SCENE_TOPIC), 1);

    let by_topic = messages(&path);
    let schema = |topic: &str| {
        let m = &by_topic[topic][0];
        let s = m.channel.schema.as_ref().expect("schema");
        assert_eq!(m.channel.message_encoding, "json");
        assert_eq!(s.encoding, "jsonschema");
        let _: serde_json::Value = serde_json::from_slice(&s.data).expect("schema is JSON");
        s.name.clone()
    };
    assert_eq!(schema(FRAMES_TOPIC), "dexbridge.TrackingFrame");
    assert_eq!(schema(COMMANDS_TOPIC), "dexbridge.Command");
    assert_eq!(schema(SIM_STATE_TOPIC), "dexbridge.SimState");
    assert_eq!(schema(TF_TOPIC), "foxglove.FrameTransforms");
    assert_eq!(schema(SCENE_TOPIC), "foxglove.SceneUpdate");
    for (topic, n) in [
        (FRAMES_TOPIC, FRAMES),
        (COMMANDS_TOPIC, FRAMES),
        (SIM_STATE_TOPIC, STEPS + 1),
        (TF_TOPIC, STEPS + 1),
        (SCENE_TOPIC, 1),
    ] {
        assert_eq!(by_topic[topic].len(), n, "{topic}");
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
    assert_eq!(steps[2].log_time as i128 - offset, T0 as i128 + 20_000_000);

    let c = json(&by_topic[COMMANDS_TOPIC][3]);
    assert_eq!(c["flags"], serde_json::json!(["calibrated", "hand_stale"]));
    assert_eq!(c["targets"].as_array().unwrap().len(), 21);
    assert_eq!(c["source_seq"], 103);

    let s = json(&steps[STEPS]);
    assert_eq!(s["kind"], "step");
    assert_eq!(s["flags"], serde_json::json!(["done", "success"]));
    assert_eq!(s["obs"], serde_json::json!([1.0, 2.0, STEPS as f64]));
    assert_eq!(s["reward"], 2.0);
    assert_eq!(json(&steps[0])["kind"], "reset");

    let tf = json(&by_topic[TF_TOPIC][1]);
    let t = tf["transforms"].as_array().unwrap();
    assert_eq!(t.len(), 3);
    assert_eq!(t[1]["parent_frame_id"], "world");
    assert_eq!(t[1]["child_frame_id"], "tool0");
    assert_eq!(t[1]["translation"]["x"], 0.5);
    let q = &t[1]["rotation"];
    let half = 0.25f64;
    assert!((q["z"].as_f64().unwrap() - half.sin()).abs() < 1e-12, "{q}");
    assert!((q["w"].as_f64().unwrap() - half.cos()).abs() < 1e-12, "{q}");
    assert_eq!(t[2]["child_frame_id"], "cube");
    assert!((t[2]["translation"]["z"].as_f64().unwrap() - 0.29).abs() < 1e-12);
    let ns = by_topic[TF_TOPIC][1].log_time;
    assert_eq!(t[0]["timestamp"]["sec"], ns / 1_000_000_000);
    assert_eq!(t[0]["timestamp"]["nsec"], ns % 1_000_000_000);

    let scene = json(&by_topic[SCENE_TOPIC][0]);
    let ents = scene["entities"].as_array().unwrap();
    let ids: Vec<&str> = ents.iter().map(|e| e["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["box0", "target", "cube"]);
    assert!(ents[1]["cubes"][0]["color"]["a"].as_f64().unwrap() < 1.0);
    assert_eq!(ents[2]["frame_id"], "cube");
    assert_eq!(ents[2]["frame_locked"], true);
    assert_eq!(ents[0]["cubes"][0]["size"]["z"], 0.25);

    // The summary section is there and agrees.
    let bytes = std::fs::read(&path).unwrap();
    let sum = mcap::Summary::read(&bytes).unwrap().expect("summary");
    assert_eq!(
        sum.stats.unwrap().message_count,
        summary.messages.values().sum::<u64>()
    );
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

#[test]
fn mcap_source_refuses_foreign_and_non_mcap_files() {
    let dir = tempfile::tempdir().unwrap();
    let foreign = dir.path().join("foreign.mcap");
    {
        let f = std::io::BufWriter::new(std::fs::File::create(&foreign).unwrap());
        let mut w = mcap::Writer::new(f).unwrap();
        let ch = w
            .add_channel(0, "/camera/info", "json", &BTreeMap::new())
            .unwrap();
        let header = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: 1,
            log_time: 1,
            publish_time: 1,
        };
        w.write_to_known_channel(&header, b"{}").unwrap();
        w.finish().unwrap();
    }
    let e = McapSource::open(&foreign).err().expect("foreign");
    assert!(e.to_string().contains("no /tracking/frames channel"), "{e}");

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
    assert_eq!(v["counts"][TF_TOPIC], STEPS + 1);
    assert_eq!(v["schemas"][SCENE_TOPIC], "foxglove.SceneUpdate");
    assert_eq!(v["first_frame_seq"], 100);
    assert_eq!(
        v["tf_children"],
        serde_json::json!(["base_link", "tool0", "cube"])
    );
}
