//! `--source zenoh[:KEY]`: frames published on a zenoh key expression
//! (default [`DEFAULT_KEY`]) in either wire encoding.
//!
//! Without a config file the session is a peer that listens on
//! `tcp/127.0.0.1:7447` only, with multicast scouting off: nothing outside
//! this machine can reach it until the user says so. `--zenoh-config FILE`
//! loads a zenoh config (JSON5) instead, for other endpoints, TLS/mTLS and
//! access control; see the README's "Headset on another host".

use std::path::Path;
use std::time::Duration;

use zenoh::Wait;

use super::{decode_payload, FrameSource, Incoming, Poll, SourceError};
use crate::clock::now_ns;

/// The key frames are published on unless `zenoh:KEY` says otherwise.
pub const DEFAULT_KEY: &str = "dexbridge/tracking/frames";

/// The endpoint the default session listens on.
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

fn zerr(what: &str) -> impl FnOnce(zenoh::Error) -> SourceError + '_ {
    move |e| SourceError::Zenoh(format!("{what}: {e}"))
}

/// The zenoh config of a session: `file` if given, else the local-only default.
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
            Ok(c)
        }
    }
}

/// A zenoh subscriber delivering frames.
pub struct ZenohSource {
    key: String,
    // Declared before the session so it is dropped first.
    subscriber:
        zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    _session: zenoh::Session,
    received: u64,
}

impl ZenohSource {
    /// Opens a session with `config` and subscribes to `key`.
    pub fn open(key: &str, config: zenoh::Config) -> Result<Self, SourceError> {
        let session = zenoh::open(config)
            .wait()
            .map_err(zerr("opening session"))?;
        let subscriber = session
            .declare_subscriber(key.to_string())
            .wait()
            .map_err(zerr("declaring subscriber"))?;
        tracing::info!("zenoh: subscribed to `{key}` (session {})", session.zid());
        Ok(ZenohSource {
            key: key.to_string(),
            subscriber,
            _session: session,
            received: 0,
        })
    }
}

impl FrameSource for ZenohSource {
    fn poll(&mut self, _now_s: f64, timeout: Duration) -> Result<Poll, SourceError> {
        let sample = self
            .subscriber
            .recv_timeout(timeout)
            .map_err(|e| SourceError::Zenoh(format!("receiving: {e}")))?;
        let Some(sample) = sample else {
            return Ok(Poll::Idle);
        };
        let received_ns = now_ns();
        self.received += 1;
        let bytes = sample.payload().to_bytes();
        Ok(Poll::Frame(Box::new(Incoming {
            decoded: decode_payload(&bytes, self.received),
            received_ns,
            due_s: None,
        })))
    }

    fn describe(&self) -> String {
        format!("zenoh:{}", self.key)
    }
}
