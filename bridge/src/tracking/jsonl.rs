//! Replay of a Vision Pro JSONL recording (`--source jsonl:PATH`): one JSON
//! frame object (see [`super::json`]) per line.
//!
//! [`JsonlReader`] yields the good frames with their 1-based line numbers
//! and their capture time relative to the first good frame, so a player can
//! pace them at recorded timing or ignore the offsets and run fast. Blank
//! lines are ignored. A malformed line (invalid UTF-8, invalid JSON, wrong
//! shape, wrong joint set) is skipped and counted, and its message
//! (`line 17: invalid JSON: ...`) kept, up to [`MAX_KEPT_MESSAGES`]. Frames
//! without a `seq` get their line number as `seq`. Content checks (NaN,
//! rotations, jumps) are left to [`super::validate::FrameValidator`].
//! Only an I/O error ends the stream early; it is yielded once as `Err`.
//!
//! Lines are read with a bounded buffer: a line longer than
//! [`MAX_FRAME_BYTES`] is skipped as `oversized` without being held in
//! memory whole (its bytes are counted and discarded as they are read).

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::Path;

use super::error::{DropKind, FrameError};
use super::frame::TrackingFrame;
use super::json::parse_frame;
use super::validate::DropCounts;
use super::MAX_FRAME_BYTES;

/// How many skipped-line messages a reader keeps (all are counted).
pub const MAX_KEPT_MESSAGES: usize = 100;

/// One good frame of a recording.
#[derive(Debug, Clone, PartialEq)]
pub struct JsonlFrame {
    /// 1-based line number in the file.
    pub line: usize,
    /// Capture time minus the first good frame's capture time (s).
    pub offset_s: f64,
    /// The frame.
    pub frame: TrackingFrame,
}

/// A skipped line and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("line {line}: {error}")]
pub struct SkippedLine {
    /// 1-based line number.
    pub line: usize,
    /// Why it was skipped.
    pub error: FrameError,
}

/// Iterator over the frames of a JSONL recording.
#[derive(Debug)]
pub struct JsonlReader<R> {
    input: R,
    line: usize,
    first_time_s: Option<f64>,
    buf: Vec<u8>,
    skipped: Vec<SkippedLine>,
    counts: DropCounts,
    done: bool,
}

impl JsonlReader<BufReader<File>> {
    /// Open a recording file.
    pub fn open(path: impl AsRef<Path>) -> std::io::Result<Self> {
        Ok(JsonlReader::new(BufReader::new(File::open(path)?)))
    }
}

impl<R: BufRead> JsonlReader<R> {
    /// Read frames from `input`.
    pub fn new(input: R) -> Self {
        JsonlReader {
            input,
            line: 0,
            first_time_s: None,
            buf: Vec::new(),
            skipped: Vec::new(),
            counts: DropCounts::default(),
            done: false,
        }
    }

    /// The first [`MAX_KEPT_MESSAGES`] skipped lines.
    pub fn skipped(&self) -> &[SkippedLine] {
        &self.skipped
    }

    /// Number of skipped lines (all of them).
    pub fn skipped_count(&self) -> u64 {
        self.counts.total()
    }

    /// Skipped lines by reason (only `malformed`, `joint_set` and
    /// `oversized` occur).
    pub fn counts(&self) -> &DropCounts {
        &self.counts
    }

    /// Lines read so far.
    pub fn lines_read(&self) -> usize {
        self.line
    }

    fn skip(&mut self, error: FrameError) {
        let kind: DropKind = error.kind();
        self.counts.add(kind);
        if self.skipped.len() < MAX_KEPT_MESSAGES {
            self.skipped.push(SkippedLine {
                line: self.line,
                error,
            });
        }
    }
}

/// What one bounded line read found.
enum Line {
    /// End of input.
    Eof,
    /// A whole line (terminator included) is in the buffer.
    Complete,
    /// The line had this many bytes (terminator included), more than the
    /// buffer keeps; the buffer is cleared.
    TooLong(usize),
}

/// Reads one line into `buf`, keeping at most `limit` bytes plus its
/// terminator (`\r\n`); the rest of a longer line is read and discarded.
fn read_line_bounded(
    input: &mut impl BufRead,
    buf: &mut Vec<u8>,
    limit: usize,
) -> std::io::Result<Line> {
    buf.clear();
    let keep = limit.saturating_add(2);
    let mut total = 0usize;
    let mut too_long = false;
    loop {
        let available = match input.fill_buf() {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        };
        if available.is_empty() {
            break;
        }
        let (chunk, end) = match available.iter().position(|&b| b == b'\n') {
            Some(i) => (&available[..=i], true),
            None => (available, false),
        };
        let n = chunk.len();
        total = total.saturating_add(n);
        if !too_long {
            if buf.len() + n <= keep {
                buf.extend_from_slice(chunk);
            } else {
                too_long = true;
                buf.clear();
            }
        }
        input.consume(n);
        if end {
            break;
        }
    }
    Ok(match (total, too_long) {
        (0, _) => Line::Eof,
        (_, false) => Line::Complete,
        (n, true) => Line::TooLong(n),
    })
}

impl<R: BufRead> Iterator for JsonlReader<R> {
    type Item = std::io::Result<JsonlFrame>;

    fn next(&mut self) -> Option<Self::Item> {
        while !self.done {
            match read_line_bounded(&mut self.input, &mut self.buf, MAX_FRAME_BYTES) {
                Ok(Line::Eof) => self.done = true,
                Ok(Line::TooLong(bytes)) => {
                    self.line += 1;
                    self.skip(FrameError::Oversized {
                        bytes,
                        limit: MAX_FRAME_BYTES,
                    });
                }
                Ok(Line::Complete) => {
                    self.line += 1;
                    let text = match std::str::from_utf8(&self.buf) {
                        Ok(t) => t.trim(),
                        Err(e) => {
                            self.skip(FrameError::Json(format!("invalid UTF-8: {e}")));
                            continue;
                        }
                    };
                    if text.is_empty() {
                        continue;
                    }
                    match parse_frame(text, self.line as u64) {
                        Ok(frame) => {
                            let first = *self.first_time_s.get_or_insert(frame.capture_time_s);
                            return Some(Ok(JsonlFrame {
                                line: self.line,
                                offset_s: frame.capture_time_s - first,
                                frame,
                            }));
                        }
                        Err(e) => self.skip(e),
                    }
                }
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            }
        }
        None
    }
}
