//! `--source mcap:PATH`: replay of the `/tracking/frames` channel of a
//! bridge session log ([`crate::mcap_log`]), through the same decoding as
//! live frames ([`super::decode_payload`]), at recorded timing: a frame is
//! released once the session clock reaches its capture-time offset from the
//! first frame's (as JSONL replay does; a `--fast` session's log times are
//! wall time, its capture times simulated time). A frame that does not decode
//! is paced by its log time instead.
//!
//! The file is streamed, not loaded. A log cut short (the session was
//! killed, so there is no summary section, perhaps half a record at the
//! end) replays its readable prefix and logs one warning when the cut is
//! reached. A file that is not MCAP, or an MCAP without a readable
//! `/tracking/frames` message, fails [`McapSource::open`] with one line.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use std::time::Duration;

use mcap::io::MessageReader;

use super::{decode_payload, FrameSource, Incoming, Poll, SourceError};
use crate::clock::now_ns;
use crate::mcap_log::FRAMES_TOPIC;

/// One message of the frames channel.
struct Pending {
    log_time: u64,
    data: Vec<u8>,
    /// Capture time of the frame, when it decodes.
    capture_s: Option<f64>,
}

/// An MCAP session log being replayed.
pub struct McapSource {
    path: PathBuf,
    reader: MessageReader<BufReader<File>>,
    pending: Option<Pending>,
    first_log_time: u64,
    first_capture_s: Option<f64>,
    start_s: Option<f64>,
    replayed: u64,
    ended: bool,
    truncated: Option<String>,
}

impl McapSource {
    /// Opens `path` and reads up to its first `/tracking/frames` message.
    pub fn open(path: &Path) -> Result<Self, SourceError> {
        let io = |message: String| SourceError::Io {
            path: path.display().to_string(),
            message,
        };
        let mut file = File::open(path).map_err(|e| io(e.to_string()))?;
        let mut magic = [0u8; 8];
        let n = read_up_to(&mut file, &mut magic).map_err(|e| io(e.to_string()))?;
        if n < magic.len() || magic[..] != *mcap::MAGIC {
            return Err(io("not an MCAP file".into()));
        }
        drop(file);
        let file = File::open(path).map_err(|e| io(e.to_string()))?;
        let mut src = McapSource {
            path: path.to_path_buf(),
            reader: MessageReader::new(BufReader::new(file)),
            pending: None,
            first_log_time: 0,
            first_capture_s: None,
            start_s: None,
            replayed: 0,
            ended: false,
            truncated: None,
        };
        src.advance();
        match &src.pending {
            Some(p) => {
                src.first_log_time = p.log_time;
                src.first_capture_s = p.capture_s;
            }
            None => {
                return Err(io(match &src.truncated {
                    Some(e) => {
                        format!("no readable {FRAMES_TOPIC} message before the file ends ({e})")
                    }
                    None => format!("no {FRAMES_TOPIC} channel: not a dexbridge session log"),
                }))
            }
        }
        Ok(src)
    }

    /// Frames released so far.
    pub fn replayed(&self) -> u64 {
        self.replayed
    }

    /// Why the file ended early, once the cut was reached.
    pub fn truncated(&self) -> Option<&str> {
        self.truncated.as_deref()
    }

    /// Reads on to the next frames message (into `pending`), or marks the end.
    fn advance(&mut self) {
        while !self.ended {
            match self.reader.next() {
                Some(Ok(m)) => {
                    if m.channel.topic == FRAMES_TOPIC {
                        let data = m.data.into_owned();
                        let capture_s = decode_payload(&data, 0).ok().map(|f| f.capture_time_s);
                        self.pending = Some(Pending {
                            log_time: m.log_time,
                            data,
                            capture_s,
                        });
                        return;
                    }
                }
                Some(Err(e)) => {
                    self.ended = true;
                    self.truncated = Some(e.to_string());
                }
                None => self.ended = true,
            }
        }
    }
}

fn read_up_to(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

impl FrameSource for McapSource {
    fn poll(&mut self, now_s: f64, _timeout: Duration) -> Result<Poll, SourceError> {
        let Some(p) = &self.pending else {
            return Ok(Poll::End);
        };
        let start = *self.start_s.get_or_insert(now_s);
        let offset_s = match (p.capture_s, self.first_capture_s) {
            (Some(c), Some(first)) => (c - first).max(0.0),
            _ => p.log_time.saturating_sub(self.first_log_time) as f64 * 1e-9,
        };
        if start + offset_s > now_s {
            return Ok(Poll::Idle);
        }
        let Some(p) = self.pending.take() else {
            return Ok(Poll::Idle);
        };
        self.replayed += 1;
        let incoming = Incoming {
            decoded: decode_payload(&p.data, self.replayed),
            received_ns: now_ns(),
            due_s: Some(start + offset_s),
        };
        self.advance();
        if self.pending.is_none() {
            if let Some(e) = &self.truncated {
                tracing::warn!(
                    "{}: the log ends early ({e}); replayed the readable {} frames",
                    self.path.display(),
                    self.replayed
                );
            }
        }
        Ok(Poll::Frame(Box::new(incoming)))
    }

    fn describe(&self) -> String {
        format!("mcap:{}", self.path.display())
    }
}
