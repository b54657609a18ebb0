//! The teleop bridge end to end: the `dexbridge teleop` and `dexbridge node`
//! binaries with real iceoryx2 services between stages, the virtual
//! operator's success, JSONL replay through retargeting into the simulator,
//! bad frames, tracking stalls and the safety hold, separate processes, a
//! real-time session's 100 Hz loop, and Ctrl-C.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::{bin, json};
use dexbridge_bridge::retarget::HandSkeleton;
use dexbridge_bridge::tracking::{json::frame_to_value, Hand, Side, TrackingFrame};
use dexbridge_datasets::Dataset;
use nalgebra::{Matrix4, Vector3};
use serde_json::Value;

/// A session name no other test (or run) uses.
fn session(name: &str) -> String {
    format!("test-{name}-{}", std::process::id())
}

/// The operator's hand at closure `c` (0 open, 1 closed), wrist displaced
/// by `d` (Z-up world, m) from its start, as a Vision Pro frame at time `t`.
fn hand_frame(seq: u64, t: f64, c: f32, d: Vector3<f32>) -> TrackingFrame {
    let a = crate::common::closing_hand_angles(c);
    // Native Y-up: Z-up (x, y, z) is native (x, z, -y). A real hand is never
    // perfectly still: 0.3 mm of tremor (a bit-identical pose counts as frozen).
    let mut wrist = Matrix4::identity();
    let tremor = 0.0003 * (std::f64::consts::TAU * 9.0 * t).sin() as f32;
    wrist[(0, 3)] = 0.3 + d.x + tremor;
    wrist[(1, 3)] = 1.1 + d.z;
    wrist[(2, 3)] = -0.2 - d.y;
    let mut f = TrackingFrame::empty(seq, t);
    f.head[(1, 3)] = 1.6 + 0.001 * (t as f32).sin();
    f.right = Some(Hand::new(
        wrist,
        HandSkeleton::default().joints(&a, Side::Right),
    ));
    f
}

fn smooth(x: f64) -> f32 {
    let s = x.clamp(0.0, 1.0);
    (s * s * (3.0 - 2.0 * s)) as f32
}

/// A closing hand that also moves the wrist by `D`: still 0.5 s, closing and
/// moving over 1.5 s, still for 1 s (90 Hz).
pub(crate) const D: [f32; 3] = [0.05, 0.0, 0.03];

pub(crate) fn closing_hand_lines() -> Vec<Value> {
    (0..270)
        .map(|i| {
            let t = i as f64 / 90.0;
            let c = smooth((t - 0.5) / 1.5);
            frame_to_value(&hand_frame(i + 1, 100.0 + t, c, Vector3::from(D) * c))
        })
        .collect()
}

/// Writes the closing-hand recording ([`closing_hand_lines`], 3 s at 90 Hz)
/// as JSONL to `path`; its frame count.
pub(crate) fn write_closing(path: &Path) -> usize {
    let lines: Vec<String> = closing_hand_lines().iter().map(|v| v.to_string()).collect();
    write_jsonl(path, &lines);
    lines.len()
}

pub(crate) fn write_jsonl(path: &Path, lines: &[String]) {
    let mut f = std::fs::File::create(path).expect("create jsonl");
    for l in lines {
        writeln!(f, "{l}").expect("write jsonl");
    }
}

/// A fresh temporary folder and the path `name` inside it.
pub(crate) fn tmp(name: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join(name);
    (dir, p)
}

/// A demo's dataset key: its columns and row-major values.
pub(crate) fn read(ds: &Dataset, demo: &str, key: &str) -> (usize, Vec<f32>) {
    let m = ds.read_key(demo, key).expect(key);
    (m.cols, m.data)
}

#[test]
fn virtual_operator_solves_lift_and_pick_place_through_the_bridge() {
    for (task, min) in [("lift", 24), ("pick-place", 21)] {
        let s = session(&format!("vo-{task}"));
        let r = json(&[
            "teleop",
            "--task",
            task,
            "--episodes",
            "30",
            "--seed",
            "0",
            "--fast",
            "--session",
            &s,
            "--json",
        ]);
        let successes = r["successes"].as_u64().expect("successes");
        assert_eq!(r["episodes"], 30, "{r}");
        assert!(
            successes >= min,
            "{task}: {successes}/30 through the bridge"
        );
        assert_eq!(r["frames_dropped"]["malformed"], 0);
        assert!(r["latency"]["frame_received_to_command_published"]["count"].as_u64() > Some(1000));
    }
}

