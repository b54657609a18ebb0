//! A writer of recordings in the Tracking Streamer app's own format
//! (`tracking.jsonl` of Improbable-AI/VisionProTeleop, written by
//! `Tracking Streamer/RecordingManager.swift`), field for field as the app
//! writes them, for the tests that replay such files.
//!
//! The app encodes one `RecordedFrame` per line with Swift's `JSONEncoder`
//! (`outputFormatting = .sortedKeys`): keys in sorted order, `Optional`
//! properties that are `nil` left out (synthesised `encodeIfPresent`),
//! `Float`s in their shortest form (`1`, not `1.0`). `RecordedFrame` is
//! `timestamp` (s since the recording started), `systemTime` (Unix s),
//! `headMatrix`, `leftHand` / `rightHand` (`HandJointData?`),
//! `videoFrameIndex`, `videoWidth`, `videoHeight`. `HandJointData` names the
//! joints without "Finger" and has the optional `forearmWrist`,
//! `forearmArm`, each left out while not tracked. Matrices are
//! `simd_float4x4` flattened column by column. The names below are written
//! out from the Swift struct, not taken from the bridge's table, so a wrong
//! table fails the tests.
#![allow(dead_code)] // each test crate uses its own subset

use nalgebra::Matrix4;

/// `HandJointData`'s 24 finger joint keys, in the ARKit joint order 1-24.
pub const APP_FINGER_KEYS: [&str; 24] = [
    "thumbKnuckle",
    "thumbIntermediateBase",
    "thumbIntermediateTip",
    "thumbTip",
    "indexMetacarpal",
    "indexKnuckle",
    "indexIntermediateBase",
    "indexIntermediateTip",
    "indexTip",
    "middleMetacarpal",
    "middleKnuckle",
    "middleIntermediateBase",
    "middleIntermediateTip",
    "middleTip",
    "ringMetacarpal",
    "ringKnuckle",
    "ringIntermediateBase",
    "ringIntermediateTip",
    "ringTip",
    "littleMetacarpal",
    "littleKnuckle",
    "littleIntermediateBase",
    "littleIntermediateTip",
    "littleTip",
];

/// One `HandJointData`.
#[derive(Debug, Clone)]
pub struct AppHand {
    /// `wrist`: the world wrist pose (`originFromAnchorTransform`).
    pub wrist: Matrix4<f32>,
    /// The 24 finger joints, wrist-local (`anchorFromJointTransform`), in
    /// [`APP_FINGER_KEYS`] order.
    pub fingers: [Matrix4<f32>; 24],
    /// `forearmWrist`, `nil` (left out) when not tracked.
    pub forearm_wrist: Option<Matrix4<f32>>,
    /// `forearmArm`, `nil` (left out) when not tracked.
    pub forearm_arm: Option<Matrix4<f32>>,
}

/// How a hand that is not there is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Missing {
    /// Left out, as the app's `JSONEncoder` does with `nil`.
    Omitted,
    /// Written as `null` (other encoders of the same struct).
    Null,
}

/// One `RecordedFrame`.
#[derive(Debug, Clone)]
pub struct AppFrame {
    /// `timestamp`: seconds since the recording started.
    pub timestamp: f64,
    /// `systemTime`: Unix seconds.
    pub system_time: f64,
    /// `headMatrix`.
    pub head: Matrix4<f32>,
    /// `leftHand`.
    pub left: Option<AppHand>,
    /// `rightHand`.
    pub right: Option<AppHand>,
    /// `videoFrameIndex` (-1 without video).
    pub video_frame_index: i64,
    /// `videoWidth`.
    pub video_width: i64,
    /// `videoHeight`.
    pub video_height: i64,
}

/// A Swift `Float` as `JSONEncoder` writes it: shortest round-trip form,
/// integral values without a fraction.
fn float(x: f32) -> String {
    format!("{x}")
}

/// `matrixToArray`: columns 0..3, each x, y, z, w.
fn matrix(m: &Matrix4<f32>) -> String {
    let items: Vec<String> = m.as_slice().iter().map(|&x| float(x)).collect();
    format!("[{}]", items.join(","))
}

fn hand(h: &AppHand) -> String {
    let mut entries: Vec<(&str, String)> = vec![("wrist", matrix(&h.wrist))];
    for (k, m) in APP_FINGER_KEYS.iter().zip(&h.fingers) {
        entries.push((k, matrix(m)));
    }
    if let Some(m) = &h.forearm_wrist {
        entries.push(("forearmWrist", matrix(m)));
    }
    if let Some(m) = &h.forearm_arm {
        entries.push(("forearmArm", matrix(m)));
    }
    object(entries)
}

/// A JSON object with sorted keys, as `.sortedKeys` writes it.
fn object(mut entries: Vec<(&str, String)>) -> String {
    entries.sort_by_key(|e| e.0);
    let items: Vec<String> = entries
        .iter()
        .map(|(k, v)| format!("\"{k}\":{v}"))
        .collect();
    format!("{{{}}}", items.join(","))
}

/// The line the app writes for `f` (no newline).
pub fn app_line(f: &AppFrame, missing: Missing) -> String {
    let mut entries: Vec<(&str, String)> = vec![
        ("timestamp", format!("{}", f.timestamp)),
        ("systemTime", format!("{}", f.system_time)),
        ("headMatrix", matrix(&f.head)),
        ("videoFrameIndex", f.video_frame_index.to_string()),
        ("videoWidth", f.video_width.to_string()),
        ("videoHeight", f.video_height.to_string()),
    ];
    for (key, h) in [("leftHand", &f.left), ("rightHand", &f.right)] {
        match (h, missing) {
            (Some(h), _) => entries.push((key, hand(h))),
            (None, Missing::Null) => entries.push((key, "null".into())),
            (None, Missing::Omitted) => {}
        }
    }
    object(entries)
}
