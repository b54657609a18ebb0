//! The simulator's clocks: simulated time, and the 100 Hz grid of step
//! deadlines on the monotonic clock that a live session keeps. Live, the
//! stage sleeps until its [`WakeLead`] before a deadline and busy-waits the
//! rest (taking commands meanwhile), so a step starts on time whether or
//! not the scheduler wakes the thread promptly (the lead adapts: a thread
//! that is woken on time, as under `SCHED_FIFO`, spins tens of µs).

use dexbridge_bridge::clock::{now_ns, sleep_until_ns, WakeLead};

use crate::sim::CONTROL_DT;
use crate::teleop::stages::seconds;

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
    /// How long before a deadline the stage asks to be woken.
    lead: WakeLead,
}

impl StepClock {
    /// A clock at simulated time 0; the grid starts with [`StepClock::start`].
    pub fn new(fast: bool) -> Self {
        StepClock {
            fast,
            sim_time: 0.0,
            deadline: 0,
            period_ns: (CONTROL_DT as f64 * 1e9) as u64,
            lead: WakeLead::default(),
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

    /// When the stage asks to be woken before the deadline (monotonic ns):
    /// the deadline less the wake lead.
    pub fn wake_at(&self) -> u64 {
        self.deadline.saturating_sub(self.lead.lead_ns())
    }

    /// Records that a wait meant to end at [`StepClock::wake_at`] ended at
    /// `woke_ns`, which adapts the lead.
    pub fn woke(&mut self, woke_ns: u64) {
        self.lead.woke(self.wake_at(), woke_ns);
    }

    /// Sleeps until the deadline (at once when the stage spun up to it);
    /// returns the moment it woke (monotonic ns).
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