#[test]
fn fast_sessions_are_deterministic_and_record_tracking() {
    let (_d, out) = tmp("a.h5");
    let (_e, out2) = tmp("b.h5");
    for (o, s) in [(&out, session("det-a")), (&out2, session("det-b"))] {
        json(&[
            "teleop",
            "--task",
            "lift",
            "--episodes",
            "2",
            "--seed",
            "5",
            "--fast",
            "--session",
            &s,
            "--json",
            "--out",
            o.to_str().expect("path"),
        ]);
    }
    let (a, b) = (
        Dataset::open(&out).expect("a"),
        Dataset::open(&out2).expect("b"),
    );
    assert_eq!(a.demos().len(), 2);
    for (da, db) in a.demos().iter().zip(b.demos()) {
        assert_eq!(read(&a, &da.name, "actions"), read(&b, &db.name, "actions"));
        let (cols, tr) = read(&a, &da.name, "tracking");
        assert_eq!(cols, dexbridge_bridge::shm::payload::HAND_ROW_LEN);
        assert_eq!(tr.len() / cols, da.num_samples as usize);
        assert_eq!(
            a.read_u8(&da.name, "safety_hold").expect("flags").len(),
            da.num_samples as usize
        );
        assert_eq!(da.meta.operator, "virtual-operator");
    }
}

#[test]
fn jsonl_closing_hand_raises_every_flexion_target_and_moves_the_tool_where_ik_says() {
    let (dir, out) = tmp("close.h5");
    let jsonl = dir.path().join("close.jsonl");
    write_closing(&jsonl);
    let r = json(&[
        "teleop",
        "--task",
        "lift",
        "--source",
        &format!("jsonl:{}", jsonl.display()),
        "--fast",
        "--session",
        &session("close"),
        "--json",
        "--out",
        out.to_str().expect("path"),
    ]);
    assert_eq!(r["frames_accepted"], 270, "{r}");
    assert_eq!(r["ended_early"], "the source ended");
    let ds = Dataset::open(&out).expect("dataset");
    let demo = &ds.demos()[0].name;
    let (cols, applied) = read(&ds, demo, "next_obs/prev_action");
    assert_eq!(cols, 21);
    let n = applied.len() / cols;
    let flexion = [
        "thumb_cmc1_joint",
        "thumb_mcp_joint",
        "thumb_ip_joint",
        "index_mcp_joint",
        "index_pip_joint",
        "middle_mcp_joint",
        "middle_pip_joint",
        "ring_mcp_joint",
        "ring_pip_joint",
        "little_mcp_joint",
        "little_pip_joint",
    ];
    crate::common::assert_joints_close(&applied, cols, &flexion);
    // The wrist moved D; the tool (simulated, at the end) moved D too.
    let (c, eef) = read(&ds, demo, "obs/eef_pose");
    let start = Vector3::new(eef[0], eef[1], eef[2]);
    let end = Vector3::new(eef[(n - 1) * c], eef[(n - 1) * c + 1], eef[(n - 1) * c + 2]);
    let err = (end - start - Vector3::from(D)).norm();
    assert!(
        err < 0.01,
        "tool moved {:?}, the wrist {D:?}: off by {err} m",
        end - start
    );
}

