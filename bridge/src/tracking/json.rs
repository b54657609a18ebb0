//! The JSON frame object: the Vision Pro recording line and the zenoh payload.
//!
//! ```json
//! {"timestamp": 12.345, "seq": 7,
//!  "headMatrix": [16 numbers],
//!  "leftHand":  {"wrist": [16 numbers], "thumbKnuckle": [16 numbers], ...},
//!  "rightHand": null}
//! ```
//!
//! - `timestamp`: capture time in seconds (required, a number).
//! - `seq`: optional non-negative integer; when absent the caller's fallback
//!   (for recordings, the line number) is used. Readers of the plain
//!   recording format ignore it.
//! - `headMatrix`: the head pose, world frame, 16 numbers **column-major**
//!   (`m[0..4]` is the first column), Y-up, metres.
//! - `leftHand` / `rightHand`: absent or `null` when the hand is not
//!   tracked; otherwise an object of joint name to 16 column-major numbers
//!   with exactly the 25 names of [`JOINT_NAMES`], or those and the two
//!   [`FOREARM_JOINT_NAMES`]. `wrist` is the **world** wrist pose; every
//!   other joint is wrist-local.
//! - The Tracking Streamer app's own recordings (`tracking.jsonl`, written
//!   by its `RecordingManager`) name the joints [`APP_JOINT_NAMES`] (no
//!   "Finger") and leave out each forearm joint while it is not tracked. A
//!   hand with any ARKit-only name is read with [`JOINT_NAMES`] (both
//!   forearm joints or neither), otherwise with [`APP_JOINT_NAMES`], where a
//!   forearm counts only when both joints are present with a non-zero
//!   translation (else the hand has none). The two sets do not mix in one
//!   hand. The app's `systemTime` and `video*` keys are ignored; its
//!   `timestamp` (seconds since the recording started) is the capture time.
//!
//! Other top-level keys are ignored. Text over
//! [`MAX_FRAME_BYTES`](super::MAX_FRAME_BYTES) is rejected before parsing. Numbers are read as `f64` and narrowed
//! to `f32`; values that overflow become infinite and are caught by the
//! validator, not here. The writer emits joints in table order and the
//! shortest `f32` text, so parse(write(frame)) is exact.

use nalgebra::Matrix4;
use serde::ser::{SerializeMap, SerializeStruct};
use serde::{Serialize, Serializer};
use serde_json::{Map, Value};

use super::error::FrameError;
use super::frame::{
    app_joint_index, forearm_joint_index, joint_index, Hand, Side, TrackingFrame, APP_JOINT_NAMES,
    FOREARM_JOINT_COUNT, FOREARM_JOINT_NAMES, HAND_JOINT_COUNT, JOINT_NAMES,
};
use super::MAX_FRAME_BYTES;

/// Parse one JSON frame object; `fallback_seq` is used when it has no `seq`.
/// Text longer than [`MAX_FRAME_BYTES`] is rejected unparsed
/// ([`FrameError::Oversized`]).
pub fn parse_frame(text: &str, fallback_seq: u64) -> Result<TrackingFrame, FrameError> {
    if text.len() > MAX_FRAME_BYTES {
        return Err(FrameError::Oversized {
            bytes: text.len(),
            limit: MAX_FRAME_BYTES,
        });
    }
    let value: Value = serde_json::from_str(text).map_err(|e| FrameError::Json(e.to_string()))?;
    frame_from_value(&value, fallback_seq)
}

/// Build a frame from an already parsed JSON value.
pub fn frame_from_value(value: &Value, fallback_seq: u64) -> Result<TrackingFrame, FrameError> {
    let obj = value.as_object().ok_or_else(|| FrameError::Shape {
        field: "frame".into(),
        message: format!("expected an object, got {}", type_name(value)),
    })?;
    let capture_time_s = match obj.get("timestamp") {
        None | Some(Value::Null) => return Err(FrameError::MissingField("timestamp")),
        Some(v) => v.as_f64().ok_or_else(|| FrameError::Shape {
            field: "timestamp".into(),
            message: format!("expected a number, got {}", type_name(v)),
        })?,
    };
    let seq = match obj.get("seq") {
        None | Some(Value::Null) => fallback_seq,
        Some(v) => v.as_u64().ok_or_else(|| FrameError::Shape {
            field: "seq".into(),
            message: "expected a non-negative integer".into(),
        })?,
    };
    let head = match obj.get("headMatrix") {
        None | Some(Value::Null) => return Err(FrameError::MissingField("headMatrix")),
        Some(v) => matrix_from_value(v, "headMatrix")?,
    };
    Ok(TrackingFrame {
        seq,
        capture_time_s,
        head,
        left: hand_from_value(obj, Side::Left)?,
        right: hand_from_value(obj, Side::Right)?,
    })
}

