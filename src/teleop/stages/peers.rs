//! The watch a stage of a multi-process session keeps on the other stages'
//! processes. Listing the machine's iceoryx2 nodes takes about a millisecond
//! of system calls, so it runs on a thread of its own at idle priority
//! (`SCHED_IDLE`), never inside a stage's control loop: the stage only reads
//! the verdict.

use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use dexbridge_bridge::clock::set_idle_priority;
use dexbridge_bridge::shm::ShmNode;

/// How often the other stages' processes are looked at. A stage is known
/// from the first listing that shows it, so one that joins and dies within
/// one period (a `--fast` session killed in its first episode) may go
/// unnamed: the others then end on the stages that leave after it.
const PEER_CHECK_EVERY: Duration = Duration::from_millis(200);
/// How long a stage that was seen may be missing before the session ends
/// (time for the simulator's last message, published before it leaves, to
/// be read).
const MISSING_FOR: Duration = Duration::from_millis(300);

/// Another stage is gone: the session cannot go on without it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PeerLost {
    /// Its process was killed without leaving the session.
    #[error("the {0} stage's process died")]
    Died(String),
    /// It (`the retarget stage`, or several: `the retarget and sim
    /// stages`) left the session before the simulator ended it: it failed.
    #[error("{0} left the session")]
    Left(String),
}

/// What one stage knows of the others from successive listings.
#[derive(Debug, Default)]
struct PeerTracker {
    /// The other stages seen alive so far.
    seen: BTreeSet<String>,
    /// Since when one of them is missing.
    missing_since: Option<Instant>,
}

impl PeerTracker {
    /// Takes one listing of the session's stages (name, alive) at `now`;
    /// `me` is the watching stage. An error once a stage's process is dead,
    /// or a stage seen before has been missing for [`MISSING_FOR`].
    fn observe(
        &mut self,
        me: &str,
        stages: Vec<(String, bool)>,
        now: Instant,
    ) -> Result<(), PeerLost> {
        let mut alive = BTreeSet::new();
        for (stage, is_alive) in stages.into_iter().filter(|(s, _)| s != me) {
            if !is_alive {
                return Err(PeerLost::Died(stage));
            }
            alive.insert(stage);
        }
        let missing: Vec<&str> = self.seen.difference(&alive).map(String::as_str).collect();
        let gone = match missing.as_slice() {
            [] => None,
            [one] => Some(format!("the {one} stage")),
            [first @ .., last] => Some(format!("the {} and {last} stages", first.join(", "))),
        };
        self.seen.extend(alive);
        match gone {
            None => self.missing_since = None,
            Some(gone) => {
                let since = *self.missing_since.get_or_insert(now);
                if now.duration_since(since) > MISSING_FOR {
                    return Err(PeerLost::Left(gone));
                }
            }
        }
        Ok(())
    }
}

/// A running watch on the other stages of `session`; it stops when dropped.
pub(super) struct PeerWatch {
    lost: Arc<OnceLock<PeerLost>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl PeerWatch {
    /// Starts watching the stages of `session` other than `me`, every
    /// [`PEER_CHECK_EVERY`] from now.
    pub fn start(session: &str, me: &'static str) -> Result<Self> {
        let lost = Arc::new(OnceLock::new());
        let stop = Arc::new(AtomicBool::new(false));
        let (session, lost_w, stop_w) = (session.to_string(), lost.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name(format!("{me}-peers"))
            .spawn(move || watch(&session, me, &lost_w, &stop_w))
            .with_context(|| format!("{me}: starting the watch on the other stages"))?;
        Ok(PeerWatch {
            lost,
            stop,
            thread: Some(thread),
        })
    }

    /// Why the session cannot go on, once another stage is gone.
    pub fn lost(&self) -> Option<PeerLost> {
        self.lost.get().cloned()
    }
}

impl Drop for PeerWatch {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            thread.thread().unpark();
            let _ = thread.join();
        }
    }
}

/// The watch thread: lists the session's stages until one is lost or it is
/// asked to stop.
fn watch(session: &str, me: &str, lost: &OnceLock<PeerLost>, stop: &AtomicBool) {
    if let Err(e) = set_idle_priority() {
        tracing::debug!("{me}: the watch on the other stages keeps normal priority ({e})");
    }
    let mut tracker = PeerTracker::default();
    while !stop.load(Ordering::Relaxed) {
        match ShmNode::session_stages(session) {
            Ok(stages) => {
                if let Err(e) = tracker.observe(me, stages, Instant::now()) {
                    let _ = lost.set(e);
                    return;
                }
            }
            Err(e) => tracing::debug!("{me}: could not list the session's stages: {e}"),
        }
        std::thread::park_timeout(PEER_CHECK_EVERY);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn listing(stages: &[(&str, bool)]) -> Vec<(String, bool)> {
        stages.iter().map(|(s, a)| (s.to_string(), *a)).collect()
    }

    #[test]
    fn a_dead_process_is_lost_at_once() {
        let mut t = PeerTracker::default();
        let now = Instant::now();
        let r = t.observe("sim", listing(&[("sim", true), ("retarget", false)]), now);
        assert_eq!(r, Err(PeerLost::Died("retarget".into())));
    }

    #[test]
    fn a_stage_seen_then_missing_is_lost_after_the_grace_period() {
        let mut t = PeerTracker::default();
        let t0 = Instant::now();
        let all = [("sim", true), ("retarget", true), ("recorder", true)];
        assert_eq!(t.observe("sim", listing(&all), t0), Ok(()));
        let few = [("sim", true)];
        assert_eq!(t.observe("sim", listing(&few), t0), Ok(()));
        assert_eq!(
            t.observe("sim", listing(&few), t0 + MISSING_FOR / 2),
            Ok(())
        );
        assert_eq!(
            t.observe("sim", listing(&few), t0 + MISSING_FOR * 2),
            Err(PeerLost::Left("the recorder and retarget stages".into()))
        );
    }

    #[test]
    fn a_stage_back_within_the_grace_period_is_not_lost() {
        let mut t = PeerTracker::default();
        let t0 = Instant::now();
        let both = [("sim", true), ("retarget", true)];
        t.observe("sim", listing(&both), t0).unwrap();
        t.observe("sim", listing(&[("sim", true)]), t0).unwrap();
        t.observe("sim", listing(&both), t0 + MISSING_FOR / 2)
            .unwrap();
        assert_eq!(
            t.observe("sim", listing(&[("sim", true)]), t0 + MISSING_FOR * 2),
            Ok(()),
            "the missing clock restarts once the stage is back"
        );
    }
}
