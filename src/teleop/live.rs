//! What a running session shows while it runs: counters and states the
//! stage threads update as they go, and recent latency samples, all plain
//! atomics (relaxed stores, no locks), so the 100 Hz loop never waits for
//! a reader. The operator console ([`super::console`]) reads a
//! [`LiveSnapshot`] of them several times a second.

use std::sync::atomic::{
    AtomicBool, AtomicU32, AtomicU64, AtomicU8, AtomicUsize, Ordering::Relaxed,
};
use std::time::Duration;

use dexbridge_bridge::safety::GateState;
use dexbridge_bridge::tracking::{DropCounts, DropKind};

/// Every reason a frame is dropped, in the order the session summary lists them.
pub const DROP_KINDS: [DropKind; 12] = [
    DropKind::Malformed,
    DropKind::JointSet,
    DropKind::NonFinite,
    DropKind::NotRotation,
    DropKind::AbsurdPosition,
    DropKind::WristJump,
    DropKind::Duplicate,
    DropKind::OutOfOrder,
    DropKind::Oversized,
    DropKind::Future,
    DropKind::TimeBaseReset,
    DropKind::Late,
];

/// Samples a [`RecentSamples`] keeps: over a second's worth at 1 kHz.
const SAMPLE_SLOTS: usize = 1024;
/// Bits of a packed sample that hold its value (µs, saturating at ~16.7 s);
/// the bits above hold its time (monotonic ms).
const VALUE_BITS: u32 = 24;
const VALUE_MASK: u64 = (1 << VALUE_BITS) - 1;

/// The newest samples of one latency interval, each with its time, for a
/// percentile over the last moments. One stage thread writes (one atomic
/// add and one store per sample); any thread reads.
pub struct RecentSamples {
    /// Packed samples: time (ms) above [`VALUE_BITS`], value (µs) below; 0 is empty.
    slots: Box<[AtomicU64]>,
    /// Samples pushed so far (the next slot, modulo their number).
    next: AtomicUsize,
}

impl Default for RecentSamples {
    fn default() -> Self {
        RecentSamples {
            slots: (0..SAMPLE_SLOTS).map(|_| AtomicU64::new(0)).collect(),
            next: AtomicUsize::new(0),
        }
    }
}

impl std::fmt::Debug for RecentSamples {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecentSamples")
            .field("pushed", &self.next.load(Relaxed))
            .finish_non_exhaustive()
    }
}

impl RecentSamples {
    /// Keeps the interval `start_ns..end_ns` (monotonic ns), taken at
    /// `end_ns`; nothing when `start_ns` is 0 (unknown).
    pub fn push(&self, start_ns: u64, end_ns: u64) {
        if start_ns == 0 {
            return;
        }
        let us = (end_ns.saturating_sub(start_ns) / 1_000).min(VALUE_MASK);
        let ms = end_ns / 1_000_000;
        let i = self.next.fetch_add(1, Relaxed) % SAMPLE_SLOTS;
        self.slots[i].store((ms << VALUE_BITS) | us, Relaxed);
    }

    /// The 99th percentile (nearest rank, µs) of the samples taken within
    /// `window` before `now_ns`; `None` when there are none.
    pub fn p99_us(&self, now_ns: u64, window: Duration) -> Option<u64> {
        let now_ms = now_ns / 1_000_000;
        let from_ms = now_ms.saturating_sub(window.as_millis() as u64);
        let mut values: Vec<u64> = self
            .slots
            .iter()
            .map(|s| s.load(Relaxed))
            .filter(|&p| p != 0 && (from_ms..=now_ms).contains(&(p >> VALUE_BITS)))
            .map(|p| p & VALUE_MASK)
            .collect();
        if values.is_empty() {
            return None;
        }
        values.sort_unstable();
        // Nearest rank: the smallest value at or above 99% of the samples.
        let rank = (values.len() * 99).div_ceil(100).max(1);
        Some(values[rank - 1])
    }
}

