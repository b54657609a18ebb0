//! `--source zenoh[:KEY]`: frames published on a zenoh key expression
//! (default [`DEFAULT_KEY`]) in either wire encoding.
//!
//! Without a config file the session is a peer that listens on
//! `tcp/127.0.0.1:7447` only, with multicast scouting off, and whose
//! transport drops messages over [`ZENOH_MAX_MESSAGE_BYTES`]: nothing outside
//! this machine can reach it until the user says so. `--zenoh-config FILE`
//! loads a zenoh config (JSON5) instead, for other endpoints, TLS/mTLS and
//! access control; see the README's "Headset on another host".
//!
//! Samples are stamped with their arrival time in the subscriber callback
//! and queued (at most [`QUEUE_CAPACITY`]); a payload over
//! [`MAX_FRAME_BYTES`] is queued as its length only (counted `oversized`,
//! never copied). A frame that has waited in the queue longer than the
//! source's maximum age (default [`DEFAULT_MAX_QUEUE_AGE`], the safety
//! gate's tracking age) is dropped as `late` when taken out, as is one that
//! finds the queue full: a backlog of old frames is not passed on as fresh.

use std::path::Path;
use std::time::Duration;

use zenoh::bytes::ZBytes;
use zenoh::Wait;

use super::queue::{arrival_queue, ArrivalQueue};
use super::{decode_payload, FrameSource, Poll, SourceError};
use crate::clock::now_ns;
use crate::tracking::{DropCounts, FrameError, MAX_FRAME_BYTES};

/// The key frames are published on unless `zenoh:KEY` says otherwise.
pub const DEFAULT_KEY: &str = "dexbridge/tracking/frames";

/// The endpoint the default session listens on.
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

/// The default session's cap on one zenoh message (bytes,
/// `transport/link/rx/max_message_size`): twice [`MAX_FRAME_BYTES`], so
/// payloads up to it arrive and are counted as `oversized`, and bigger ones
/// are dropped by zenoh before they are reassembled.
pub const ZENOH_MAX_MESSAGE_BYTES: usize = 2 * MAX_FRAME_BYTES;

/// Frames the receive queue holds (about 2.8 s at 90 Hz).
pub const QUEUE_CAPACITY: usize = 256;

/// How long a frame may wait in the receive queue by default: the safety
/// gate's default tracking age ([`crate::safety::SafetyConfig::max_age_s`]).
pub const DEFAULT_MAX_QUEUE_AGE: Duration = Duration::from_millis(100);

fn zerr(what: &str) -> impl FnOnce(zenoh::Error) -> SourceError + '_ {
    move |e| SourceError::Zenoh(format!("{what}: {e}"))
}

/// The zenoh config of a session: `file` if given, else the local-only,
/// size-capped default.
pub fn session_config(file: Option<&Path>) -> Result<zenoh::Config, SourceError> {
    match file {
        Some(p) => zenoh::Config::from_file(p)
            .map_err(|e| SourceError::Zenoh(format!("config {}: {e}", p.display()))),
        None => {
            let mut c = zenoh::Config::default();
            let set = |c: &mut zenoh::Config, k: &str, v: &str| {
                c.insert_json5(k, v)
                    .map_err(|e| SourceError::Zenoh(format!("default config `{k}`: {e}")))
            };
            set(&mut c, "mode", "\"peer\"")?;
            set(
                &mut c,
                "listen/endpoints",
                &format!("[\"{DEFAULT_LISTEN}\"]"),
            )?;
            set(&mut c, "scouting/multicast/enabled", "false")?;
            set(
                &mut c,
                "transport/link/rx/max_message_size",
                &ZENOH_MAX_MESSAGE_BYTES.to_string(),
            )?;
            Ok(c)
        }
    }
}

/// A zenoh subscriber delivering frames.
pub struct ZenohSource {
    key: String,
    /// Payloads, or the length of one over [`MAX_FRAME_BYTES`].
    queue: ArrivalQueue<Result<ZBytes, usize>>,
    // Declared before the session so it is dropped first.
    _subscriber: zenoh::pubsub::Subscriber<()>,
    _session: zenoh::Session,
}

impl ZenohSource {
    /// Opens a session with `config` and subscribes to `key`.
    pub fn open(key: &str, config: zenoh::Config) -> Result<Self, SourceError> {
        let session = zenoh::open(config)
            .wait()
            .map_err(zerr("opening session"))?;
        let (tx, queue) = arrival_queue(QUEUE_CAPACITY, DEFAULT_MAX_QUEUE_AGE);
        let subscriber = session
            .declare_subscriber(key.to_string())
            .callback(move |sample| {
                let received_ns = now_ns();
                let bytes = sample.payload().len();
                let payload = if bytes > MAX_FRAME_BYTES {
                    Err(bytes)
                } else {
                    Ok(sample.payload().clone())
                };
                tx.push(received_ns, payload);
            })
            .wait()
            .map_err(zerr("declaring subscriber"))?;
        tracing::info!("zenoh: subscribed to `{key}` (session {})", session.zid());
        Ok(ZenohSource {
            key: key.to_string(),
            queue,
            _subscriber: subscriber,
            _session: session,
        })
    }

    /// Sets how long a frame may wait in the receive queue before it is
    /// dropped as `late` (default [`DEFAULT_MAX_QUEUE_AGE`]).
    pub fn with_max_queue_age(mut self, age: Duration) -> Self {
        self.queue.set_max_age(age);
        self
    }
}

impl FrameSource for ZenohSource {
    fn poll(&mut self, _now_s: f64, timeout: Duration) -> Result<Poll, SourceError> {
        self.queue
            .poll_frame(timeout, |item, n, _| match item {
                Ok(payload) => decode_payload(&payload.to_bytes(), n),
                Err(bytes) => Err(FrameError::Oversized {
                    bytes: *bytes,
                    limit: MAX_FRAME_BYTES,
                }),
            })
            .map_err(|_| SourceError::Zenoh("the subscriber stopped".into()))
    }

    fn decode_drops(&self) -> DropCounts {
        DropCounts {
            late: self.queue.late(),
            ..DropCounts::default()
        }
    }

    fn describe(&self) -> String {
        format!("zenoh:{}", self.key)
    }
}
