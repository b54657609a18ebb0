//! The simulator's clocks: simulated time, and the 100 Hz grid of step
//! deadlines on the monotonic clock that a live session keeps.

use std::time::Duration;

use dexbridge_bridge::clock::{now_ns, sleep_until_ns};

use crate::sim::CONTROL_DT;
use crate::teleop::stages::seconds;

/// Live, the wait for commands ends this long before a deadline (ns); the
/// rest is slept precisely.
const WAKE_BEFORE_NS: u64 = 150_000;

/// Simulated time and the deadline grid of one session.
#[derive(Debug, Clone)]
pub(super) struct StepClock {
    /// Paced by simulated time (`--fast`).
    fast: bool,
    /// Simulated time at the end of the newest step, over the session (s).
    pub sim_time: f64,
    /// The next step's deadline on the grid (monotonic ns).
    pub deadline: u64,
    period_ns: u64,
}

impl StepClock {
    /// A clock at simulated time 0; the grid starts with [`StepClock::start`].
    pub fn new(fast: bool) -> Self {
        StepClock {
            fast,
            sim_time: 0.0,
            deadline: 0,
            period_ns: (CONTROL_DT as f64 * 1e9) as u64,
        }
    }

    /// Starts the grid: the first deadline is one period from now.
    pub fn start(&mut self) {
        self.deadline = now_ns() + self.period_ns;
    }

    /// Moves a deadline that already passed to now (after an episode
    /// reset, which takes longer than a period).
    pub fn catch_up(&mut self) {
        self.deadline = self.deadline.max(now_ns());
    }

    /// Moves on to the next deadline.
    pub fn next_deadline(&mut self) {
        self.deadline += self.period_ns;
    }

    /// Counts one step of simulated time.
    pub fn advance_sim_time(&mut self) {
        self.sim_time += CONTROL_DT as f64;
    }

    /// The session time of a message now: simulated time in paced replay,
    /// the monotonic clock otherwise.
    pub fn session_time(&self) -> f64 {
        if self.fast {
            self.sim_time
        } else {
            seconds(now_ns())
        }
    }

    /// How long commands can still be awaited before the deadline, or
    /// `None` when it is time to get ready for the step.
    pub fn time_to_wake(&self) -> Option<Duration> {
        let wake = now_ns() + WAKE_BEFORE_NS;
        (wake < self.deadline).then(|| Duration::from_nanos(self.deadline - wake))
    }

    /// Sleeps until the deadline; returns the moment it woke (monotonic ns).
    pub fn sleep_to_deadline(&self) -> u64 {
        sleep_until_ns(self.deadline);
        now_ns()
    }

    /// Whether a step that started at `start_ns` missed its deadline by
    /// more than a period.
    pub fn overran(&self, start_ns: u64) -> bool {
        start_ns > self.deadline + self.period_ns
    }
}
