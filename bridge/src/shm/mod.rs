//! The shared-memory side of the pipeline: iceoryx2 services for tracking
//! frames, joint commands and simulator steps, typed endpoints over them,
//! and the clean-up of resources that dead nodes left behind.
//!
//! Control signals (episode resets, clock ticks, the end of a session) and
//! step outcomes travel as `u32` fields of the messages; [`StepKind`] and
//! the flag sets ([`FrameFlags`], [`CommandFlags`], [`StepFlags`]) are the
//! typed views to read and write them.
//!
//! Stages re-check every message they read ([`check`]): a message that is
//! not finite, in range and known is dropped and counted, never used.
//!
//! A subscriber either sleeps on its topic's event ([`Subscriber::wait`]) or
//! busy-waits a bounded moment ([`Subscriber::spin_until`]).
//!
//! Service names are `dexbridge/<session>/<topic>`, so several sessions can
//! run side by side. Every opener uses the same quality-of-service settings
//! ([`Topic::settings`]), which iceoryx2 requires for a service to be shared.

pub mod check;
mod flags;
pub mod payload;

use std::time::Duration;

use iceoryx2::node::NodeCleanupFailure;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

pub use check::{Fault, FaultCounts};
pub use payload::{
    targets_from, CommandFlags, CommandMsg, FrameFlags, FrameMsg, HandMsg, PipelineMsg, StepFlags,
    StepKind, StepMsg, Targets, ACTION_CAPACITY,
};

/// Errors of the shared-memory layer.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ShmError {
    /// An iceoryx2 call failed.
    #[error("iceoryx2: {what}: {detail}")]
    Iceoryx {
        /// What was being done.
        what: String,
        /// iceoryx2's error.
        detail: String,
    },
}

fn iox<E: std::fmt::Debug>(what: impl Into<String>) -> impl FnOnce(E) -> ShmError {
    let what = what.into();
    move |e| ShmError::Iceoryx {
        what,
        detail: format!("{e:?}"),
    }
}

/// The three topics of the pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Topic {
    /// Validated tracking frames ([`FrameMsg`]), source to retarget.
    Frames,
    /// Joint commands ([`CommandMsg`]), retarget to sim.
    Commands,
    /// Simulator steps ([`StepMsg`]), sim to recorder (and to the source and
    /// retargeter, which follow episodes and simulated time).
    Steps,
}

/// Quality-of-service settings of a topic.
#[derive(Debug, Clone, Copy)]
pub struct TopicSettings {
    /// Samples a subscriber can queue.
    pub buffer: usize,
    /// Subscribers allowed.
    pub max_subscribers: usize,
    /// Publishers allowed.
    pub max_publishers: usize,
}

impl Topic {
    /// The last path element of the service name.
    pub fn name(self) -> &'static str {
        match self {
            Topic::Frames => "frames",
            Topic::Commands => "commands",
            Topic::Steps => "steps",
        }
    }

    /// Settings every opener uses. Frames and commands are "newest wins"
    /// (small queues that overwrite the oldest); steps queue 40 s of
    /// control so the recorder never loses one while it writes a file.
    pub fn settings(self) -> TopicSettings {
        match self {
            Topic::Frames | Topic::Commands => TopicSettings {
                buffer: 16,
                max_subscribers: 8,
                max_publishers: 2,
            },
            Topic::Steps => TopicSettings {
                buffer: 4096,
                max_subscribers: 8,
                max_publishers: 2,
            },
        }
    }

    /// The service name of this topic in `session`.
    pub fn service_name(self, session: &str) -> String {
        format!("dexbridge/{session}/{}", self.name())
    }
}

/// iceoryx2 logs a warning for its missing optional config file on every
/// start; keep its console output to real errors.
fn quiet_iceoryx2() {
    set_log_level(LogLevel::Error);
}

/// How long [`ShmNode::clean_dead_nodes`] waits for another process to
/// finish cleaning up a dead node (it takes a few milliseconds).
const CLEANUP_WAIT: Duration = Duration::from_secs(1);

/// Node names are `dexbridge-<session>-<stage>`.
const NODE_PREFIX: &str = "dexbridge-";

