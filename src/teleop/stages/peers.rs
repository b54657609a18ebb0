//! The watch a stage of a multi-process session keeps on the other stages'
//! processes. Listing the machine's iceoryx2 nodes takes about a millisecond
//! of system calls, so it runs on a thread of its own at the lowest normal
//! priority (nice 19: still listing on a saturated machine), never inside a
//! stage's control loop: the stage only reads the verdict.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use dexbridge_bridge::clock::set_background_priority;
use dexbridge_bridge::shm::{ShmNode, StageNode};

/// How often the other stages' processes are looked at. A stage is known
/// from the first listing that shows it, so one that joins and dies within
/// one period (a `--fast` session killed in its first episode) may go
/// unnamed: the others then end on the stages that leave after it.
const PEER_CHECK_EVERY: Duration = Duration::from_millis(200);
/// How long a stage that was seen may be missing before the session ends
/// (time for the simulator's last message, published before it leaves, to
/// be read), and how long a dead node never seen alive may stay listed
/// (time for whichever process is cleaning it up to finish).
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
    /// The other stages' nodes seen alive so far: id and stage.
    seen_alive: BTreeMap<u128, String>,
    /// Since when one of them is missing.
    missing_since: Option<Instant>,
    /// Dead nodes never seen alive, and since when they are listed: the
    /// remains of an earlier session (which another process may be cleaning
    /// up right now) or a stage that died before its first listing.
    unknown_dead: BTreeMap<u128, Instant>,
}

