//! Why a frame could not be decoded, and the drop categories it counts under.

use super::frame::Side;

/// A frame that could not be decoded from the wire (JSON or binary).
///
/// Every variant renders as one line, e.g.
/// `rightHand: unknown joint "indexTip"`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    /// The text is not valid JSON.
    #[error("invalid JSON: {0}")]
    Json(String),
    /// A required field is missing.
    #[error("missing field `{0}`")]
    MissingField(&'static str),
    /// A field has the wrong type or shape.
    #[error("{field}: {message}")]
    Shape {
        /// Which field (`headMatrix`, `leftHand.thumbTip`, ...).
        field: String,
        /// What was wrong with it.
        message: String,
    },
    /// A hand names a joint that is not in the table.
    #[error("{side}: unknown joint {name:?}")]
    UnknownJoint {
        /// Which hand.
        side: Side,
        /// The offending name.
        name: String,
    },
    /// A hand has the wrong number or set of joints.
    #[error("{side}: expected 25 joints (27 with forearmWrist and forearmArm), got {got}{detail}")]
    JointCount {
        /// Which hand.
        side: Side,
        /// How many joints it had.
        got: usize,
        /// More detail (a missing joint), possibly empty.
        detail: String,
    },
    /// The payload or line is longer than [`super::MAX_FRAME_BYTES`]; it was
    /// not parsed.
    #[error("frame of {bytes} bytes is over the {limit}-byte limit")]
    Oversized {
        /// Its length (bytes).
        bytes: usize,
        /// The limit (bytes).
        limit: usize,
    },
    /// The binary buffer is shorter than its header says.
    #[error("binary frame truncated: need {need} bytes, got {got}")]
    Truncated {
        /// Bytes the header implies.
        need: usize,
        /// Bytes present.
        got: usize,
    },
    /// The binary buffer is longer than its header says.
    #[error("binary frame has {0} trailing bytes")]
    TrailingBytes(usize),
    /// The binary buffer does not start with the magic.
    #[error("binary frame has bad magic {0:02x?}")]
    BadMagic([u8; 4]),
    /// The binary version is not one this build reads.
    #[error("binary frame version {0} is not supported (this build reads 1)")]
    UnsupportedVersion(u8),
    /// Reserved flag or header bits are set, or the flags contradict.
    #[error("binary frame has invalid flags {0:#04x}")]
    BadFlags(u8),
}

impl FrameError {
    /// The drop category this error counts under.
    pub fn kind(&self) -> DropKind {
        match self {
            FrameError::UnknownJoint { .. } | FrameError::JointCount { .. } => DropKind::JointSet,
            FrameError::Oversized { .. } => DropKind::Oversized,
            _ => DropKind::Malformed,
        }
    }
}

/// The categories bad frames are counted under (see
/// [`super::validate::DropCounts`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DropKind {
    /// Undecodable: bad JSON, wrong types or lengths, bad binary framing.
    Malformed,
    /// Wrong joint count or unknown joint name.
    JointSet,
    /// A NaN or infinite number (after conversion to `f32`).
    NonFinite,
    /// A matrix whose 3x3 block is not a rotation, or whose last row is not
    /// `[0, 0, 0, 1]`.
    NotRotation,
    /// A position beyond the configured bounds.
    AbsurdPosition,
    /// A wrist moved further than allowed since the last accepted frame.
    WristJump,
    /// Same head and hands as the last accepted frame.
    Duplicate,
    /// Capture time not after the last accepted frame's (a stale repeat or
    /// an out-of-order frame).
    OutOfOrder,
    /// Longer than [`super::MAX_FRAME_BYTES`]; not parsed.
    Oversized,
    /// Capture time further ahead of the receive clock than allowed.
    Future,
    /// Dropped while a jump of the sender's clock was confirmed, once it was
    /// (the frames that then started a new time base).
    TimeBaseReset,
    /// Waited in the receive queue longer than a frame may be old.
    Late,
}