/// The live status of one session, shared by its stage threads (each field
/// has one writer) and read by the console.
#[derive(Debug, Default)]
pub struct LiveStatus {
    /// Whether the first episode was reset.
    started: AtomicBool,
    /// Which of the session's episodes is in progress (0-based).
    episode: AtomicU64,
    /// Control steps of the episode in progress.
    episode_steps: AtomicU64,
    /// Episodes finished (by success, failure or time-out).
    finished: AtomicU64,
    /// Of those, solved.
    successes: AtomicU64,
    /// Episodes the operator abandoned and restarted.
    restarts: AtomicU64,
    /// Steps the robot held, over the session.
    hold_steps: AtomicU64,
    /// Steps spent recovering after a hold, over the session.
    recovering_steps: AtomicU64,
    /// The safety gate's state after the newest step ([`gate_code`]).
    safety: AtomicU8,
    /// Frames the validator accepted.
    frames_accepted: AtomicU64,
    /// Frames dropped, by reason ([`DROP_KINDS`] order).
    drops: [AtomicU64; DROP_KINDS.len()],
    /// Whether the wrist is calibrated for the episode in progress.
    calibrated: AtomicBool,
    /// Wrist calibrations taken (one per episode, plus re-calibrations).
    calibrations: AtomicU64,
    /// Of those, re-calibrations the operator asked for.
    recalibrations: AtomicU64,
    /// The live view's port; 0 before it started, [`VIEW_FAILED`] when it
    /// could not.
    view_port: AtomicU32,
    /// A live stream source's state: 0 not a stream, 1 up, 2 reconnecting.
    stream: AtomicU8,
    /// Times the stream was lost and reconnected.
    stream_reconnects: AtomicU64,
    /// Lateness of the 100 Hz loop's steps against their deadlines.
    pub loop_jitter: RecentSamples,
    /// From a frame's receipt to its command's publication.
    pub frame_to_command: RecentSamples,
}

/// A copy of a [`LiveStatus`] at one moment.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LiveSnapshot {
    /// Whether the first episode was reset.
    pub started: bool,
    /// Which of the session's episodes is in progress (0-based).
    pub episode: u64,
    /// Control steps of the episode in progress (10 ms each).
    pub episode_steps: u64,
    /// Episodes finished.
    pub finished: u64,
    /// Of those, solved.
    pub successes: u64,
    /// Episodes the operator abandoned and restarted.
    pub restarts: u64,
    /// Steps the robot held, over the session.
    pub hold_steps: u64,
    /// Steps spent recovering, over the session.
    pub recovering_steps: u64,
    /// The safety gate's state after the newest step (`None` before the first).
    pub safety: Option<GateState>,
    /// Frames the validator accepted.
    pub frames_accepted: u64,
    /// Frames dropped, by reason ([`DROP_KINDS`] order).
    pub drops: [u64; DROP_KINDS.len()],
    /// Whether the wrist is calibrated for the episode in progress.
    pub calibrated: bool,
    /// Wrist calibrations taken.
    pub calibrations: u64,
    /// Of those, re-calibrations the operator asked for.
    pub recalibrations: u64,
    /// The port the live view listens on, once it does.
    pub view_port: Option<u16>,
    /// Whether the live view could not start.
    pub view_failed: bool,
    /// Whether a stream source is up (`None`: not a stream).
    pub stream_connected: Option<bool>,
    /// Times the stream was lost and reconnected.
    pub stream_reconnects: u64,
    /// p99 of the loop's jitter over the window asked for (µs).
    pub loop_jitter_p99_us: Option<u64>,
    /// p99 from frame receipt to command publication over the window (µs).
    pub frame_to_command_p99_us: Option<u64>,
}

/// [`LiveStatus`]'s view port when the view could not start.
const VIEW_FAILED: u32 = u32::MAX;

/// The wire code of a gate state in [`LiveStatus`] (0 is none yet).
fn gate_code(s: GateState) -> u8 {
    match s {
        GateState::Following => 1,
        GateState::Holding => 2,
        GateState::Recovering => 3,
    }
}

impl LiveStatus {
    /// The simulator reset the session's episode `episode` (0-based; a
    /// restarted episode keeps its place).
    pub fn episode_started(&self, episode: u64) {
        self.episode.store(episode, Relaxed);
        self.episode_steps.store(0, Relaxed);
        self.started.store(true, Relaxed);
    }

    /// The simulator took a step after which the gate is in `safety`;
    /// `hold_steps` and `recovering_steps` count the session's so far.
    pub fn step_taken(&self, safety: GateState, hold_steps: u64, recovering_steps: u64) {
        self.episode_steps.fetch_add(1, Relaxed);
        self.safety.store(gate_code(safety), Relaxed);
        self.hold_steps.store(hold_steps, Relaxed);
        self.recovering_steps.store(recovering_steps, Relaxed);
    }

    /// The session's finished episodes and successes so far.
    pub fn episodes_finished(&self, finished: u64, successes: u64) {
        self.finished.store(finished, Relaxed);
        self.successes.store(successes, Relaxed);
    }

