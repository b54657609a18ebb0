//! The recorder's MCAP session log ([`dexbridge_bridge::mcap_log`]): every
//! step message with the task's robot and the cube it shows, and the frames
//! and commands that drove the steps.

use std::path::Path;

use anyhow::Result;
use dexbridge_bridge::mcap_log::{McapLog, McapSummary};
use dexbridge_bridge::shm::StepMsg;

use super::scene::{robot_view, scene_spec};
use crate::teleop::SessionConfig;

/// The MCAP session log of the recorder: every step (the steps queue never
/// drops, so the log is complete even in a `--fast` session), and the
/// frame and command that drove it, each logged once, when the first step
/// using it arrives (a frame superseded before any step used it is not
/// logged).
pub(super) struct SessionLog {
    log: McapLog,
    task: crate::sim::TaskKind,
}

impl SessionLog {
    /// Creates the log at `path` with the session's scene.
    pub fn open(cfg: &SessionConfig, path: &Path) -> Result<Self> {
        Ok(SessionLog {
            log: McapLog::create_robot(
                path,
                cfg.spec.kind.robot(),
                scene_spec(&cfg.spec),
                cfg.side,
            )?,
            task: cfg.spec.kind,
        })
    }

    /// Logs step message `s` with the robot and the cube it shows.
    pub fn step(&mut self, s: &StepMsg) -> Result<()> {
        let robot = robot_view(self.log.channels().model(), self.task, s)?;
        self.log.step(s, robot.as_ref())?;
        Ok(())
    }

    /// Finishes the log (see [`McapLog::finish`]).
    pub fn finish(self) -> Result<McapSummary> {
        Ok(self.log.finish()?)
    }
}