#[test]
fn bad_frames_of_every_kind_are_counted_and_the_session_goes_on() {
    let (dir, _) = tmp("x");
    let jsonl = dir.path().join("bad.jsonl");
    let good = closing_hand_lines();
    let mut lines: Vec<String> = Vec::new();
    let bad = |i: usize, f: &dyn Fn(&mut Value)| {
        let mut v = good[i].clone();
        f(&mut v);
        v.to_string()
    };
    let set = |v: &mut Value, joint: &str, k: usize, x: f64| v["rightHand"][joint][k] = x.into();
    let bad_lines = [
        "this is not json".to_string(),
        bad(40, &|v| {
            v["rightHand"]
                .as_object_mut()
                .expect("hand")
                .remove("thumbTip");
        }),
        bad(41, &|v| {
            let h = v["rightHand"].as_object_mut().expect("hand");
            let m = h.remove("indexFingerTip").expect("joint");
            h.insert("indexTip".into(), m);
        }),
        bad(42, &|v| set(v, "wrist", 12, 1e39)),
        bad(43, &|v| set(v, "wrist", 0, 3.0)),
        bad(44, &|v| set(v, "wrist", 12, 1000.0)),
        bad(45, &|v| set(v, "wrist", 12, 0.3 + 0.6)),
    ];
    for (i, g) in good.iter().enumerate() {
        lines.push(g.to_string());
        if i == 40 {
            lines.extend(bad_lines.iter().cloned());
        }
        if i == 60 {
            lines.push(g.to_string()); // duplicate
            let mut old = good[10].clone();
            old["seq"] = 999.into();
            lines.push(old.to_string()); // out of order (older capture time)
        }
    }
    write_jsonl(&jsonl, &lines);
    let r = json(&[
        "teleop",
        "--task",
        "lift",
        "--source",
        &format!("jsonl:{}", jsonl.display()),
        "--fast",
        "--session",
        &session("bad"),
        "--json",
    ]);
    let d = &r["frames_dropped"];
    for (kind, n) in [
        ("malformed", 1),
        ("joint_set", 2),
        ("non_finite", 1),
        ("not_rotation", 1),
        ("absurd_position", 1),
        ("wrist_jump", 1),
        ("duplicate", 1),
        ("out_of_order", 1),
    ] {
        assert_eq!(d[kind], n, "{kind}: {d}");
    }
    assert_eq!(r["frames_accepted"], 270);
    assert_eq!(r["episodes"], 1);
}

#[test]
fn a_tracking_stall_holds_the_robot_and_recovery_is_rate_limited() {
    let (dir, out) = tmp("stall.h5");
    let jsonl = dir.path().join("stall.jsonl");
    // Still for 0.5 s, then the wrist moves 8 cm over 0.5 s while tracking
    // is lost (no frames for 1 s), then tracking returns at the new pose.
    let mut lines = Vec::new();
    for i in 0..360u64 {
        let t = i as f64 / 90.0;
        if (0.6..1.6).contains(&t) {
            continue;
        }
        let d = Vector3::new(0.0, 0.08, 0.0) * smooth((t - 0.7) / 0.5);
        lines.push(frame_to_value(&hand_frame(i + 1, t, 0.0, d)).to_string());
    }
    write_jsonl(&jsonl, &lines);
    let r = json(&[
        "teleop",
        "--task",
        "lift",
        "--source",
        &format!("jsonl:{}", jsonl.display()),
        "--fast",
        "--session",
        &session("stall"),
        "--json",
        "--out",
        out.to_str().expect("path"),
    ]);
    assert!(r["hold_steps"].as_u64() > Some(80), "{r}");
    assert!(r["recovering_steps"].as_u64() > Some(5), "{r}");
    let ds = Dataset::open(&out).expect("dataset");
    let demo = &ds.demos()[0].name;
    let hold = ds.read_u8(demo, "safety_hold").expect("hold");
    let recovering = ds.read_u8(demo, "safety_recovering").expect("recovering");
    let (cols, applied) = read(&ds, demo, "next_obs/prev_action");
    // The stall starts at 0.6 s; 100 ms later (plus a step) the robot holds.
    let first_hold_after_calibration = (30..hold.len()).find(|&i| hold[i] == 1).expect("a hold");
    assert!(
        (65..=73).contains(&first_hold_after_calibration),
        "hold began at step {first_hold_after_calibration}"
    );
    for i in first_hold_after_calibration + 1..hold.len() {
        let step: Vec<f32> = (0..6)
            .map(|j| (applied[i * cols + j] - applied[(i - 1) * cols + j]).abs())
            .collect();
        if hold[i] == 1 {
            assert!(
                step.iter().all(|&s| s == 0.0),
                "moved while holding at step {i}"
            );
        }
        if recovering[i] == 1 {
            assert!(
                step.iter().all(|&s| s <= 0.5 * 0.01 + 1e-5),
                "jumped while recovering at step {i}: {step:?}"
            );
        }
    }
}

