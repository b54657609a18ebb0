//! What every stage loop shares: its iceoryx2 node, the thread's scheduling,
//! the session's requests (stop, re-calibrate, pause, restart) and live
//! status, typed ports that number,
//! stamp, time and check the messages crossing them (a message that fails
//! [`dexbridge_bridge::shm::check`] is dropped and counted), the verdict of
//! the watch on the other stages' processes ([`super::peers`]), and the
//! stage's latency histograms.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::Result;
use dexbridge_bridge::clock::{now_ns, set_realtime_priority, set_timer_slack_ns};
use dexbridge_bridge::latency::LatencySet;
use dexbridge_bridge::shm::{
    Fault, FaultCounts, PipelineMsg, Publisher, ShmNode, Subscriber, Topic,
};

use super::peers::PeerWatch;
use crate::teleop::live::LiveStatus;
use crate::teleop::{SessionConfig, SessionControl};

/// The shortest interval between two warnings about dropped messages.
const WARN_EVERY: Duration = Duration::from_secs(1);

/// How a stage's thread is scheduled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Scheduling {
    /// At the session's real-time priority ([`SessionConfig::rt_priority`]),
    /// when one was asked for.
    Realtime,
    /// At normal priority (a stage that writes files).
    Normal,
}

/// Whether a stage loop goes on after a step of it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Flow {
    /// Go on.
    Continue,
    /// The session ended.
    End,
    /// Start the episode in progress again (the operator asked).
    Restart,
}

/// One stage's share of a session: its configuration, node and requests,
/// and the latency it measured.
pub(super) struct Harness<'a> {
    /// The session's configuration.
    pub cfg: &'a SessionConfig,
    control: &'a SessionControl,
    name: &'static str,
    node: ShmNode,
    /// Latency histograms of the stage (hops are recorded by [`Harness::receive`]).
    latency: LatencySet,
    /// Messages dropped, by fault.
    rejected: FaultCounts,
    last_warning: Option<Instant>,
    /// The watch on the other stages' processes, when they are watched.
    peers: Option<PeerWatch>,
}

impl<'a> Harness<'a> {
    /// Opens the node `name` of the session, schedules the calling thread
    /// (its timer slack set to 1 ns: timed waits end when asked) and, when
    /// the stages are separate processes, starts watching the others.
    pub fn open(
        cfg: &'a SessionConfig,
        control: &'a SessionControl,
        name: &'static str,
        scheduling: Scheduling,
    ) -> Result<Self> {
        let node = ShmNode::new(&cfg.session, name)?;
        if let Err(e) = set_timer_slack_ns(1) {
            tracing::debug!("{name}: timer slack left as it was ({e})");
        }
        if scheduling == Scheduling::Realtime && cfg.rt_priority > 0 {
            if let Err(e) = set_realtime_priority(cfg.rt_priority) {
                tracing::warn!(
                    "{name}: no real-time priority {} ({e}); running at normal priority",
                    cfg.rt_priority
                );
            }
        }
        let peers = if control.watch_peers {
            Some(PeerWatch::start(&cfg.session, name)?)
        } else {
            None
        };
        Ok(Harness {
            cfg,
            control,
            name,
            node,
            latency: LatencySet::default(),
            rejected: FaultCounts::default(),
            last_warning: None,
            peers,
        })
    }

    /// Whether the session was asked to end.
    pub fn stop_requested(&self) -> bool {
        self.control.stop.load(Ordering::Relaxed)
    }

    /// Whether the stage goes on: `false` once the session was asked to
    /// end. When the session's stages are separate processes, an error once
    /// the watch found another stage's process dead or gone.
    pub fn proceed(&mut self) -> Result<bool> {
        if self.stop_requested() {
            return Ok(false);
        }
        if let Some(lost) = self.peers.as_ref().and_then(PeerWatch::lost) {
            return Err(lost.into());
        }
        Ok(true)
    }

    /// Whether a re-calibration was asked for since the last call (taking
    /// the request).
    pub fn take_recalibration_request(&self) -> bool {
        self.control.recalibrate.swap(false, Ordering::Relaxed)
    }

    /// Whether the operator paused the session (the robot holds).
    pub fn paused(&self) -> bool {
        self.control.pause.load(Ordering::Relaxed)
    }

