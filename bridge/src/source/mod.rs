//! Where tracking frames come from (`--source`): a zenoh subscriber
//! ([`zenoh`]), a JSONL recording ([`jsonl`]), an MCAP session log
//! ([`mcap`]), or the virtual operator (in the application, since it plans
//! from the task). Every source hands the pipeline *decode results* so that
//! all frames, real or synthetic, go through the same decoding and
//! validation.
//!
//! Pacing: a source is polled with the session clock `now_s`. Recordings
//! release a frame once its recorded offset is due, so replay runs at
//! recorded timing when the clock is wall time and in lock-step with the
//! simulator when the clock is simulated time (`--fast`). Live sources
//! ignore the clock.

pub mod jsonl;
pub mod mcap;
pub mod zenoh;

use std::time::Duration;

use crate::shm::StepMsg;
use crate::tracking::{binary, json, DropCounts, FrameError, TrackingFrame};

/// Errors that end a source.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// The file could not be read.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// The zenoh session failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The source's argument is wrong.
    #[error("{0}")]
    Usage(String),
}

/// One frame off the wire, decoded or not.
#[derive(Debug, Clone)]
pub struct Incoming {
    /// The decoded frame, or why it could not be decoded.
    pub decoded: Result<TrackingFrame, FrameError>,
    /// When its bytes arrived (monotonic ns).
    pub received_ns: u64,
    /// The session time the frame was due, for paced sources (recordings,
    /// the virtual operator); `None` for live ones, whose session time is
    /// their arrival.
    pub due_s: Option<f64>,
}

/// The result of polling a source.
#[derive(Debug, Clone)]
pub enum Poll {
    /// A frame arrived.
    Frame(Box<Incoming>),
    /// Nothing yet.
    Idle,
    /// The source is exhausted (end of a recording).
    End,
}

/// A source of tracking frames.
pub trait FrameSource: Send {
    /// The next frame due by session time `now_s`, waiting at most `timeout`.
    fn poll(&mut self, now_s: f64, timeout: Duration) -> Result<Poll, SourceError>;

    /// Sees every simulator message (episode resets, steps); live and
    /// recorded sources ignore them, the virtual operator plans from them.
    fn on_step(&mut self, _step: &StepMsg) {}

    /// Frames the source dropped before decoding could count them (for
    /// example malformed lines a recording reader skipped), by reason.
    fn decode_drops(&self) -> DropCounts {
        DropCounts::default()
    }

    /// A short description for logs and summaries.
    fn describe(&self) -> String;
}

/// Decodes a wire payload: the binary encoding when it starts with its
/// magic, the JSON frame object otherwise.
pub fn decode_payload(bytes: &[u8], fallback_seq: u64) -> Result<TrackingFrame, FrameError> {
    if bytes.starts_with(&binary::MAGIC) {
        return binary::decode(bytes);
    }
    let text =
        std::str::from_utf8(bytes).map_err(|e| FrameError::Json(format!("invalid UTF-8: {e}")))?;
    json::parse_frame(text, fallback_seq)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tracking::binary::MatrixFormat;

    #[test]
    fn both_encodings_decode_and_garbage_is_an_error() {
        let f = TrackingFrame::empty(7, 1.5);
        let j = json::write_frame(&f);
        assert_eq!(
            decode_payload(j.as_bytes(), 0)
                .expect("json")
                .capture_time_s,
            1.5
        );
        let b = binary::encode(&f, MatrixFormat::Full16);
        assert_eq!(decode_payload(&b, 0).expect("binary").seq, 7);
        assert!(decode_payload(&[0xff, 0xfe, 0x00], 0).is_err());
        assert!(decode_payload(&b[..10], 0).is_err());
    }
}
