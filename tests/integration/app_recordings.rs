//! The Tracking Streamer app's own recordings end to end: a `tracking.jsonl`
//! written field for field as the app's recorder writes it (no `seq`,
//! joints named without "Finger", `systemTime` and `video*` keys, Swift's
//! sorted keys and short floats) replays through
//! `dexbridge teleop --source jsonl:PATH --fast` with no frame dropped, and
//! the robot's fingers close as the recorded hand closes: with both hands
//! and forearms tracked, and with a `null` left hand and no forearm joints.

#[path = "../../bridge/tests/integration/support/app_recording.rs"]
mod app_recording;

use std::io::Write;
use std::path::Path;

use crate::common::json;
use app_recording::{app_line, AppFrame, AppHand, Missing};
use dexbridge_bridge::retarget::HandSkeleton;
use dexbridge_bridge::tracking::Side;
use dexbridge_datasets::Dataset;
use nalgebra::{Matrix4, Vector3};

/// Frames in the recording: still 0.5 s, closing over 1.5 s, closed 1 s, at
/// the app's 90 Hz.
const FRAMES: usize = 270;

fn smooth(x: f64) -> f32 {
    let s = x.clamp(0.0, 1.0);
    (s * s * (3.0 - 2.0 * s)) as f32
}

/// A hand at closure `c` (0 open, 1 a fist), its wrist at `at` (native
/// Y-up world, m), with the forearm joints if `forearm`.
fn app_hand(side: Side, c: f32, at: Vector3<f32>, forearm: bool) -> AppHand {
    let a = crate::common::closing_hand_angles(c);
    let local = |z: f32| Matrix4::new_translation(&Vector3::new(0.0, 0.0, z));
    AppHand {
        wrist: Matrix4::new_translation(&at),
        fingers: HandSkeleton::default().joints(&a, side),
        forearm_wrist: forearm.then(|| local(0.02)),
        forearm_arm: forearm.then(|| local(0.25)),
    }
}

/// The recording: the right hand closes; the left hand is held still (as
/// the app records an idle hand) or not there.
fn recording(left: bool, forearm: bool) -> Vec<AppFrame> {
    (0..FRAMES)
        .map(|i| {
            let t = i as f64 / 90.0;
            // A real hand is never perfectly still (a bit-identical pose
            // counts as frozen): 0.3 mm of tremor.
            let tremor = 0.0003 * (std::f64::consts::TAU * 9.0 * t).sin() as f32;
            let mut head = Matrix4::identity();
            head[(1, 3)] = 1.6 + 0.001 * (t as f32).sin();
            AppFrame {
                timestamp: t,
                system_time: 1_765_962_000.25 + t,
                head,
                left: left.then(|| {
                    app_hand(
                        Side::Left,
                        0.0,
                        Vector3::new(-0.3 - tremor, 1.1, -0.2),
                        forearm,
                    )
                }),
                right: Some(app_hand(
                    Side::Right,
                    smooth((t - 0.5) / 1.5),
                    Vector3::new(0.3 + tremor, 1.1, -0.2),
                    forearm,
                )),
                video_frame_index: i as i64,
                video_width: 1920,
                video_height: 1080,
            }
        })
        .collect()
}

fn write(path: &Path, frames: &[AppFrame], missing: Missing) {
    let mut f = std::fs::File::create(path).expect("create tracking.jsonl");
    for fr in frames {
        writeln!(f, "{}", app_line(fr, missing)).expect("write a line");
    }
}

/// Replays `frames` and checks every frame is accepted and every flexion
/// target rises as the recorded hand closes.
fn replays_and_closes(name: &str, frames: &[AppFrame], missing: Missing) {
    let dir = tempfile::tempdir().expect("tempdir");
    let jsonl = dir.path().join("tracking.jsonl");
    let out = dir.path().join("app.h5");
    write(&jsonl, frames, missing);
    let r = json(&[
        "teleop",
        "--task",
        "lift",
        "--source",
        &format!("jsonl:{}", jsonl.display()),
        "--fast",
        "--session",
        &format!("test-app-{name}-{}", std::process::id()),
        "--json",
        "--out",
        out.to_str().expect("path"),
    ]);
    assert_eq!(r["frames_accepted"], FRAMES, "{r}");
    let dropped = &r["frames_dropped"];
    let total: u64 = dropped
        .as_object()
        .expect("drop counts")
        .values()
        .map(|v| v.as_u64().expect("count"))
        .sum();
    assert_eq!(total, 0, "{dropped}");
    let ds = Dataset::open(&out).expect("dataset");
    let demo = &ds.demos()[0].name;
    let m = ds.read_key(demo, "next_obs/prev_action").expect("actions");
    let (cols, applied) = (m.cols, m.data);
    let n = applied.len() / cols;
    assert!(n > 100, "{n} steps");
    crate::common::assert_joints_close(
        &applied,
        cols,
        &[
            "thumb_mcp_joint",
            "index_mcp_joint",
            "index_pip_joint",
            "middle_mcp_joint",
            "ring_pip_joint",
            "little_mcp_joint",
        ],
    );
}

#[test]
fn an_app_recording_with_both_hands_and_forearms_closes_the_robot_hand() {
    replays_and_closes("both", &recording(true, true), Missing::Omitted);
}

#[test]
fn an_app_recording_with_a_null_left_hand_and_no_forearms_closes_the_robot_hand() {
    replays_and_closes("null-left", &recording(false, false), Missing::Null);
}
