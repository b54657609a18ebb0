//! `--source mcap:PATH`: replay of the `/tracking/frames` channel of a
//! bridge session log ([`crate::mcap_log`]), through the same decoding as
//! live frames ([`super::decode_payload`]), at recorded timing: a frame is
//! released its capture-time gap after the previous one (as JSONL replay
//! does; a `--fast` session's log times are wall time, its capture times
//! simulated time), the gap bounded by
//! [`MAX_PACING_GAP_S`](super::MAX_PACING_GAP_S). A frame that does not
//! decode is paced by its log time instead.
//!
//! The file is streamed, not loaded. A log cut short (the session was
//! killed, so there is no summary section, perhaps half a record at the
//! end) replays its readable prefix and logs one warning when the cut is
//! reached. A file that is not MCAP, an MCAP without a readable
//! `/tracking/frames` message, or one whose frames are not
//! `dexbridge.TrackingFrame` JSON (every session log format so far,
//! [`LOG_FORMAT`]), fails [`McapSource::open`] with one line.
//!
//! Record lengths come from the file and are not trusted: no record or
//! chunk over [`MAX_RECORD_BYTES`] is read (the reader stops there with an
//! error, as at a cut), so a crafted length cannot make it allocate more.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use std::time::Duration;

use mcap::io::MessageReader;
use mcap::sans_io::LinearReaderOptions;

use super::{decode_payload, FrameSource, Incoming, Pacer, Poll, SourceError};
use crate::channels::{FRAMES_TOPIC, FRAME_SCHEMA};
use crate::clock::now_ns;
use crate::mcap_log::LOG_FORMAT;

/// The largest MCAP record, or chunk (compressed or not), a replay reads
/// (bytes): 64 MiB, far above what the session log writes (a frame is at
/// most [`MAX_FRAME_BYTES`](crate::tracking::MAX_FRAME_BYTES), a chunk about
/// a second of log).
pub const MAX_RECORD_BYTES: usize = 64 << 20;

/// One message of the frames channel.
struct Pending {
    log_time: u64,
    data: Vec<u8>,
    /// Capture time of the frame, when it decodes.
    capture_s: Option<f64>,
    /// When it is due (session time, s), once the replay has started.
    due_s: Option<f64>,
}

/// An MCAP session log being replayed.
pub struct McapSource {
    path: PathBuf,
    reader: MessageReader<BufReader<File>>,
    pending: Option<Pending>,
    pacer: Pacer,
    start_s: Option<f64>,
    replayed: u64,
    ended: bool,
    truncated: Option<String>,
    /// Why the frames channel cannot be replayed (not this format).
    foreign: Option<String>,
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
            reader: MessageReader::new_with_options(
                BufReader::new(file),
                LinearReaderOptions::default().with_record_length_limit(MAX_RECORD_BYTES),
            ),
            pending: None,
            pacer: Pacer::default(),
            start_s: None,
            replayed: 0,
            ended: false,
            truncated: None,
            foreign: None,
        };
        src.advance();
        if let Some(e) = src.foreign.take() {
            return Err(io(e));
        }
        if src.pending.is_none() {
            return Err(io(match &src.truncated {
                Some(e) => {
                    format!("no readable {FRAMES_TOPIC} message before the file ends ({e})")
                }
                None => format!("no {FRAMES_TOPIC} channel: not a dexbridge session log"),
            }));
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
                        let schema = m.channel.schema.as_ref().map(|s| s.name.as_str());
                        if m.channel.message_encoding != "json" || schema != Some(FRAME_SCHEMA) {
                            self.ended = true;
                            self.foreign = Some(format!(
                                "{FRAMES_TOPIC} is `{}` encoded as {}; this dexbridge replays {FRAME_SCHEMA} JSON (session log formats 1 to {LOG_FORMAT})",
                                schema.unwrap_or("schemaless"),
                                m.channel.message_encoding
                            ));
                            return;
                        }
                        let data = m.data.into_owned();
                        let capture_s = decode_payload(&data, 0).ok().map(|f| f.capture_time_s);
                        self.pending = Some(Pending {
                            log_time: m.log_time,
                            data,
                            capture_s,
                            due_s: None,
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
        let Some(p) = &mut self.pending else {
            return Ok(Poll::End);
        };
        let start = *self.start_s.get_or_insert(now_s);
        let due = match p.due_s {
            Some(d) => d,
            None => {
                let (path, index) = (&self.path, self.replayed + 1);
                let d = self
                    .pacer
                    .due(start, p.capture_s, p.log_time as f64 * 1e-9, || {
                        format!("{} frame {index}", path.display())
                    });
                p.due_s = Some(d);
                d
            }
        };
        if due > now_s {
            return Ok(Poll::Idle);
        }
        let Some(p) = self.pending.take() else {
            return Ok(Poll::Idle);
        };
        self.replayed += 1;
        let incoming = Incoming {
            decoded: decode_payload(&p.data, self.replayed),
            received_ns: now_ns(),
            due_s: Some(due),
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