/// A `--fast --json` node of a two-episode lift session `s`.
fn node(stage: &str, s: &str, extra: &[&str]) -> Command {
    let flags: Vec<&str> = ["--fast", "--json"]
        .into_iter()
        .chain(extra.iter().copied())
        .collect();
    crate::common::lift_node(stage, s, 2, &flags, true)
}

#[test]
fn separate_processes_run_a_session_over_iceoryx2_and_a_killed_node_is_cleaned_up() {
    let s = session("procs");
    // A node killed mid-session leaves its shared-memory resources behind.
    let mut dead = node("retarget", &s, &[]).spawn().expect("spawn");
    std::thread::sleep(Duration::from_millis(500));
    dead.kill().expect("kill");
    dead.wait().expect("wait");

    let (_d, out) = tmp("procs.h5");
    let out_s = out.to_str().expect("path").to_string();
    let children: Vec<_> = [
        ("recorder", vec!["--out", out_s.as_str()]),
        ("retarget", vec![]),
        ("source", vec![]),
        ("sim", vec![]),
    ]
    .into_iter()
    .map(|(stage, extra)| (stage, node(stage, &s, &extra).spawn().expect("spawn")))
    .collect();
    let mut reports = std::collections::HashMap::new();
    for (stage, child) in children {
        let o = child.wait_with_output().expect("wait");
        assert!(
            o.status.success(),
            "{stage}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let v: Value = serde_json::from_slice(&o.stdout).expect("json");
        reports.insert(stage, v);
    }
    assert_eq!(
        reports["sim"]["report"]["episodes"], 2,
        "{:?}",
        reports["sim"]
    );
    assert_eq!(
        reports["recorder"]["report"]["episodes"]
            .as_array()
            .map(|a| a.len()),
        Some(2)
    );
    assert!(reports["retarget"]["latency"]["hop.frames"]["count"].as_u64() > Some(300));
    let ds = Dataset::open(&out).expect("dataset");
    assert_eq!(ds.demos().len(), 2);
    assert!(reports["retarget"]["report"]["commands"].as_u64() > Some(300));
}

#[test]
fn a_real_time_session_keeps_100_hz_and_reports_its_jitter() {
    let t0 = Instant::now();
    let r = json(&[
        "teleop",
        "--task",
        "lift",
        "--episodes",
        "1",
        "--session",
        &session("rt"),
        "--json",
    ]);
    let wall = t0.elapsed().as_secs_f64();
    let steps = r["steps"].as_f64().expect("steps");
    let jitter = &r["latency"]["loop.jitter"];
    assert_eq!(jitter["count"].as_f64(), Some(steps), "{r}");
    assert!(jitter["p99_us"].as_f64().is_some());
    // Absolute deadlines: the steps took their 10 ms each, no more, no less.
    assert!(wall > steps * 0.01 * 0.99, "{steps} steps in {wall} s");
    assert!(wall < steps * 0.01 + 5.0, "{steps} steps in {wall} s");
}

/// A live `teleop --json` lift session of `episodes` named `name`, with
/// the `extra` arguments and then `path`, its output piped.
fn live_lift(episodes: &str, name: &str, extra: &[&str], path: &Path) -> std::process::Child {
    bin()
        .args(["teleop", "--task", "lift", "--episodes", episodes])
        .args(["--session", &session(name), "--json"])
        .args(extra)
        .arg(path)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn")
}

/// Sends `sig` to the child process.
fn signal(child: &std::process::Child, sig: libc::c_int) {
    // SAFETY: signalling our own child process.
    unsafe {
        libc::kill(child.id() as i32, sig);
    }
}

/// The child's JSON report, once it exited successfully.
fn finish(child: std::process::Child) -> Value {
    let o = child.wait_with_output().expect("wait");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).expect("json")
}