/// One stage's node as a listing shows it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StageNode {
    /// The stage's name (`source`, `retarget`, ...).
    pub stage: String,
    /// The node's machine-wide unique id: a stage started again is a new node.
    pub id: u128,
    /// Whether its process is alive. A dead one was killed without leaving
    /// the session, or is a node that another process is cleaning up.
    pub alive: bool,
}

/// A pipeline node: one per stage (and per thread: iceoryx2's `ipc` ports
/// stay on the thread that made them).
pub struct ShmNode {
    node: Node<ipc::Service>,
    session: String,
}

impl ShmNode {
    /// Creates the node `name` of `session` (no signal handler of its own:
    /// the binary handles Ctrl-C).
    pub fn new(session: &str, name: &str) -> Result<Self, ShmError> {
        quiet_iceoryx2();
        let node_name = NodeName::new(&format!("{NODE_PREFIX}{session}-{name}"))
            .map_err(iox(format!("node name `{name}`")))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(iox("creating a node"))?;
        Ok(ShmNode {
            node,
            session: session.to_string(),
        })
    }

    /// Removes the resources of nodes whose process died (a killed stage),
    /// waiting up to [`CLEANUP_WAIT`] for a node that another process is
    /// cleaning up (every stage starting at once tries), so that none is
    /// still listed dead when this returns; returns how many are gone.
    pub fn clean_dead_nodes() -> Result<usize, ShmError> {
        quiet_iceoryx2();
        let mut dead = Vec::new();
        Node::<ipc::Service>::list(Config::global_config(), |state| {
            if let NodeState::Dead(view) = state {
                dead.push(view);
            }
            CallbackProgression::Continue
        })
        .map_err(iox("listing nodes"))?;
        let mut cleaned = 0;
        for view in dead {
            match view.blocking_remove_stale_resources(CLEANUP_WAIT) {
                Ok(()) => cleaned += 1,
                Err(NodeCleanupFailure::AnotherInstanceIsCleaningUpTheNode) => tracing::warn!(
                    "another process has been cleaning up a dead node for over {CLEANUP_WAIT:?}"
                ),
                // Remains iceoryx2 cannot take apart (a node killed while it
                // was being created leaves a directory without its details)
                // harm no session, and would warn on every start: debug only.
                Err(e) => tracing::debug!("could not clean a dead node's resources: {e:?}"),
            }
        }
        Ok(cleaned)
    }

    /// The nodes of `session`'s stages that a listing of the machine's
    /// iceoryx2 nodes shows.
    pub fn session_stages(session: &str) -> Result<Vec<StageNode>, ShmError> {
        use iceoryx2::node::NodeView;
        quiet_iceoryx2();
        let prefix = format!("{NODE_PREFIX}{session}-");
        let mut stages = Vec::new();
        Node::<ipc::Service>::list(Config::global_config(), |state| {
            let (id, details, alive) = match &state {
                NodeState::Alive(v) => (v.id(), v.details(), true),
                NodeState::Dead(v) => (v.id(), v.details(), false),
                NodeState::Inaccessible(_) | NodeState::Undefined(_) => {
                    return CallbackProgression::Continue
                }
            };
            if let Some(stage) = details
                .as_ref()
                .and_then(|d| d.name().as_str().strip_prefix(&prefix).map(str::to_string))
            {
                stages.push(StageNode {
                    stage,
                    id: id.value(),
                    alive,
                });
            }
            CallbackProgression::Continue
        })
        .map_err(iox("listing nodes"))?;
        Ok(stages)
    }