impl PeerTracker {
    /// Takes one listing of the session's stages at `now`; `me` is the
    /// watching stage. An error once a node seen alive is dead, a dead node
    /// of a stage with no living node has been listed for [`MISSING_FOR`],
    /// or a stage seen before has been missing for as long (then naming a
    /// dead node listed, if any, as the cause).
    fn observe(&mut self, me: &str, nodes: Vec<StageNode>, now: Instant) -> Result<(), PeerLost> {
        let nodes: Vec<StageNode> = nodes.into_iter().filter(|n| n.stage != me).collect();
        let alive: BTreeSet<String> = nodes
            .iter()
            .filter(|n| n.alive)
            .map(|n| n.stage.clone())
            .collect();
        let mut unknown_dead = BTreeMap::new();
        let mut dead_stage = None;
        for n in nodes {
            if n.alive {
                self.seen_alive.insert(n.id, n.stage);
            } else if self.seen_alive.contains_key(&n.id) {
                return Err(PeerLost::Died(n.stage));
            } else if !alive.contains(&n.stage) {
                let since = self.unknown_dead.get(&n.id).copied().unwrap_or(now);
                if now.duration_since(since) > MISSING_FOR {
                    return Err(PeerLost::Died(n.stage));
                }
                unknown_dead.insert(n.id, since);
                dead_stage.get_or_insert(n.stage);
            }
        }
        self.unknown_dead = unknown_dead;
        let seen: BTreeSet<&String> = self.seen_alive.values().collect();
        let missing: Vec<&str> = seen
            .into_iter()
            .filter(|stage| !alive.contains(*stage))
            .map(String::as_str)
            .collect();
        let gone = match missing.as_slice() {
            [] => None,
            [one] => Some(format!("the {one} stage")),
            [first @ .., last] => Some(format!("the {} and {last} stages", first.join(", "))),
        };
        match gone {
            None => self.missing_since = None,
            Some(gone) => {
                let since = *self.missing_since.get_or_insert(now);
                if now.duration_since(since) > MISSING_FOR {
                    // A stage that left after another died left because it
                    // died: the dead one is named.
                    return Err(dead_stage.map_or(PeerLost::Left(gone), PeerLost::Died));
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
    if let Err(e) = set_background_priority() {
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

    /// A listing of `(stage, id, alive)` nodes.
    fn listing(nodes: &[(&str, u128, bool)]) -> Vec<StageNode> {
        nodes
            .iter()
            .map(|&(stage, id, alive)| StageNode {
                stage: stage.to_string(),
                id,
                alive,
            })
            .collect()
    }

    #[test]
    fn a_process_seen_alive_and_then_dead_is_lost_at_once() {
        let mut t = PeerTracker::default();
        let now = Instant::now();
        let all = [("sim", 1, true), ("retarget", 2, true)];
        assert_eq!(t.observe("sim", listing(&all), now), Ok(()));
        let r = t.observe(
            "sim",
            listing(&[("sim", 1, true), ("retarget", 2, false)]),
            now,
        );
        assert_eq!(r, Err(PeerLost::Died("retarget".into())));
    }

    #[test]
    fn the_remains_of_an_earlier_stage_are_not_a_loss() {
        let t0 = Instant::now();
        // Cleaned up by another process within the grace period.
        let mut t = PeerTracker::default();
        let leftover = [("sim", 1, true), ("retarget", 7, false)];
        assert_eq!(t.observe("sim", listing(&leftover), t0), Ok(()));
        let cleaned = [("sim", 1, true), ("retarget", 2, true)];
        assert_eq!(
            t.observe("sim", listing(&cleaned), t0 + MISSING_FOR / 2),
            Ok(())
        );
        assert_eq!(
            t.observe("sim", listing(&cleaned), t0 + MISSING_FOR * 3),
            Ok(())
        );
        // Still listed, beside the stage's living node.
        let mut t = PeerTracker::default();
        let both = [("retarget", 7, false), ("retarget", 2, true)];
        assert_eq!(t.observe("sim", listing(&both), t0), Ok(()));
        assert_eq!(
            t.observe("sim", listing(&both), t0 + MISSING_FOR * 3),
            Ok(())
        );
    }

    /// Observes `nodes` at `t0` and half the grace period later (both
    /// fine), then gives the verdict twice the grace period after `t0`.
    fn verdict_after_grace(
        t: &mut PeerTracker,
        nodes: &[(&str, u128, bool)],
        t0: Instant,
    ) -> Result<(), PeerLost> {
        for at in [t0, t0 + MISSING_FOR / 2] {
            assert_eq!(t.observe("sim", listing(nodes), at), Ok(()));
        }
        t.observe("sim", listing(nodes), t0 + MISSING_FOR * 2)
    }

    #[test]
    fn a_dead_node_of_a_stage_never_seen_alive_is_lost_after_the_grace_period() {
        let mut t = PeerTracker::default();
        let dead = [("sim", 1, true), ("retarget", 7, false)];
        assert_eq!(
            verdict_after_grace(&mut t, &dead, Instant::now()),
            Err(PeerLost::Died("retarget".into()))
        );
    }

    #[test]
    fn a_stage_that_left_after_another_died_names_the_dead_one() {
        let mut t = PeerTracker::default();
        let t0 = Instant::now();
        let all = [("sim", 1, true), ("source", 3, true)];
        assert_eq!(t.observe("sim", listing(&all), t0), Ok(()));
        // The source stage leaves; then a retarget node this watch never
        // saw alive is listed dead: the source left because it died.
        let alone = [("sim", 1, true)];
        assert_eq!(t.observe("sim", listing(&alone), t0), Ok(()));
        let dead = [("sim", 1, true), ("retarget", 2, false)];
        let later = t0 + MISSING_FOR / 2;
        assert_eq!(t.observe("sim", listing(&dead), later), Ok(()));
        assert_eq!(
            t.observe("sim", listing(&dead), t0 + MISSING_FOR * 11 / 10),
            Err(PeerLost::Died("retarget".into()))
        );
    }

    #[test]
    fn a_stage_seen_then_missing_is_lost_after_the_grace_period() {
        let mut t = PeerTracker::default();
        let t0 = Instant::now();
        let all = [
            ("sim", 1, true),
            ("retarget", 2, true),
            ("recorder", 3, true),
        ];
        assert_eq!(t.observe("sim", listing(&all), t0), Ok(()));
        assert_eq!(
            verdict_after_grace(&mut t, &[("sim", 1, true)], t0),
            Err(PeerLost::Left("the recorder and retarget stages".into()))
        );
    }

    #[test]
    fn a_stage_back_within_the_grace_period_is_not_lost() {
        let mut t = PeerTracker::default();
        let t0 = Instant::now();
        let both = [("sim", 1, true), ("retarget", 2, true)];
        let alone = [("sim", 1, true)];
        t.observe("sim", listing(&both), t0).unwrap();
        t.observe("sim", listing(&alone), t0).unwrap();
        t.observe("sim", listing(&both), t0 + MISSING_FOR / 2)
            .unwrap();
        assert_eq!(
            t.observe("sim", listing(&alone), t0 + MISSING_FOR * 2),
            Ok(()),
            "the missing clock restarts once the stage is back"
        );
    }
}