#[test]
fn a_stalled_session_flags_each_late_step_as_an_overrun() {
    let (_d, log) = tmp("stall.mcap");
    let child = live_lift("2", "overrun", &["--no-view", "--mcap"], &log);
    std::thread::sleep(Duration::from_millis(1500));
    signal(&child, libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(200));
    signal(&child, libc::SIGCONT);
    let r = finish(child);
    let overruns = r["overruns"].as_u64().expect("overruns");
    assert!(overruns >= 1, "a 200 ms stall overran no step: {r}");
    // The log's steps carry the flag, one per overrun the report counts.
    let bytes = std::fs::read(&log).expect("the log");
    let mut flagged = 0;
    for m in mcap::MessageStream::new(&bytes).expect("an MCAP file") {
        let m = m.expect("a message");
        if m.channel.topic == dexbridge_bridge::channels::SIM_STATE_TOPIC {
            let s: Value = serde_json::from_slice(&m.data).expect("JSON");
            let flags = s["flags"].as_array().expect("flags");
            flagged += u64::from(flags.iter().any(|f| f == "overrun"));
        }
    }
    assert_eq!(flagged, overruns, "{r}");
}

#[test]
fn ctrl_c_ends_the_session_cleanly_and_keeps_only_whole_episodes() {
    let (_d, out) = tmp("int.h5");
    let child = live_lift("50", "int", &["--out"], &out);
    std::thread::sleep(Duration::from_millis(6500));
    signal(&child, libc::SIGINT);
    let r = finish(child);
    assert_eq!(r["ended_early"], "interrupted");
    let n = r["episodes"].as_u64().expect("episodes");
    assert!(n >= 1, "{r}");
    let ds = Dataset::open(&out).expect("dataset");
    assert_eq!(ds.demos().len() as u64, n);
    for d in ds.demos() {
        let dones = ds.read_u8(&d.name, "dones").expect("dones");
        assert_eq!(dones.last(), Some(&1), "{} is not a whole episode", d.name);
    }
}

#[test]
fn an_mcap_session_log_replays_into_the_same_episode() {
    let (dir, a) = tmp("a.h5");
    let (b, log) = (dir.path().join("b.h5"), dir.path().join("s.mcap"));
    let first = json(&[
        "teleop",
        "--task",
        "pick-place",
        "--episodes",
        "1",
        "--seed",
        "4",
        "--fast",
        "--session",
        &session("mcap-a"),
        "--json",
        "--out",
        a.to_str().expect("path"),
        "--mcap",
        log.to_str().expect("path"),
    ]);
    let again = json(&[
        "teleop",
        "--task",
        "pick-place",
        "--episodes",
        "1",
        "--seed",
        "4",
        "--fast",
        "--session",
        &session("mcap-b"),
        "--json",
        "--source",
        &format!("mcap:{}", log.display()),
        "--out",
        b.to_str().expect("path"),
    ]);
    assert_eq!(first["successes"], 1, "{first}");
    assert_eq!(again["successes"], 1, "{again}");
    let (da, db) = (Dataset::open(&a).expect("a"), Dataset::open(&b).expect("b"));
    let (na, nb) = (&da.demos()[0].name, &db.demos()[0].name);
    assert_eq!(
        read(&da, na, "actions"),
        read(&db, nb, "actions"),
        "the replay retargeted differently"
    );
    // An existing log is never overwritten.
    let e = crate::common::fails_one_line(&[
        "teleop",
        "--task",
        "lift",
        "--fast",
        "--session",
        &session("mcap-c"),
        "--mcap",
        log.to_str().expect("path"),
    ]);
    assert!(e.contains("exists"), "{e}");
}