    fn service<T: std::fmt::Debug + ZeroCopySend + 'static>(
        &self,
        topic: Topic,
    ) -> Result<PortFactory<ipc::Service, T, ()>, ShmError> {
        let name = topic.service_name(&self.session);
        let s = topic.settings();
        let service_name =
            ServiceName::new(&name).map_err(iox(format!("service name `{name}`")))?;
        self.node
            .service_builder(&service_name)
            .publish_subscribe::<T>()
            .history_size(0)
            .subscriber_max_buffer_size(s.buffer)
            .enable_safe_overflow(true)
            .max_subscribers(s.max_subscribers)
            .max_publishers(s.max_publishers)
            .open_or_create()
            .map_err(iox(format!("opening service `{name}`")))
    }

    /// The event service beside `topic`: publishers notify it after each
    /// send so subscribers can sleep until data arrives instead of polling.
    fn event(&self, topic: Topic) -> Result<EventFactory<ipc::Service>, ShmError> {
        let name = format!("{}/event", topic.service_name(&self.session));
        let service_name =
            ServiceName::new(&name).map_err(iox(format!("service name `{name}`")))?;
        self.node
            .service_builder(&service_name)
            .event()
            .max_notifiers(4)
            .max_listeners(16)
            .open_or_create()
            .map_err(iox(format!("opening event service `{name}`")))
    }

    /// A publisher on `topic`.
    pub fn publisher<T: std::fmt::Debug + ZeroCopySend + Copy + 'static>(
        &self,
        topic: Topic,
    ) -> Result<Publisher<T>, ShmError> {
        let service = self.service::<T>(topic)?;
        let port = service
            .publisher_builder()
            .create()
            .map_err(iox(format!("publisher on `{}`", topic.name())))?;
        let event = self.event(topic)?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(iox(format!("notifier on `{}`", topic.name())))?;
        Ok(Publisher {
            port,
            notifier,
            _service: service,
            _event: event,
        })
    }

    /// A subscriber on `topic`.
    pub fn subscriber<T: std::fmt::Debug + ZeroCopySend + Copy + 'static>(
        &self,
        topic: Topic,
    ) -> Result<Subscriber<T>, ShmError> {
        let service = self.service::<T>(topic)?;
        let port = service
            .subscriber_builder()
            .buffer_size(topic.settings().buffer)
            .create()
            .map_err(iox(format!("subscriber on `{}`", topic.name())))?;
        let event = self.event(topic)?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(iox(format!("listener on `{}`", topic.name())))?;
        Ok(Subscriber {
            port,
            listener,
            _service: service,
            _event: event,
        })
    }
}

/// A typed publisher.
pub struct Publisher<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> {
    port: IoxPublisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    _service: PortFactory<ipc::Service, T, ()>,
    _event: EventFactory<ipc::Service>,
}

impl<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> Publisher<T> {
    /// Sends a copy of `value` into shared memory and wakes the subscribers.
    pub fn send(&self, value: T) -> Result<(), ShmError> {
        let sample = self.port.loan_uninit().map_err(iox("loaning a sample"))?;
        sample
            .write_payload(value)
            .send()
            .map_err(iox("sending a sample"))?;
        self.notifier
            .notify()
            .map_err(iox("notifying subscribers"))?;
        Ok(())
    }

    /// Subscribers currently connected to the topic (from any process).
    pub fn subscriber_count(&self) -> usize {
        use iceoryx2::service::port_factory::PortFactory as _;
        self._service.dynamic_config().number_of_subscribers()
    }
}

/// A typed subscriber.
pub struct Subscriber<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> {
    port: IoxSubscriber<ipc::Service, T, ()>,
    listener: Listener<ipc::Service>,
    _service: PortFactory<ipc::Service, T, ()>,
    _event: EventFactory<ipc::Service>,
}

impl<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> Subscriber<T> {
    /// The oldest queued message, if any.
    pub fn recv(&self) -> Result<Option<T>, ShmError> {
        Ok(self
            .port
            .receive()
            .map_err(iox("receiving a sample"))?
            .map(|s| *s))
    }

    /// Whether a message is queued.
    pub fn has_samples(&self) -> Result<bool, ShmError> {
        self.port.has_samples().map_err(iox("checking for samples"))
    }

    /// Busy-waits until a message is queued or the monotonic clock reads
    /// `deadline_ns`; returns whether one is queued. No system call: a
    /// message published meanwhile is seen within a microsecond, where a
    /// sleeping subscriber takes the event's wake-up.
    pub fn spin_until(&self, deadline_ns: u64) -> Result<bool, ShmError> {
        let mut error = None;
        let queued = crate::clock::spin_until_ns(deadline_ns, || match self.has_samples() {
            Ok(q) => q,
            Err(e) => {
                error = Some(e);
                true
            }
        });
        match error {
            Some(e) => Err(e),
            None => Ok(queued),
        }
    }

