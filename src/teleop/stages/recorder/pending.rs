//! Finished episodes the recorder could not write yet (a full disk, a file
//! size limit): they stay in memory, in order, and are retried every
//! [`RETRY_EVERY`]; after [`RETRY_FOR`] of failures the recorder gives up
//! and the session ends.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// How often writes of kept episodes are retried.
pub const RETRY_EVERY: Duration = Duration::from_secs(1);

/// How long writes may keep failing before the session ends.
pub const RETRY_FOR: Duration = Duration::from_secs(60);

/// What a write attempt of the kept episodes came to.
#[derive(Debug)]
pub enum Attempt<E> {
    /// Nothing was due or kept.
    Idle,
    /// Every kept episode was written: `(report index, demo number)` each.
    Written(Vec<(usize, u64)>),
    /// A write failed for the first time since the last success: the
    /// episodes are kept.
    FirstFailure(E),
    /// A write failed again; the retries go on.
    StillFailing,
    /// Writes failed for longer than [`RETRY_FOR`]: the recorder gives up.
    GiveUp(E),
}

/// Finished episodes (`T`) waiting to be written, each with its index among
/// the recorder's reported episodes.
pub struct PendingEpisodes<T> {
    episodes: VecDeque<(usize, T)>,
    failing_since: Option<Instant>,
    next_try: Option<Instant>,
}

impl<T> Default for PendingEpisodes<T> {
    fn default() -> Self {
        PendingEpisodes {
            episodes: VecDeque::new(),
            failing_since: None,
            next_try: None,
        }
    }
}

impl<T> PendingEpisodes<T> {
    /// Keeps a finished episode (report index `index`) to be written.
    pub fn push(&mut self, index: usize, episode: T) {
        self.episodes.push_back((index, episode));
    }

    /// Episodes kept.
    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    /// Whether no episode is kept.
    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    /// When the next retry is due, while writes are failing.
    pub fn next_try(&self) -> Option<Instant> {
        self.next_try.filter(|_| !self.is_empty())
    }

    /// Writes the kept episodes in order with `write` (which returns the
    /// demo number), when a write is due at `now`: at once after a success,
    /// every [`RETRY_EVERY`] while failing. An episode leaves the queue only
    /// once written.
    pub fn write_due<E>(
        &mut self,
        now: Instant,
        mut write: impl FnMut(&T) -> Result<u64, E>,
    ) -> Attempt<E> {
        if self.is_empty() || self.next_try.is_some_and(|t| now < t) {
            return Attempt::Idle;
        }
        let mut written = Vec::new();
        while let Some((index, ep)) = self.episodes.front() {
            match write(ep) {
                Ok(demo) => {
                    written.push((*index, demo));
                    self.episodes.pop_front();
                }
                Err(e) => {
                    self.next_try = Some(now + RETRY_EVERY);
                    let since = *self.failing_since.get_or_insert(now);
                    return if !written.is_empty() || since == now {
                        // Progress resets the clock of failures.
                        self.failing_since = Some(now);
                        Attempt::FirstFailure(e)
                    } else if now.duration_since(since) > RETRY_FOR {
                        Attempt::GiveUp(e)
                    } else {
                        Attempt::StillFailing
                    };
                }
            }
        }
        self.failing_since = None;
        self.next_try = None;
        Attempt::Written(written)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kept_episodes_are_retried_in_order_and_given_up_after_the_retry_window() {
        let t0 = Instant::now();
        let mut p = PendingEpisodes::default();
        p.push(0, "first");
        p.push(1, "second");
        let fail = |_: &&str| Err::<u64, &str>("disk full");
        assert!(matches!(
            p.write_due(t0, fail),
            Attempt::FirstFailure("disk full")
        ));
        assert_eq!(p.next_try(), Some(t0 + RETRY_EVERY));
        // Not due yet: nothing is tried.
        let mut tried = 0;
        let r = p.write_due(t0 + RETRY_EVERY / 2, |_| {
            tried += 1;
            Ok::<u64, &str>(9)
        });
        assert!(matches!(r, Attempt::Idle) && tried == 0);
        assert!(matches!(
            p.write_due(t0 + RETRY_EVERY, fail),
            Attempt::StillFailing
        ));
        // One write succeeds, the next fails: a first failure again.
        let mut n = 0;
        let r = p.write_due(t0 + 2 * RETRY_EVERY, |ep| {
            n += 1;
            if n == 1 {
                assert_eq!(*ep, "first");
                Ok(7)
            } else {
                Err("disk full")
            }
        });
        assert!(matches!(r, Attempt::FirstFailure(_)));
        assert_eq!(p.len(), 1);
        let late = t0 + 2 * RETRY_EVERY + RETRY_FOR + RETRY_EVERY;
        assert!(matches!(
            p.write_due(late, fail),
            Attempt::GiveUp("disk full")
        ));
        let r = p.write_due(late + RETRY_EVERY, |_| Ok::<u64, &str>(8));
        assert!(matches!(r, Attempt::Written(w) if w == [(1, 8)]));
        assert!(p.is_empty() && p.next_try().is_none());
    }
}