#[test]
fn frames_published_from_python_over_zenoh_are_retargeted_and_recorded() {
    let Some(py) = crate::common::python_with("zenoh") else {
        return;
    };
    let (dir, out) = tmp("zenoh.h5");
    let jsonl = dir.path().join("close.jsonl");
    write_closing(&jsonl);
    let port = crate::common::free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let conf = dir.path().join("bridge.json5");
    std::fs::write(
        &conf,
        format!("{{ mode: \"peer\", listen: {{ endpoints: [\"{endpoint}\"] }}, scouting: {{ multicast: {{ enabled: false }} }} }}"),
    )
    .expect("config");
    let bridge = bin()
        .args([
            "teleop",
            "--task",
            "lift",
            "--episodes",
            "1",
            "--session",
            &session("zenoh"),
            "--json",
            "--source",
            "zenoh",
        ])
        .arg("--zenoh-config")
        .arg(&conf)
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn teleop");
    let forwarder = Command::new(&py)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("bridge/python/avp_forward.py"))
        .arg("--from-jsonl")
        .arg(&jsonl)
        .args(["--connect", &endpoint])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn avp_forward.py");
    let f = forwarder.wait_with_output().expect("forwarder");
    assert!(
        f.status.success(),
        "avp_forward.py: {}",
        String::from_utf8_lossy(&f.stderr)
    );
    let o = bridge.wait_with_output().expect("teleop");
    assert!(
        o.status.success(),
        "teleop: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let r: Value = serde_json::from_slice(&o.stdout).expect("json");
    assert!(r["frames_accepted"].as_u64() > Some(200), "{r}");
    let ds = Dataset::open(&out).expect("dataset");
    let demo = &ds.demos()[0].name;
    let (cols, applied) = read(&ds, demo, "next_obs/prev_action");
    let n = applied.len() / cols;
    let j = dexbridge_robot::joints::action_index("index_mcp_joint").expect("joint");
    assert!(
        applied[(n - 1) * cols + j] - applied[j] > 0.5,
        "the hand did not close"
    );
    assert!(ds.has_key(demo, "tracking"));
}

#[test]
fn a_recalibration_request_recalibrates_once_and_the_task_still_succeeds() {
    use dexbridge::teleop::{session::run_session, SessionControl};
    use std::sync::atomic::Ordering;
    let cfg = crate::common::lift_session("recal", 2);
    let control = SessionControl::default();
    // Asked before the session starts: taken on the first live frame after
    // the first calibration, then never again.
    control.recalibrate.store(true, Ordering::Relaxed);
    let r = run_session(&cfg, &control).expect("session");
    assert_eq!(r.calibrations, 3, "2 episodes + 1 re-calibration");
    assert!(!control.recalibrate.load(Ordering::Relaxed));
    assert_eq!(r.successes, 2);
}

#[test]
fn an_episode_whose_physics_diverges_is_recorded_as_a_failure_and_the_session_goes_on() {
    use dexbridge::teleop::{session::run_session, SessionControl};
    let (_d, out) = tmp("diverged.h5");
    let mut cfg = crate::common::lift_session("diverged", 2);
    // Any joint moving faster than 1 mrad/s counts as diverged: the first
    // motion of each episode ends it.
    cfg.spec.max_joint_speed = 1e-3;
    cfg.out = Some(out.clone());
    let r = run_session(&cfg, &SessionControl::default()).expect("session");
    assert_eq!(
        (r.episodes, r.successes, r.diverged),
        (2, 0, 2),
        "{}",
        r.text()
    );
    assert!(r.ended_early.is_none(), "{:?}", r.ended_early);
    assert!(r.text().contains("physics diverged in 2 episodes"));
    let ds = Dataset::open(&out).expect("dataset");
    assert_eq!(ds.demos().len(), 2);
    for d in ds.demos() {
        assert!(!d.meta.success);
        assert!(
            d.meta.tags.iter().any(|t| t == "failure:diverged"),
            "{:?}",
            d.meta.tags
        );
        assert!(d.num_samples >= 1);
    }
}

/// Records one lift episode of the virtual operator (`--fast`) with `flags`.
fn record_one_lift(tag: &str, seed: &str, flags: &[&str]) -> (tempfile::TempDir, PathBuf) {
    let (d, out) = tmp("one.h5");
    let s = session(tag);
    let path = out.to_str().expect("path");
    let mut args = vec![
        "teleop",
        "--task",
        "lift",
        "--episodes",
        "1",
        "--seed",
        seed,
        "--fast",
        "--session",
        &s,
        "--json",
        "--out",
        path,
    ];
    args.extend_from_slice(flags);
    json(&args);
    (d, out)
}