    /// Sleeps until a publisher signals new data or `timeout` passes
    /// (returns at once when data is already queued).
    ///
    /// It polls the listener's file descriptor with `ppoll`, whose timeout
    /// has nanosecond resolution: iceoryx2's own `timed_wait` can overshoot
    /// a short timeout by several milliseconds, which a 10 ms control loop
    /// cannot afford.
    pub fn wait(&self, timeout: Duration) -> Result<(), ShmError> {
        if !self.has_samples()? {
            // SAFETY: the descriptor belongs to the listener, which outlives this call.
            let fd = unsafe { self.listener.file_descriptor().native_handle() };
            let mut pfd = libc::pollfd {
                fd,
                events: libc::POLLIN,
                revents: 0,
            };
            let ts = libc::timespec {
                tv_sec: timeout.as_secs() as libc::time_t,
                tv_nsec: timeout.subsec_nanos() as libc::c_long,
            };
            // SAFETY: one valid pollfd, a valid timespec, no signal mask.
            let rc = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
            if rc < 0 {
                let e = std::io::Error::last_os_error();
                if e.kind() != std::io::ErrorKind::Interrupted {
                    return Err(ShmError::Iceoryx {
                        what: "waiting for data".into(),
                        detail: e.to_string(),
                    });
                }
            }
        }
        self.listener
            .try_wait(|_| {})
            .map_err(iox("draining events"))?;
        Ok(())
    }

    /// Drains the queue and returns the newest message, if any.
    pub fn recv_latest(&self) -> Result<Option<T>, ShmError> {
        let mut latest = None;
        while let Some(v) = self.recv()? {
            latest = Some(v);
        }
        Ok(latest)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_cross_a_service_in_order() {
        let session = format!("unit-{}", std::process::id());
        let a = ShmNode::new(&session, "a").expect("node");
        let b = ShmNode::new(&session, "b").expect("node");
        let sub = b.subscriber::<FrameMsg>(Topic::Frames).expect("sub");
        let publ = a.publisher::<FrameMsg>(Topic::Frames).expect("pub");
        for i in 1..=3 {
            publ.send(FrameMsg {
                seq: i,
                ..FrameMsg::EMPTY
            })
            .expect("send");
        }
        assert_eq!(sub.recv().expect("recv").map(|f| f.seq), Some(1));
        assert_eq!(sub.recv_latest().expect("recv").map(|f| f.seq), Some(3));
        assert!(sub.recv().expect("recv").is_none());
    }

    #[test]
    fn a_spinning_subscriber_sees_a_sample_published_meanwhile_and_gives_up_at_its_deadline() {
        use crate::clock::now_ns;
        let session = format!("unit-spin-{}", std::process::id());
        let b = ShmNode::new(&session, "b").expect("node");
        let sub = b.subscriber::<FrameMsg>(Topic::Frames).expect("sub");
        // Nothing published: it spins to its deadline and says so.
        let t0 = now_ns();
        assert!(!sub.spin_until(t0 + 2_000_000).expect("spin"));
        assert!(now_ns() >= t0 + 2_000_000);
        // A publisher in another thread (its own node: ports stay on their thread).
        let publisher = std::thread::spawn({
            let session = session.clone();
            move || {
                let a = ShmNode::new(&session, "a").expect("node");
                let publ = a.publisher::<FrameMsg>(Topic::Frames).expect("pub");
                std::thread::sleep(std::time::Duration::from_millis(20));
                publ.send(FrameMsg {
                    seq: 7,
                    ..FrameMsg::EMPTY
                })
                .expect("send");
                // Keep the port until the sample was read.
                std::thread::sleep(std::time::Duration::from_millis(500));
            }
        });
        assert!(sub.spin_until(now_ns() + 5_000_000_000).expect("spin"));
        assert_eq!(sub.recv().expect("recv").map(|f| f.seq), Some(7));
        publisher.join().expect("publisher");
    }
}
