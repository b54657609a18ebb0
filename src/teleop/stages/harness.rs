//! What every stage loop shares: its iceoryx2 node, the thread's scheduling,
//! the session's stop and re-calibration requests, typed ports that number,
//! stamp and time the messages crossing them, and the stage's latency
//! histograms.

use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::Result;
use dexbridge_bridge::clock::{now_ns, set_realtime_priority};
use dexbridge_bridge::latency::LatencySet;
use dexbridge_bridge::shm::{PipelineMsg, Publisher, ShmNode, Subscriber, Topic};

use crate::teleop::{SessionConfig, SessionControl};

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
}

/// One stage's share of a session: its configuration, node and requests,
/// and the latency it measured.
pub(super) struct Harness<'a> {
    /// The session's configuration.
    pub cfg: &'a SessionConfig,
    control: &'a SessionControl,
    node: ShmNode,
    /// Latency histograms of the stage (hops are recorded by [`Harness::receive`]).
    latency: LatencySet,
}

impl<'a> Harness<'a> {
    /// Opens the node `name` of the session and schedules the calling thread.
    pub fn open(
        cfg: &'a SessionConfig,
        control: &'a SessionControl,
        name: &'static str,
        scheduling: Scheduling,
    ) -> Result<Self> {
        let node = ShmNode::new(&cfg.session, name)?;
        if scheduling == Scheduling::Realtime && cfg.rt_priority > 0 {
            if let Err(e) = set_realtime_priority(cfg.rt_priority) {
                tracing::warn!(
                    "{name}: no real-time priority {} ({e}); running at normal priority",
                    cfg.rt_priority
                );
            }
        }
        Ok(Harness {
            cfg,
            control,
            node,
            latency: LatencySet::default(),
        })
    }

    /// Whether the session was asked to end.
    pub fn stop_requested(&self) -> bool {
        self.control.stop.load(Ordering::Relaxed)
    }

    /// Whether a re-calibration was asked for since the last call (taking
    /// the request).
    pub fn take_recalibration_request(&self) -> bool {
        self.control.recalibrate.swap(false, Ordering::Relaxed)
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

    /// The oldest message queued in `inbox`, if any, its hop timed.
    pub fn receive<T: PipelineMsg>(&mut self, inbox: &Inbox<T>) -> Result<Option<T>> {
        let msg = inbox.port.recv()?;
        if let (Some(m), Some(hop)) = (&msg, inbox.hop) {
            self.latency.record_between(hop, m.published_ns(), now_ns());
        }
        Ok(msg)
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
    hop: Option<&'static str>,
}

impl<T: PipelineMsg> Inbox<T> {
    /// Sleeps until a message arrives or `timeout` passes.
    pub fn wait(&self, timeout: Duration) -> Result<()> {
        Ok(self.port.wait(timeout)?)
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