#[test]
fn dart_noise_executes_perturbed_targets_and_records_the_clean_command() {
    // Without noise the recorded target is the one executed (the next
    // observation's prev_action); with it they differ, the episode is tagged.
    let mut gaps = Vec::new();
    for noise in ["0", "0.02"] {
        let (_d, out) = record_one_lift(&format!("dart-{noise}"), "5", &["--action-noise", noise]);
        let ds = Dataset::open(&out).expect("dataset");
        let demo = &ds.demos()[0];
        let (_, label) = read(&ds, &demo.name, "actions_raw");
        let (_, executed) = read(&ds, &demo.name, "next_obs/prev_action");
        let gap = label
            .iter()
            .zip(&executed)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        let tagged = demo
            .meta
            .tags
            .iter()
            .any(|t| t.starts_with("action_noise:"));
        assert_eq!(tagged, noise != "0", "{:?}", demo.meta.tags);
        gaps.push(gap);
        // BC leaves out the steps the safety gate held (before calibration).
        let held = ds
            .read_u8(&demo.name, "safety_hold")
            .expect("flags")
            .iter()
            .filter(|&&h| h != 0)
            .count();
        assert!(held > 0, "the robot holds until the wrist is calibrated");
        let steps = demo.num_samples as usize;
        drop(ds);
        dexbridge_datasets::curation::filter(&out, "all", &Default::default()).expect("filter");
        let demos = dexbridge::train::demos::load_hdf5(
            &out,
            &dexbridge::train::bc_obs_keys(),
            "all",
            "",
            0.0,
        )
        .expect("demos");
        assert_eq!(demos.train.len(), steps - held);
    }
    assert!(
        gaps[0] < 1e-6,
        "clean session: label and executed differ by {}",
        gaps[0]
    );
    assert!(
        gaps[1] > 5e-3,
        "noisy session: label and executed differ by only {}",
        gaps[1]
    );
}

#[test]
fn the_first_order_hold_removes_the_tick_that_repeats_between_90_hz_frames() {
    // While the arm moves, a zero-order hold repeats the command on one
    // 100 Hz tick in ten; the first-order hold extrapolates that tick.
    let mut repeats = Vec::new();
    for hold in ["zero", "linear"] {
        let (_d, out) = record_one_lift(&format!("hold-{hold}"), "3", &["--command-hold", hold]);
        let ds = Dataset::open(&out).expect("dataset");
        let demo = &ds.demos()[0];
        let (dim, a) = read(&ds, &demo.name, "actions_raw");
        let rows: Vec<&[f32]> = a.chunks(dim).collect();
        let moved = |t: usize| rows[t][..6].iter().zip(rows[t - 1]).any(|(x, y)| x != y);
        // Ticks inside motion (both neighbours moved) on which nothing moved.
        let (mut inside, mut repeated) = (0, 0);
        for t in 2..rows.len() - 1 {
            if moved(t - 1) && moved(t + 1) {
                inside += 1;
                repeated += usize::from(!moved(t));
            }
        }
        assert!(inside > 100, "{hold}: only {inside} moving ticks");
        repeats.push(repeated as f64 / inside as f64);
        if hold == "linear" {
            // The operator's hand moves continuously, so in fast motion a
            // tick's increment is close to its neighbours' (no 10 ms jumps).
            let inc = |t: usize| {
                rows[t][..6]
                    .iter()
                    .zip(rows[t - 1])
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0f32, f32::max)
            };
            let mut fast = 0;
            for t in 2..rows.len() - 1 {
                let around = 0.5 * (inc(t - 1) + inc(t + 1));
                if inc(t - 1) > 2e-3 && inc(t + 1) > 2e-3 {
                    fast += 1;
                    let r = inc(t) / around;
                    assert!((0.5..1.5).contains(&r), "tick {t}: {} vs {around}", inc(t));
                }
            }
            assert!(fast > 50, "only {fast} fast ticks");
        }
    }
    assert!(repeats[0] > 0.05, "zero-order hold repeats: {repeats:?}");
    assert!(repeats[1] < 0.005, "first-order hold repeats: {repeats:?}");
}
