//! Where tracking frames come from (`--source`): a zenoh subscriber
//! ([`zenoh`]), the Vision Pro app's gRPC stream ([`avp`]), a JSONL recording ([`jsonl`]), an MCAP session log
//! ([`mcap`]), or the virtual operator (in the application, since it plans
//! from the task). Every source hands the pipeline *decode results* so that
//! all frames, real or synthetic, go through the same decoding and
//! validation.
//!
//! Pacing: a source is polled with the session clock `now_s`. Recordings
//! release a frame once its recorded offset is due, so replay runs at
//! recorded timing when the clock is wall time and in lock-step with the
//! simulator when the clock is simulated time (`--fast`). Live sources
//! ignore the clock. A recording's pacing gap between consecutive frames
//! is bounded by [`MAX_PACING_GAP_S`] (a far-future timestamp does not stall
//! the replay), and a backward step releases the frame at once.
//!
//! Size: no source parses a payload or line over
//! [`MAX_FRAME_BYTES`](crate::tracking::MAX_FRAME_BYTES); such frames count
//! as `oversized`.

pub mod avp;
pub mod jsonl;
pub mod mcap;
mod queue;
pub mod zenoh;

use std::time::Duration;

use crate::shm::StepMsg;
use crate::tracking::{binary, json, DropCounts, FrameError, TrackingFrame, MAX_FRAME_BYTES};

/// The longest wait between two consecutive frames of a replayed recording
/// (s); a longer gap in the capture times is cut to this, with a warning.
pub const MAX_PACING_GAP_S: f64 = 1.0;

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
    /// The Vision Pro stream could not be set up.
    #[error("avp: {0}")]
    Avp(String),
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

impl Incoming {
    /// The frame's time on the session clock: when it was due for paced
    /// sources, its arrival otherwise (s). What
    /// [`FrameValidator::push_received`](crate::tracking::FrameValidator::push_received)
    /// takes as the receive time.
    pub fn receive_time_s(&self) -> f64 {
        self.due_s.unwrap_or(self.received_ns as f64 * 1e-9)
    }
}

/// Release times of a replayed recording: each frame is due its gap after
/// the previous one, the gap bounded to `[0, MAX_PACING_GAP_S]`. The gap is
/// that of the capture times when both frames have one, else that of the
/// fallback times (an MCAP message's log time).
#[derive(Debug, Clone, Default)]
pub(crate) struct Pacer {
    /// The previous frame's capture time, fallback time and due time (s).
    previous: Option<(Option<f64>, f64, f64)>,
}

impl Pacer {
    /// When a frame with `capture_s` (and `fallback_s`) is due, the first
    /// one at `start_s`; `what` names it in the warning a cut gap logs.
    pub(crate) fn due(
        &mut self,
        start_s: f64,
        capture_s: Option<f64>,
        fallback_s: f64,
        what: impl FnOnce() -> String,
    ) -> f64 {
        let due = match self.previous {
            None => start_s,
            Some((prev_capture, prev_fallback, prev_due)) => {
                let gap = match (capture_s, prev_capture) {
                    (Some(c), Some(p)) => c - p,
                    _ => fallback_s - prev_fallback,
                };
                if gap > MAX_PACING_GAP_S {
                    tracing::warn!(
                        "{}: the recorded time jumps {gap:.3} s ahead; replaying it {MAX_PACING_GAP_S} s after the previous frame",
                        what()
                    );
                }
                // Backward steps (and a NaN gap) release the frame at once.
                prev_due + gap.clamp(0.0, MAX_PACING_GAP_S).max(0.0)
            }
        };
        self.previous = Some((capture_s, fallback_s, due));
        due
    }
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

    /// Times a live stream was lost and reconnected (or is being
    /// reconnected); 0 for sources that cannot lose one.
    fn reconnects(&self) -> u64 {
        0
    }

    /// Whether a live stream is up now; `None` for sources that are not
    /// a stream with a connection of their own.
    fn connected(&self) -> Option<bool> {
        None
    }

    /// A short description for logs and summaries.
    fn describe(&self) -> String;
}

/// Decodes a wire payload: the binary encoding when it starts with its
/// magic, the JSON frame object otherwise. A payload over
/// [`MAX_FRAME_BYTES`] is rejected unread ([`FrameError::Oversized`]).
pub fn decode_payload(bytes: &[u8], fallback_seq: u64) -> Result<TrackingFrame, FrameError> {
    if bytes.len() > MAX_FRAME_BYTES {
        return Err(FrameError::Oversized {
            bytes: bytes.len(),
            limit: MAX_FRAME_BYTES,
        });
    }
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
        let big = vec![b' '; MAX_FRAME_BYTES + 1];
        assert_eq!(
            decode_payload(&big, 0).map_err(|e| e.kind()),
            Err(crate::tracking::DropKind::Oversized)
        );
    }

    #[test]
    fn pacing_gaps_are_bounded_and_backward_steps_release_at_once() {
        let mut p = Pacer::default();
        let what = || String::from("test");
        let mut due = |c: f64| p.due(10.0, Some(c), 0.0, what);
        assert_eq!(due(100.0), 10.0);
        assert!((due(100.5) - 10.5).abs() < 1e-9);
        // A far-future stamp waits MAX_PACING_GAP_S, not a day.
        assert!((due(86_500.0) - 11.5).abs() < 1e-9);
        // Back to normal: released at once, then paced again.
        assert!((due(100.6) - 11.5).abs() < 1e-9);
        assert!((due(100.7) - 11.6).abs() < 1e-9);
        // Without a capture time the fallback times pace.
        let mut p = Pacer::default();
        assert_eq!(p.due(0.0, None, 5.0, what), 0.0);
        assert!((p.due(0.0, Some(1.0), 5.25, what) - 0.25).abs() < 1e-9);
    }
}
