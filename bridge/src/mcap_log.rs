//! MCAP session logs that Foxglove opens in 3D, and that `--source mcap:PATH`
//! replays ([`crate::source::mcap`]): the session's channels
//! ([`crate::channels`], drawing the session's robot) written by Foxglove
//! SDK's MCAP writer, every step.
//!
//! **Format.** The `dexbridge.session` metadata record holds
//! `monotonic_to_unix_ns` (subtract it from a log time to get the monotonic
//! stamp back), the operator's `side`, the `scene`, the dexbridge `version`
//! and `log_format` ([`LOG_FORMAT`]). Format 1 (no `log_format` key) wrote
//! `/tf` and `/scene` as JSON and had no `/status` or `/joints`; format 2
//! writes them as the SDK's protobuf messages. The replayed channel,
//! `/tracking/frames`, is the same JSON in both, so both replay.
//!
//! **Crash safety.** The log is written to `PATH.partial` and renamed to
//! `PATH` by [`McapLog::finish`]; an existing `PATH` (or `PATH.partial`) is
//! never overwritten. The writer closes its chunk at least once a second of
//! log time, so a killed session leaves a `.partial` whose data up to the
//! last second is readable (it has no summary section; the replay source
//! reads the readable prefix). The first write error ends the log with one
//! line naming the cause (a full disk, a file-size limit).

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use foxglove::{Context, McapCompression, McapWriteOptions, McapWriter, McapWriterHandle};

use dexbridge_robot::joints::{RobotTable, UR5_ADAPT_HAND};

use crate::channels::{unix_minus_monotonic_ns, RobotView, SceneSpec, SessionChannels};
use crate::shm::payload::StepMsg;
use crate::tracking::Side;

/// Name of the metadata record describing the session.
pub const SESSION_METADATA: &str = "dexbridge.session";

/// The log format this version writes (see the module documentation).
pub const LOG_FORMAT: u32 = 2;

/// The longest stretch of log time kept in an open chunk (ns): what a
/// killed session can lose.
const FLUSH_EVERY_NS: u64 = 1_000_000_000;

/// Errors of the log writer; each renders as one line.
#[derive(Debug, thiserror::Error)]
pub enum McapLogError {
    /// The destination already exists.
    #[error("{0}: already exists; refusing to overwrite it")]
    Exists(String),
    /// A partial log of an earlier session is in the way.
    #[error("{0}: a partial log of an earlier session is there (replay it with --source mcap:, or remove it)")]
    PartialExists(String),
    /// A file operation failed.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// The MCAP writer failed.
    #[error("{path}: writing MCAP: {message}")]
    Mcap {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
}

/// Messages written, by topic.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct McapSummary {
    /// The finished log.
    pub path: PathBuf,
    /// Message count per topic (every topic of the log, zero or not).
    pub messages: BTreeMap<String, u64>,
    /// Size of the file (bytes).
    pub bytes: u64,
}

impl McapSummary {
    /// Messages written on `topic`.
    pub fn count(&self, topic: &str) -> u64 {
        self.messages.get(topic).copied().unwrap_or(0)
    }
}

/// The file under the SDK's writer: remembers the first I/O error, which
/// the SDK only logs.
struct Guarded {
    inner: BufWriter<File>,
    failed: Arc<Mutex<Option<String>>>,
}

impl Guarded {
    fn note<T>(&self, r: std::io::Result<T>) -> std::io::Result<T> {
        if let Err(e) = &r {
            if let Ok(mut f) = self.failed.lock() {
                f.get_or_insert_with(|| e.to_string());
            }
        }
        r
    }
}

impl Write for Guarded {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let r = self.inner.write(buf);
        self.note(r)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        let r = self.inner.flush();
        self.note(r)
    }
}

impl Seek for Guarded {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        let r = self.inner.seek(pos);
        self.note(r)
    }
}

/// An MCAP session log being written.
pub struct McapLog {
    path: PathBuf,
    partial: PathBuf,
    handle: McapWriterHandle<Guarded>,
    failed: Arc<Mutex<Option<String>>>,
    channels: SessionChannels,
    _context: Arc<Context>,
    last_flush_ns: Option<u64>,
}

/// `PATH.partial`.
pub fn partial_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".partial");
    PathBuf::from(s)
}

impl McapLog {
    /// [`McapLog::create_robot`] on the UR5 + Adapt Hand.
    pub fn create(path: &Path, scene: SceneSpec, side: Side) -> Result<Self, McapLogError> {
        Self::create_robot(path, &UR5_ADAPT_HAND, scene, side)
    }