fn type_name(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

fn matrix_from_value(v: &Value, field: &str) -> Result<Matrix4<f32>, FrameError> {
    let shape = |message: String| FrameError::Shape {
        field: field.to_string(),
        message,
    };
    let arr = v
        .as_array()
        .ok_or_else(|| shape(format!("expected 16 numbers, got {}", type_name(v))))?;
    if arr.len() != 16 {
        return Err(shape(format!("expected 16 numbers, got {}", arr.len())));
    }
    let mut m = [0f32; 16];
    for (i, (slot, x)) in m.iter_mut().zip(arr).enumerate() {
        let f = x
            .as_f64()
            .ok_or_else(|| shape(format!("element {i} is {}, not a number", type_name(x))))?;
        *slot = f as f32;
    }
    Ok(Matrix4::from_column_slice(&m))
}

/// Which joint-name table a hand object uses.
#[derive(Clone, Copy)]
enum NameSet {
    /// [`JOINT_NAMES`]: the forwarder, MCAP logs, our writer.
    Arkit,
    /// [`APP_JOINT_NAMES`]: the Tracking Streamer app's recorder.
    App,
}

impl NameSet {
    /// The set of a hand object: ARKit as soon as one key is an ARKit-only
    /// name (`...Finger...`), else the app's if one key is an app-only name,
    /// else ARKit (wrist and thumb names are shared).
    fn of(joints: &Map<String, Value>) -> NameSet {
        let only = |set: &[&str], other: &[&str], k: &str| set.contains(&k) && !other.contains(&k);
        if joints
            .keys()
            .any(|k| only(&JOINT_NAMES, &APP_JOINT_NAMES, k))
        {
            NameSet::Arkit
        } else if joints
            .keys()
            .any(|k| only(&APP_JOINT_NAMES, &JOINT_NAMES, k))
        {
            NameSet::App
        } else {
            NameSet::Arkit
        }
    }

    fn names(self) -> &'static [&'static str; HAND_JOINT_COUNT] {
        match self {
            NameSet::Arkit => &JOINT_NAMES,
            NameSet::App => &APP_JOINT_NAMES,
        }
    }

    fn index(self, name: &str) -> Option<usize> {
        match self {
            NameSet::Arkit => joint_index(name),
            NameSet::App => app_joint_index(name),
        }
    }
}

/// Whether a forearm joint as the app records it counts as tracked: the app
/// leaves an untracked one out, other writers send it with a translation of
/// exactly zero.
fn forearm_tracked(m: &Matrix4<f32>) -> bool {
    m[(0, 3)] != 0.0 || m[(1, 3)] != 0.0 || m[(2, 3)] != 0.0
}

fn hand_from_value(obj: &Map<String, Value>, side: Side) -> Result<Option<Hand>, FrameError> {
    let joints_obj = match obj.get(side.json_key()) {
        None | Some(Value::Null) => return Ok(None),
        Some(Value::Object(m)) => m,
        Some(v) => {
            return Err(FrameError::Shape {
                field: side.json_key().into(),
                message: format!("expected an object or null, got {}", type_name(v)),
            })
        }
    };
    let set = NameSet::of(joints_obj);
    let mut joints: [Option<Matrix4<f32>>; HAND_JOINT_COUNT] = [None; HAND_JOINT_COUNT];
    let mut forearm: [Option<Matrix4<f32>>; FOREARM_JOINT_COUNT] = [None; FOREARM_JOINT_COUNT];
    for (name, v) in joints_obj {
        let slot = if let Some(i) = set.index(name) {
            &mut joints[i]
        } else if let Some(i) = forearm_joint_index(name) {
            &mut forearm[i]
        } else {
            return Err(FrameError::UnknownJoint {
                side,
                name: name.clone(),
            });
        };
        *slot = Some(matrix_from_value(v, &format!("{side}.{name}"))?);
    }
    let count = joints_obj.len();
    let missing = |names: &[&str], found: &[Option<Matrix4<f32>>]| {
        names
            .iter()
            .zip(found)
            .find(|(_, f)| f.is_none())
            .map(|(n, _)| format!(" (missing {n})"))
    };
    let joint_count_err = |detail: Option<String>| FrameError::JointCount {
        side,
        got: count,
        detail: detail.unwrap_or_default(),
    };
    if let Some(detail) = missing(set.names(), &joints) {
        return Err(joint_count_err(Some(detail)));
    }
    let forearm = match (set, forearm) {
        (NameSet::App, [Some(a), Some(b)]) if forearm_tracked(&a) && forearm_tracked(&b) => {
            Some([a, b])
        }
        // The app records each forearm joint only while it is tracked.
        (NameSet::App, _) => None,
        (NameSet::Arkit, [Some(a), Some(b)]) => Some([a, b]),
        (NameSet::Arkit, [None, None]) => None,
        (NameSet::Arkit, _) => {
            return Err(joint_count_err(missing(&FOREARM_JOINT_NAMES, &forearm)))
        }
    };
    let mut all = [Matrix4::identity(); HAND_JOINT_COUNT];
    for (dst, src) in all.iter_mut().zip(joints) {
        // Every slot was checked to be filled just above.
        *dst = src.unwrap_or_else(Matrix4::identity);
    }
    let wrist = all[0];
    all[0] = Matrix4::identity();
    Ok(Some(Hand {
        wrist,
        joints: all,
        forearm,
    }))
}

