//! What the simulator makes of the command stream: the command the robot
//! follows and the one before it (the first-order hold's two points), the
//! newest command of any kind, and the lock-step acknowledgements.

use dexbridge_bridge::hold::{self, HoldMode, TimedTargets};
use dexbridge_bridge::shm::{CommandFlags, CommandMsg, Targets};

/// The commands the simulator received, as its control loop uses them.
#[derive(Debug, Default)]
pub(super) struct CommandStream {
    /// The newest calibrated command of the current episode: what the robot follows.
    pub latest: Option<CommandMsg>,
    /// The live command before `latest` in its episode: the first-order hold's other point.
    previous: Option<TimedTargets>,
    /// The newest command with targets, used or not (before calibration it
    /// is not): the step messages carry it, so the record and the log hold
    /// every frame.
    newest: Option<CommandMsg>,
    /// Lock-step: the newest step message the source acknowledged with a tick.
    acked: u64,
    /// Whether the source ended.
    pub source_ended: bool,
}

impl CommandStream {
    /// Takes one command received during episode `episode`.
    pub fn take(&mut self, c: CommandMsg, episode: u64) {
        let flags = c.flags();
        if flags.contains(CommandFlags::TICK) {
            self.acked = self.acked.max(c.frame.source_seq);
        }
        if flags.contains(CommandFlags::END) {
            self.source_ended = true;
        } else if !flags.contains(CommandFlags::TICK) {
            self.newest = Some(c);
            if c.episode == episode && flags.contains(CommandFlags::CALIBRATED) {
                self.previous = self.latest.filter(live).map(|p| timed(&p));
                self.latest = Some(c);
            }
        }
    }

    /// In lock-step, whether the source acknowledged step message `seq`
    /// with a tick (or ended, so no tick will come).
    pub fn acknowledged(&self, seq: u64) -> bool {
        self.acked >= seq || self.source_ended
    }

    /// Drops the commands of the episode that ended.
    pub fn forget_episode(&mut self) {
        self.latest = None;
        self.previous = None;
        self.newest = None;
    }

    /// The targets to follow at session time `now_s` in episode `episode`,
    /// sampled by the hold `mode`, with their age (s) and whether the hand
    /// behind them was tracked; `None` before the episode's first command.
    pub fn held(&self, episode: u64, now_s: f64, mode: HoldMode) -> Option<(Targets, f64, bool)> {
        self.latest
            .as_ref()
            .filter(|c| c.episode == episode)
            .map(|c| {
                let age_s = now_s - c.frame.session_time_s;
                let prev = self.previous.as_ref().filter(|_| live(c));
                (hold::sample(mode, prev, &timed(c), age_s), age_s, !live(c))
            })
    }

    /// The newest command, or [`CommandMsg::EMPTY`] before the first.
    pub fn newest_or_empty(&self) -> CommandMsg {
        self.newest.unwrap_or(CommandMsg::EMPTY)
    }
}

/// Whether a command's hand was tracked (neither frozen nor lost).
fn live(c: &CommandMsg) -> bool {
    c.flags().hand_live()
}

/// A command's targets at its frame's capture time.
fn timed(c: &CommandMsg) -> TimedTargets {
    TimedTargets {
        targets: c.targets,
        time_s: c.frame.capture_time_s,
    }
}
