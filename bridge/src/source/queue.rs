//! The receive queue of a live source: items stamped on arrival by the
//! thread that receives them (a zenoh callback, the gRPC stream), at most a
//! capacity of them; an item that finds the queue full, or that waited
//! longer than the queue's maximum age when taken out, is counted `late`
//! and dropped, so a backlog of old frames is never passed on as fresh.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TryRecvError, TrySendError};
use std::sync::Arc;
use std::time::Duration;

use super::{Incoming, Poll};
use crate::clock::now_ns;
use crate::tracking::{FrameError, TrackingFrame};

/// An item as the receiving thread queued it.
pub(crate) struct Arrival<T> {
    /// When it arrived (monotonic ns).
    pub received_ns: u64,
    /// What arrived.
    pub item: T,
}

/// The receiving thread's end of a queue.
pub(crate) struct QueueSender<T> {
    tx: SyncSender<Arrival<T>>,
    overflowed: Arc<AtomicU64>,
}

impl<T> QueueSender<T> {
    /// Queues `item`, stamped `received_ns`; a full queue drops it (counted).
    /// False once the source has been dropped.
    pub fn push(&self, received_ns: u64, item: T) -> bool {
        match self.tx.try_send(Arrival { received_ns, item }) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) => {
                self.overflowed.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(TrySendError::Disconnected(_)) => false,
        }
    }
}

/// The source's end of a queue.
pub(crate) struct ArrivalQueue<T> {
    rx: Receiver<Arrival<T>>,
    overflowed: Arc<AtomicU64>,
    max_age_ns: u64,
    late: u64,
    /// Items taken out fresh so far.
    taken: u64,
}

/// The receiving thread stopped (its end of the queue is gone).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Disconnected;

/// A queue of `capacity` items whose items may wait `max_age`.
pub(crate) fn arrival_queue<T>(
    capacity: usize,
    max_age: Duration,
) -> (QueueSender<T>, ArrivalQueue<T>) {
    let (tx, rx) = std::sync::mpsc::sync_channel(capacity);
    let overflowed = Arc::new(AtomicU64::new(0));
    (
        QueueSender {
            tx,
            overflowed: Arc::clone(&overflowed),
        },
        ArrivalQueue {
            rx,
            overflowed,
            max_age_ns: u64::try_from(max_age.as_nanos()).unwrap_or(u64::MAX),
            late: 0,
            taken: 0,
        },
    )
}

impl<T> ArrivalQueue<T> {
    /// Sets how long an item may wait before it is dropped as late.
    pub fn set_max_age(&mut self, age: Duration) {
        self.max_age_ns = u64::try_from(age.as_nanos()).unwrap_or(u64::MAX);
    }

    /// Items dropped as late: too old when taken out, or the queue full.
    pub fn late(&self) -> u64 {
        self.late + self.overflowed.load(Ordering::Relaxed)
    }

    /// The next fresh item (see [`ArrivalQueue::next_fresh`]) as a polled
    /// frame: `decode(item, n, received_ns)` decodes the `n`-th item taken
    /// out (from 1), which arrived at `received_ns`;
    /// [`Poll::Idle`] when none came within `timeout`.
    pub fn poll_frame(
        &mut self,
        timeout: Duration,
        decode: impl FnOnce(&T, u64, u64) -> Result<TrackingFrame, FrameError>,
    ) -> Result<Poll, Disconnected> {
        let Some(arrival) = self.next_fresh(timeout)? else {
            return Ok(Poll::Idle);
        };
        self.taken += 1;
        Ok(Poll::Frame(Box::new(Incoming {
            decoded: decode(&arrival.item, self.taken, arrival.received_ns),
            received_ns: arrival.received_ns,
            due_s: None,
        })))
    }

    /// The next queued item that is not too old, waiting at most `timeout`
    /// for the first one.
    pub fn next_fresh(&mut self, timeout: Duration) -> Result<Option<Arrival<T>>, Disconnected> {
        let mut next = match self.rx.recv_timeout(timeout) {
            Ok(a) => Some(a),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => return Err(Disconnected),
        };
        while let Some(a) = next {
            if now_ns().saturating_sub(a.received_ns) <= self.max_age_ns {
                return Ok(Some(a));
            }
            self.late += 1;
            next = match self.rx.try_recv() {
                Ok(a) => Some(a),
                Err(TryRecvError::Empty) => None,
                Err(TryRecvError::Disconnected) => return Err(Disconnected),
            };
        }
        Ok(None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn old_items_and_a_full_queue_count_as_late() {
        let (tx, mut q) = arrival_queue::<u32>(2, Duration::from_millis(50));
        let now = now_ns();
        assert!(tx.push(now - 200_000_000, 1));
        assert!(tx.push(now, 2));
        assert!(tx.push(now, 3));
        assert_eq!(q.late(), 1);
        let a = q.next_fresh(Duration::ZERO).expect("open").expect("fresh");
        assert_eq!(a.item, 2);
        assert_eq!(q.late(), 2);
        assert!(q.next_fresh(Duration::ZERO).expect("open").is_none());
        drop(tx);
        assert_eq!(q.next_fresh(Duration::ZERO).err(), Some(Disconnected));
    }
}
