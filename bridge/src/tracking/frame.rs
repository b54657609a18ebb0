//! The tracking frame: one sample of the operator's head and hands.
//!
//! Conventions follow the Vision Pro (ARKit hand skeleton) data as the
//! headset streams and records it:
//!
//! - poses are 4x4 homogeneous transforms in metres, stored as
//!   [`Matrix4<f32>`] (nalgebra keeps them column-major, like the wire);
//! - the head pose and each wrist pose are in the world frame, whose native
//!   orientation is **Y-up**; [`TrackingFrame::to_z_up`] converts to the
//!   robot's Z-up world;
//! - the 25 hand joints ([`JOINT_NAMES`], ARKit `HandSkeleton.JointName`
//!   spelling; the Tracking Streamer app's own recordings use
//!   [`APP_JOINT_NAMES`], the same without "Finger") are **wrist-local**: `joints[i]` maps joint `i` into the
//!   wrist frame, so `joints[0]` (the wrist itself) is the identity and
//!   neither wire encoding carries it;
//! - two optional forearm joints ([`FOREARM_JOINT_NAMES`]) are wrist-local
//!   too, and come as a pair or not at all.
//!
//! A lost hand is `None`; the headset itself never says so (it freezes the
//! last pose instead), which is what [`super::validate`] detects.

use nalgebra::Matrix4;

/// Number of hand joints per hand, wrist included.
pub const HAND_JOINT_COUNT: usize = 25;
/// Number of optional forearm joints per hand.
pub const FOREARM_JOINT_COUNT: usize = 2;

/// The 25 hand joint names, in frame order (ARKit `HandSkeleton.JointName`
/// spelling, as used by Vision Pro recordings).
pub const JOINT_NAMES: [&str; HAND_JOINT_COUNT] = [
    "wrist",
    "thumbKnuckle",
    "thumbIntermediateBase",
    "thumbIntermediateTip",
    "thumbTip",
    "indexFingerMetacarpal",
    "indexFingerKnuckle",
    "indexFingerIntermediateBase",
    "indexFingerIntermediateTip",
    "indexFingerTip",
    "middleFingerMetacarpal",
    "middleFingerKnuckle",
    "middleFingerIntermediateBase",
    "middleFingerIntermediateTip",
    "middleFingerTip",
    "ringFingerMetacarpal",
    "ringFingerKnuckle",
    "ringFingerIntermediateBase",
    "ringFingerIntermediateTip",
    "ringFingerTip",
    "littleFingerMetacarpal",
    "littleFingerKnuckle",
    "littleFingerIntermediateBase",
    "littleFingerIntermediateTip",
    "littleFingerTip",
];

/// The same 25 joints as the Tracking Streamer app's recorder names them
/// (`RecordingManager.swift`, `HandJointData`): [`JOINT_NAMES`] without
/// "Finger" (`indexMetacarpal`, `littleTip`, ...); wrist and thumb names are
/// the same in both sets.
pub const APP_JOINT_NAMES: [&str; HAND_JOINT_COUNT] = [
    "wrist",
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

/// The two optional forearm joint names, in frame order.
pub const FOREARM_JOINT_NAMES: [&str; FOREARM_JOINT_COUNT] = ["forearmWrist", "forearmArm"];

/// Index of a hand joint in [`JOINT_NAMES`], if the name is one.
pub fn joint_index(name: &str) -> Option<usize> {
    JOINT_NAMES.iter().position(|n| *n == name)
}

/// Index of a hand joint in [`APP_JOINT_NAMES`], if the name is one.
pub fn app_joint_index(name: &str) -> Option<usize> {
    APP_JOINT_NAMES.iter().position(|n| *n == name)
}

/// Index of a forearm joint in [`FOREARM_JOINT_NAMES`], if the name is one.
pub fn forearm_joint_index(name: &str) -> Option<usize> {
    FOREARM_JOINT_NAMES.iter().position(|n| *n == name)
}

/// The Y-up to Z-up change of world frame, to left-multiply world poses by:
/// rows `[1,0,0,0], [0,0,-1,0], [0,1,0,0], [0,0,0,1]` (x stays, native y
/// becomes z, native z becomes -y).
pub fn y_up_to_z_up() -> Matrix4<f32> {
    Matrix4::new(
        1.0, 0.0, 0.0, 0.0, //
        0.0, 0.0, -1.0, 0.0, //
        0.0, 1.0, 0.0, 0.0, //
        0.0, 0.0, 0.0, 1.0,
    )
}

/// Which hand.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    /// The operator's left hand.
    Left,
    /// The operator's right hand.
    Right,
}

impl Side {
    /// Both sides, left first (the order of every encoding).
    pub const BOTH: [Side; 2] = [Side::Left, Side::Right];

    /// The key of this hand in the JSON frame object.
    pub fn json_key(self) -> &'static str {
        match self {
            Side::Left => "leftHand",
            Side::Right => "rightHand",
        }
    }
}

impl std::fmt::Display for Side {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.json_key())
    }
}

