//! `--source jsonl:PATH`: replay of a Vision Pro JSONL recording (ours, the
//! forwarder's, or the Tracking Streamer app's own `tracking.jsonl`), at
//! recorded timing: each frame is released its capture-time gap after the
//! previous one, a gap bounded by [`MAX_PACING_GAP_S`](super::MAX_PACING_GAP_S) (a far-future
//! timestamp is warned about with its line number, not waited for).
//! Malformed and oversized lines are skipped, counted by reason and logged
//! with their line numbers.

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::time::Duration;

use super::{FrameSource, Incoming, Pacer, Poll, SourceError};
use crate::clock::now_ns;
use crate::tracking::jsonl::{JsonlFrame, JsonlReader};
use crate::tracking::DropCounts;

/// A JSONL recording being replayed.
pub struct JsonlSource {
    path: PathBuf,
    reader: JsonlReader<BufReader<File>>,
    /// The next frame and when it is due (session time, s).
    pending: Option<(JsonlFrame, f64)>,
    pacer: Pacer,
    warned: usize,
    /// Session time of the first frame (replay starts when polled first).
    start_s: Option<f64>,
    ended: bool,
}

impl JsonlSource {
    /// Opens `path`.
    pub fn open(path: &Path) -> Result<Self, SourceError> {
        let reader = JsonlReader::open(path).map_err(|e| SourceError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Ok(JsonlSource {
            path: path.to_path_buf(),
            reader,
            pending: None,
            pacer: Pacer::default(),
            warned: 0,
            start_s: None,
            ended: false,
        })
    }

    fn warn_skipped(&mut self) {
        for s in &self.reader.skipped()[self.warned..] {
            tracing::warn!("{}: skipped {s}", self.path.display());
        }
        self.warned = self.reader.skipped().len();
    }
}

impl FrameSource for JsonlSource {
    fn poll(&mut self, now_s: f64, _timeout: Duration) -> Result<Poll, SourceError> {
        if self.pending.is_none() && !self.ended {
            match self.reader.next() {
                Some(Ok(f)) => {
                    let start = *self.start_s.get_or_insert(now_s);
                    let path = &self.path;
                    let t = f.frame.capture_time_s;
                    let due = self.pacer.due(start, Some(t), t, || {
                        format!("{} line {}", path.display(), f.line)
                    });
                    self.pending = Some((f, due));
                }
                Some(Err(e)) => {
                    return Err(SourceError::Io {
                        path: self.path.display().to_string(),
                        message: e.to_string(),
                    })
                }
                None => self.ended = true,
            }
            self.warn_skipped();
        }
        let Some((_, due)) = &self.pending else {
            return Ok(Poll::End);
        };
        let due = *due;
        if due > now_s {
            return Ok(Poll::Idle);
        }
        let frame = self.pending.take().map(|(f, _)| f.frame);
        Ok(match frame {
            Some(frame) => Poll::Frame(Box::new(Incoming {
                decoded: Ok(frame),
                received_ns: now_ns(),
                due_s: Some(due),
            })),
            None => Poll::Idle,
        })
    }

    fn decode_drops(&self) -> DropCounts {
        *self.reader.counts()
    }

    fn describe(&self) -> String {
        format!("jsonl:{}", self.path.display())
    }
}