/// Serialises a matrix as its 16 column-major `f32`s.
struct Mat<'a>(&'a Matrix4<f32>);

impl Serialize for Mat<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.0.as_slice().serialize(s)
    }
}

/// Serialises a hand as its joint-name object, table order.
struct HandOut<'a>(&'a Hand);

impl Serialize for HandOut<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let h = self.0;
        let n = HAND_JOINT_COUNT + h.forearm.map_or(0, |_| FOREARM_JOINT_COUNT);
        let mut map = s.serialize_map(Some(n))?;
        map.serialize_entry(JOINT_NAMES[0], &Mat(&h.wrist))?;
        for (name, m) in JOINT_NAMES.iter().zip(&h.joints).skip(1) {
            map.serialize_entry(name, &Mat(m))?;
        }
        if let Some(fa) = &h.forearm {
            for (name, m) in FOREARM_JOINT_NAMES.iter().zip(fa) {
                map.serialize_entry(name, &Mat(m))?;
            }
        }
        map.end()
    }
}

/// Serialises a whole frame object.
struct FrameOut<'a>(&'a TrackingFrame);

impl Serialize for FrameOut<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let f = self.0;
        let mut st = s.serialize_struct("TrackingFrame", 5)?;
        st.serialize_field("timestamp", &f.capture_time_s)?;
        st.serialize_field("seq", &f.seq)?;
        st.serialize_field("headMatrix", &Mat(&f.head))?;
        st.serialize_field("leftHand", &f.left.as_ref().map(HandOut))?;
        st.serialize_field("rightHand", &f.right.as_ref().map(HandOut))?;
        st.end()
    }
}

/// Write one frame as a single-line JSON object (no trailing newline).
/// Non-finite numbers are written as `null` (and so do not parse back).
pub fn write_frame(frame: &TrackingFrame) -> String {
    // Serialising plain numbers, strings and maps with string keys into a
    // String cannot fail; fall back to an empty object rather than panic.
    serde_json::to_string(&FrameOut(frame)).unwrap_or_else(|_| String::from("{}"))
}

/// The frame as a [`serde_json::Value`] (numbers widened to `f64`).
pub fn frame_to_value(frame: &TrackingFrame) -> Value {
    serde_json::to_value(FrameOut(frame)).unwrap_or(Value::Null)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hand(x: f32) -> Hand {
        let mut wrist = Matrix4::identity();
        wrist[(0, 3)] = x;
        let fingers = std::array::from_fn(|i| {
            let mut m = Matrix4::identity();
            m[(1, 3)] = 0.01 * i as f32;
            m
        });
        Hand::new(wrist, fingers)
    }

    #[test]
    fn round_trip_is_exact() {
        let mut f = TrackingFrame::empty(3, 1.25);
        f.head[(1, 3)] = 1.6;
        f.left = Some(hand(0.1));
        let mut r = hand(-0.3);
        r.forearm = Some([
            Matrix4::identity(),
            Matrix4::new_translation(&[0.0, 0.0, 0.25].into()),
        ]);
        f.right = Some(r);
        let text = write_frame(&f);
        assert!(!text.contains('\n'));
        assert_eq!(parse_frame(&text, 0), Ok(f.clone()));
        assert_eq!(frame_from_value(&frame_to_value(&f), 0), Ok(f));
    }

    #[test]
    fn column_major_on_the_wire() {
        let mut f = TrackingFrame::empty(0, 0.0);
        f.head[(0, 3)] = 5.0; // x translation lives at index 12
        let v = frame_to_value(&f);
        assert_eq!(v["headMatrix"][12].as_f64(), Some(5.0));
        assert_eq!(v["leftHand"], Value::Null);
    }

    #[test]
    fn typed_errors() {
        assert!(matches!(parse_frame("{", 0), Err(FrameError::Json(_))));
        assert_eq!(
            parse_frame(r#"{"headMatrix":[]}"#, 0),
            Err(FrameError::MissingField("timestamp"))
        );
        let e = parse_frame(r#"{"timestamp":1,"headMatrix":[1,2]}"#, 0).unwrap_err();
        assert_eq!(e.to_string(), "headMatrix: expected 16 numbers, got 2");
    }
}
