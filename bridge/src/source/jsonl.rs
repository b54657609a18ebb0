//! `--source jsonl:PATH`: replay of a Vision Pro JSONL recording, at
//! recorded timing (frames released as the session clock reaches their
//! offset from the first frame). Malformed lines are skipped, counted by
//! reason and logged with their line numbers.

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::time::Duration;

use super::{FrameSource, Incoming, Poll, SourceError};
use crate::clock::now_ns;
use crate::tracking::jsonl::{JsonlFrame, JsonlReader};
use crate::tracking::DropCounts;

/// A JSONL recording being replayed.
pub struct JsonlSource {
    path: PathBuf,
    reader: JsonlReader<BufReader<File>>,
    pending: Option<JsonlFrame>,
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
                Some(Ok(f)) => self.pending = Some(f),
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
        let Some(f) = &self.pending else {
            return Ok(Poll::End);
        };
        let start = *self.start_s.get_or_insert(now_s);
        let due = start + f.offset_s;
        if due > now_s {
            return Ok(Poll::Idle);
        }
        let frame = self.pending.take().map(|f| f.frame);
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