    /// The operator abandoned the episode in progress.
    pub fn episode_restarted(&self) {
        self.restarts.fetch_add(1, Relaxed);
    }

    /// The source's frames so far: accepted, and dropped by reason.
    pub fn frames(&self, accepted: u64, dropped: &DropCounts) {
        self.frames_accepted.store(accepted, Relaxed);
        for (slot, kind) in self.drops.iter().zip(DROP_KINDS) {
            slot.store(dropped.get(kind), Relaxed);
        }
    }

    /// The retargeter's calibration: whether the wrist is calibrated for
    /// the episode in progress, and the calibrations taken so far.
    pub fn calibration(&self, calibrated: bool, calibrations: u64) {
        self.calibrated.store(calibrated, Relaxed);
        self.calibrations.store(calibrations, Relaxed);
    }

    /// The retargeter took a re-calibration the operator asked for.
    pub fn recalibrated(&self) {
        self.recalibrations.fetch_add(1, Relaxed);
    }

    /// The live view listens on `port`, or (`None`) could not start.
    pub fn view_started(&self, port: Option<u16>) {
        self.view_port
            .store(port.map_or(VIEW_FAILED, u32::from), Relaxed);
    }

    /// A stream source's state: up or not (`None`: not a stream), and the
    /// reconnects so far.
    pub fn stream(&self, connected: Option<bool>, reconnects: u64) {
        let code = match connected {
            None => 0,
            Some(true) => 1,
            Some(false) => 2,
        };
        self.stream.store(code, Relaxed);
        self.stream_reconnects.store(reconnects, Relaxed);
    }

    /// The re-calibrations taken so far.
    pub fn recalibrations(&self) -> u64 {
        self.recalibrations.load(Relaxed)
    }

    /// A copy of the status now (`now_ns`, monotonic), its percentiles over
    /// the last `window`.
    pub fn snapshot(&self, now_ns: u64, window: Duration) -> LiveSnapshot {
        LiveSnapshot {
            started: self.started.load(Relaxed),
            episode: self.episode.load(Relaxed),
            episode_steps: self.episode_steps.load(Relaxed),
            finished: self.finished.load(Relaxed),
            successes: self.successes.load(Relaxed),
            restarts: self.restarts.load(Relaxed),
            hold_steps: self.hold_steps.load(Relaxed),
            recovering_steps: self.recovering_steps.load(Relaxed),
            safety: match self.safety.load(Relaxed) {
                1 => Some(GateState::Following),
                2 => Some(GateState::Holding),
                3 => Some(GateState::Recovering),
                _ => None,
            },
            frames_accepted: self.frames_accepted.load(Relaxed),
            drops: std::array::from_fn(|i| self.drops[i].load(Relaxed)),
            calibrated: self.calibrated.load(Relaxed),
            calibrations: self.calibrations.load(Relaxed),
            recalibrations: self.recalibrations.load(Relaxed),
            view_port: u16::try_from(self.view_port.load(Relaxed))
                .ok()
                .filter(|p| *p != 0),
            view_failed: self.view_port.load(Relaxed) == VIEW_FAILED,
            stream_connected: match self.stream.load(Relaxed) {
                1 => Some(true),
                2 => Some(false),
                _ => None,
            },
            stream_reconnects: self.stream_reconnects.load(Relaxed),
            loop_jitter_p99_us: self.loop_jitter.p99_us(now_ns, window),
            frame_to_command_p99_us: self.frame_to_command.p99_us(now_ns, window),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recent_samples_give_the_p99_of_the_window_only() {
        let r = RecentSamples::default();
        let now = 3_600_000_000_000; // an hour after boot
        assert_eq!(r.p99_us(now, Duration::from_secs(1)), None);
        // An old, large sample, then 100 in the last second: 1..=100 µs.
        r.push(now - 5_000_000_000, now - 4_000_000_000);
        for i in 1..=100u64 {
            let end = now - 900_000_000 + i * 1_000_000;
            r.push(end - i * 1_000, end);
        }
        assert_eq!(r.p99_us(now, Duration::from_secs(1)), Some(99));
        assert_eq!(r.p99_us(now, Duration::from_secs(10)), Some(100));
        // The unknown start (0) is no sample; the ring keeps the newest.
        r.push(0, now);
        for _ in 0..SAMPLE_SLOTS {
            r.push(now - 7_000, now);
        }
        assert_eq!(r.p99_us(now, Duration::from_secs(10)), Some(7));
    }
}