    /// Whether a restart of the episode was asked for since the last call
    /// (taking the request).
    pub fn take_restart_request(&self) -> bool {
        self.control.restart_episode.swap(false, Ordering::Relaxed)
    }

    /// The session's live status, which the stage keeps up to date.
    pub fn live(&self) -> &'a LiveStatus {
        &self.control.live
    }

    /// A subscription to `topic`; `hop` names the latency interval from a
    /// message's publication to its receipt, when the stage measures it.
    pub fn inbox<T: PipelineMsg>(
        &self,
        topic: Topic,
        hop: Option<&'static str>,
    ) -> Result<Inbox<T>> {
        Ok(Inbox {
            port: self.node.subscriber(topic)?,
            topic,
            hop,
        })
    }

    /// A publisher on `topic`.
    pub fn outbox<T: PipelineMsg>(&self, topic: Topic) -> Result<Outbox<T>> {
        Ok(Outbox {
            port: self.node.publisher(topic)?,
            seq: 0,
        })
    }

    /// The oldest message queued in `inbox` that passes its check, if any,
    /// its hop timed; the ones before it that failed are dropped and counted.
    pub fn receive<T: PipelineMsg>(&mut self, inbox: &Inbox<T>) -> Result<Option<T>> {
        while let Some(m) = inbox.port.recv()? {
            if let Some(hop) = inbox.hop {
                self.latency.record_between(hop, m.published_ns(), now_ns());
            }
            match m.check() {
                Ok(()) => return Ok(Some(m)),
                Err(fault) => self.reject(inbox.topic, fault),
            }
        }
        Ok(None)
    }

    /// Counts a message of `topic` the stage dropped for `fault`, with a
    /// warning at most every [`WARN_EVERY`].
    pub fn reject(&mut self, topic: Topic, fault: Fault) {
        self.rejected.add(fault);
        if self.last_warning.is_none_or(|t| t.elapsed() > WARN_EVERY) {
            self.last_warning = Some(Instant::now());
            tracing::warn!(
                "{}: dropped a message on `{}`: {fault} ({} dropped so far)",
                self.name,
                topic.name(),
                self.rejected.total()
            );
        }
    }

    /// The messages dropped so far, by fault.
    pub fn rejected(&self) -> FaultCounts {
        self.rejected
    }

    /// Records `end_ns - start_ns` under `interval` (nothing when `start_ns` is 0).
    pub fn record(&mut self, interval: &'static str, start_ns: u64, end_ns: u64) {
        self.latency.record_between(interval, start_ns, end_ns);
    }

    /// The latency histograms recorded so far, leaving none.
    pub fn take_latency(&mut self) -> LatencySet {
        std::mem::take(&mut self.latency)
    }
}

/// A typed subscription of a stage.
pub(super) struct Inbox<T: PipelineMsg> {
    port: Subscriber<T>,
    topic: Topic,
    hop: Option<&'static str>,
}

impl<T: PipelineMsg> Inbox<T> {
    /// Sleeps until a message arrives or `timeout` passes.
    pub fn wait(&self, timeout: Duration) -> Result<()> {
        Ok(self.port.wait(timeout)?)
    }

    /// Sleeps until a message arrives or the monotonic clock reads `until_ns`.
    pub fn wait_until(&self, until_ns: u64) -> Result<()> {
        self.wait(Duration::from_nanos(until_ns.saturating_sub(now_ns())))
    }

    /// Busy-waits until a message is queued or the monotonic clock reads
    /// `until_ns`.
    pub fn spin_until(&self, until_ns: u64) -> Result<()> {
        self.port.spin_until(until_ns)?;
        Ok(())
    }
}

/// A typed publisher of a stage that numbers its messages 1, 2, ...
pub(super) struct Outbox<T: PipelineMsg> {
    port: Publisher<T>,
    seq: u64,
}

impl<T: PipelineMsg> Outbox<T> {
    /// Numbers `msg`, stamps its publication time and sends it; returns it as sent.
    pub fn send(&mut self, mut msg: T) -> Result<T> {
        self.seq += 1;
        msg.stamp(self.seq, now_ns());
        self.port.send(msg)?;
        Ok(msg)
    }

    /// The number of the last message sent (0 before the first).
    pub fn last_seq(&self) -> u64 {
        self.seq
    }

    /// Subscribers connected to the topic (from any process).
    pub fn subscriber_count(&self) -> usize {
        self.port.subscriber_count()
    }
}
