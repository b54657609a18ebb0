//! Tracking input: the operator's head and hands as the headset reports
//! them (Vision Pro conventions), on the wire and validated.
//!
//! - [`frame`]: the [`TrackingFrame`] / [`Hand`] types, the joint-name
//!   table and the Y-up to Z-up conversion;
//! - [`json`]: the JSON frame object (recordings and zenoh payloads);
//! - [`binary`]: the compact versioned little-endian encoding;
//! - [`validate`]: the stateful [`FrameValidator`], drop counts by reason,
//!   duplicate and per-hand staleness detection;
//! - [`jsonl`]: replay of JSONL recordings with malformed lines counted.
//!
//! `bridge/TRACKING.md` documents both encodings and the validation rules.

/// The largest wire frame accepted, in bytes (256 KiB): a JSON frame of
/// both hands with forearms is about 15 KB, a binary one at most 3.3 KB.
/// Bigger zenoh payloads, MCAP messages and JSONL lines are dropped and
/// counted as `oversized` before they are parsed.
pub const MAX_FRAME_BYTES: usize = 256 * 1024;

pub mod binary;
pub mod error;
pub mod frame;
pub mod json;
pub mod jsonl;
pub mod validate;

pub use error::{DropKind, FrameError};
pub use frame::{
    y_up_to_z_up, Hand, Side, TrackingFrame, APP_JOINT_NAMES, FOREARM_JOINT_NAMES,
    HAND_JOINT_COUNT, JOINT_NAMES,
};
pub use validate::{
    Accepted, DropCounts, DropReason, FrameValidator, HandStatus, ValidationStats, ValidatorConfig,
};