/// One tracked hand.
#[derive(Debug, Clone, PartialEq)]
pub struct Hand {
    /// Wrist pose in the world frame.
    pub wrist: Matrix4<f32>,
    /// The 25 joints in [`JOINT_NAMES`] order, each relative to the wrist;
    /// `joints[0]` is the identity (encoders skip it, decoders restore it).
    pub joints: [Matrix4<f32>; HAND_JOINT_COUNT],
    /// The forearm joints ([`FOREARM_JOINT_NAMES`]), wrist-local, when sent.
    pub forearm: Option<[Matrix4<f32>; FOREARM_JOINT_COUNT]>,
}

impl Hand {
    /// A hand at `wrist` (world) with the 24 finger joints `fingers`
    /// (wrist-local, [`JOINT_NAMES`]`[1..]` order) and no forearm.
    pub fn new(wrist: Matrix4<f32>, fingers: [Matrix4<f32>; HAND_JOINT_COUNT - 1]) -> Self {
        let joints = std::array::from_fn(|i| {
            if i == 0 {
                Matrix4::identity()
            } else {
                fingers[i - 1]
            }
        });
        Hand {
            wrist,
            joints,
            forearm: None,
        }
    }

    /// World pose of joint `i` (`wrist * joints[i]`).
    pub fn joint_world(&self, i: usize) -> Option<Matrix4<f32>> {
        self.joints.get(i).map(|j| self.wrist * j)
    }

    /// Whether every pose of this hand is bit-for-bit the same as `other`'s
    /// (the headset's "frozen pose" signature).
    pub fn same_pose(&self, other: &Hand) -> bool {
        self == other
    }
}

/// One tracking sample: head and both hands at one capture time.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackingFrame {
    /// Sequence number given by the source (the JSON `seq` field, the JSONL
    /// line number, or the binary header).
    pub seq: u64,
    /// Capture time in seconds, on the source's clock.
    pub capture_time_s: f64,
    /// Head pose in the world frame.
    pub head: Matrix4<f32>,
    /// The left hand, if tracked.
    pub left: Option<Hand>,
    /// The right hand, if tracked.
    pub right: Option<Hand>,
}

impl TrackingFrame {
    /// A frame with the head at the origin and no hands.
    pub fn empty(seq: u64, capture_time_s: f64) -> Self {
        TrackingFrame {
            seq,
            capture_time_s,
            head: Matrix4::identity(),
            left: None,
            right: None,
        }
    }

    /// The hand on `side`, if tracked.
    pub fn hand(&self, side: Side) -> Option<&Hand> {
        match side {
            Side::Left => self.left.as_ref(),
            Side::Right => self.right.as_ref(),
        }
    }

    /// Mutable access to the hand slot on `side`.
    pub fn hand_mut(&mut self, side: Side) -> &mut Option<Hand> {
        match side {
            Side::Left => &mut self.left,
            Side::Right => &mut self.right,
        }
    }

    /// Whether head and hands equal `other`'s exactly, ignoring `seq` and
    /// `capture_time_s` (a re-sent sample).
    pub fn same_payload(&self, other: &TrackingFrame) -> bool {
        self.head == other.head && self.left == other.left && self.right == other.right
    }

    /// This frame in the Z-up world: head and wrists are left-multiplied by
    /// [`y_up_to_z_up`]; wrist-local joints are unchanged.
    pub fn to_z_up(&self) -> TrackingFrame {
        let c = y_up_to_z_up();
        let convert = |h: &Hand| Hand {
            wrist: c * h.wrist,
            joints: h.joints,
            forearm: h.forearm,
        };
        TrackingFrame {
            seq: self.seq,
            capture_time_s: self.capture_time_s,
            head: c * self.head,
            left: self.left.as_ref().map(convert),
            right: self.right.as_ref().map(convert),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector4;

    #[test]
    fn names_are_unique_and_indexed() {
        for (i, n) in JOINT_NAMES.iter().enumerate() {
            assert_eq!(joint_index(n), Some(i));
        }
        assert_eq!(joint_index("forearmArm"), None);
        for (i, (arkit, app)) in JOINT_NAMES.iter().zip(APP_JOINT_NAMES).enumerate() {
            assert_eq!(arkit.replace("Finger", ""), app);
            assert_eq!(app_joint_index(app), Some(i));
        }
        assert_eq!(forearm_joint_index("forearmArm"), Some(1));
    }

    #[test]
    fn z_up_maps_native_up_to_z() {
        let up = y_up_to_z_up() * Vector4::new(0.0, 1.0, 0.0, 0.0);
        assert_eq!(up, Vector4::new(0.0, 0.0, 1.0, 0.0));
        let fwd = y_up_to_z_up() * Vector4::new(0.0, 0.0, 1.0, 0.0);
        assert_eq!(fwd, Vector4::new(0.0, -1.0, 0.0, 0.0));
    }

    #[test]
    fn new_hand_has_identity_wrist_joint() {
        let h = Hand::new(Matrix4::identity(), [Matrix4::new_scaling(1.0); 24]);
        assert_eq!(h.joints[0], Matrix4::identity());
        assert_eq!(h.joint_world(25), None);
    }
}