    /// Starts a log at `path` (written to `PATH.partial` until
    /// [`McapLog::finish`]) of a session of `scene` on `robot` driven by the
    /// operator's `side` hand. Refuses when `PATH` or `PATH.partial` exists.
    pub fn create_robot(
        path: &Path,
        robot: &'static RobotTable,
        scene: SceneSpec,
        side: Side,
    ) -> Result<Self, McapLogError> {
        let shown = path.display().to_string();
        if path.exists() {
            return Err(McapLogError::Exists(shown));
        }
        let partial = partial_path(path);
        let file = match OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&partial)
        {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                return Err(McapLogError::PartialExists(partial.display().to_string()))
            }
            Err(e) => {
                return Err(McapLogError::Io {
                    path: partial.display().to_string(),
                    message: e.to_string(),
                })
            }
        };
        let merr = |message: String| McapLogError::Mcap {
            path: partial.display().to_string(),
            message,
        };
        let failed = Arc::new(Mutex::new(None));
        let context = Context::new();
        let options = McapWriteOptions::new()
            .compression(Some(McapCompression::Zstd))
            .compression_threads(1)
            .profile("");
        let handle = McapWriter::with_options(options)
            .context(&context)
            .create(Guarded {
                inner: BufWriter::new(file),
                failed: failed.clone(),
            })
            .map_err(|e| merr(e.to_string()))?;
        let offset_ns = unix_minus_monotonic_ns();
        let mut metadata = BTreeMap::new();
        metadata.insert("monotonic_to_unix_ns".to_string(), offset_ns.to_string());
        metadata.insert("side".to_string(), side.to_string());
        metadata.insert(
            "scene".to_string(),
            serde_json::to_string(&scene).unwrap_or_default(),
        );
        metadata.insert("version".to_string(), env!("CARGO_PKG_VERSION").to_string());
        metadata.insert("log_format".to_string(), LOG_FORMAT.to_string());
        handle
            .write_metadata(SESSION_METADATA, metadata)
            .map_err(|e| merr(e.to_string()))?;
        let channels = SessionChannels::new(&context, robot, scene, side, offset_ns)
            .map_err(|e| merr(e.to_string()))?;
        Ok(McapLog {
            path: path.to_path_buf(),
            partial,
            handle,
            failed,
            channels,
            _context: context,
            last_flush_ns: None,
        })
    }

    /// The channels written (their robot model, time base and counts).
    pub fn channels(&self) -> &SessionChannels {
        &self.channels
    }

    /// The log time of a monotonic stamp.
    pub fn log_time(&self, monotonic_ns: u64) -> u64 {
        self.channels.log_time(monotonic_ns)
    }

    /// Unix time minus monotonic time, as used for every log time.
    pub fn monotonic_to_unix_ns(&self) -> i128 {
        self.channels.monotonic_to_unix_ns()
    }

    fn error(&self, message: String) -> McapLogError {
        McapLogError::Mcap {
            path: self.partial.display().to_string(),
            message,
        }
    }

    /// The first write error, if one happened.
    fn check(&self) -> Result<(), McapLogError> {
        let failed = self.failed.lock().ok().and_then(|f| f.clone());
        match failed {
            Some(e) => Err(self.error(e)),
            None => Ok(()),
        }
    }

    /// Logs step message `s` on every channel (see
    /// [`SessionChannels::step`]), closing the chunk when a second of log
    /// time has passed since the last.
    pub fn step(&mut self, s: &StepMsg, robot: Option<&RobotView>) -> Result<(), McapLogError> {
        let t = self.channels.step(s, robot);
        let due = match self.last_flush_ns {
            None => {
                self.last_flush_ns = Some(t);
                false
            }
            Some(last) => t.saturating_sub(last) >= FLUSH_EVERY_NS,
        };
        if due {
            self.last_flush_ns = Some(t);
            let flushed = self.handle.flush();
            self.check()?;
            flushed.map_err(|e| self.error(e.to_string()))?;
        }
        self.check()
    }

    /// Writes the summary, closes and fsyncs the file and renames it from
    /// `PATH.partial` to `PATH` (refusing if `PATH` appeared meanwhile),
    /// then fsyncs the folder so the rename survives a power cut.
    pub fn finish(self) -> Result<McapSummary, McapLogError> {
        let McapLog {
            path,
            partial,
            handle,
            failed,
            channels,
            ..
        } = self;
        let merr = |message: String| McapLogError::Mcap {
            path: partial.display().to_string(),
            message,
        };
        let closed = handle.close();
        if let Some(e) = failed.lock().ok().and_then(|f| f.clone()) {
            return Err(merr(e));
        }
        let guarded = closed.map_err(|e| merr(e.to_string()))?;
        let ioerr = |p: &Path| {
            let p = p.display().to_string();
            move |e: std::io::Error| McapLogError::Io {
                path: p,
                message: e.to_string(),
            }
        };
        let file = guarded
            .inner
            .into_inner()
            .map_err(|e| ioerr(&partial)(e.into_error()))?;
        file.sync_all().map_err(ioerr(&partial))?;
        drop(file);
        // A hard link does not replace an existing file, so a `PATH` that
        // appeared since create() is never clobbered.
        match std::fs::hard_link(&partial, &path) {
            Ok(()) => std::fs::remove_file(&partial).map_err(ioerr(&partial))?,
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                return Err(McapLogError::Exists(format!(
                    "{} (the log stays at {})",
                    path.display(),
                    partial.display()
                )))
            }
            Err(_) => {
                // Filesystems without hard links: check, then rename.
                if path.exists() {
                    return Err(McapLogError::Exists(format!(
                        "{} (the log stays at {})",
                        path.display(),
                        partial.display()
                    )));
                }
                std::fs::rename(&partial, &path).map_err(ioerr(&path))?;
            }
        }
        // The new name is durable only once its folder is.
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        std::fs::File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(ioerr(dir))?;
        let bytes = std::fs::metadata(&path).map_err(ioerr(&path))?.len();
        Ok(McapSummary {
            path,
            messages: channels.counts(),
            bytes,
        })
    }
}
