//! The recorder's MCAP session log ([`dexbridge_bridge::mcap_log`]): each
//! step message with the robot's link poses and the cube, and the frames
//! and commands that drove the steps.

use std::path::Path;

use anyhow::{Context, Result};
use dexbridge_bridge::mcap_log::{McapLog, McapSummary};
use dexbridge_bridge::shm::{StepKind, StepMsg};
use dexbridge_robot::kinematics::RobotModel;
use nalgebra::Isometry3;

use super::scene::{scene_spec, StepPoses};
use crate::teleop::SessionConfig;

/// The MCAP session log of the recorder: every step with the robot's link
/// poses and the cube, and the frame and command that drove it (each logged
/// once, when the first step using it arrives: the steps queue never drops,
/// so the log is complete even in a `--fast` session; a frame superseded
/// before any step used it is not logged).
pub(super) struct SessionLog {
    log: McapLog,
    model: RobotModel,
    link_names: Vec<String>,
    last_frame: u64,
    last_command: u64,
}

impl SessionLog {
    /// Creates the log at `path` with the session's scene.
    pub fn open(cfg: &SessionConfig, path: &Path) -> Result<Self> {
        let model = RobotModel::embedded().context("loading the robot model")?;
        let link_names = model.links().iter().map(|l| l.name.clone()).collect();
        Ok(SessionLog {
            log: McapLog::create(path, scene_spec(&cfg.spec), cfg.side)?,
            model,
            link_names,
            last_frame: 0,
            last_command: 0,
        })
    }

    /// Logs step message `s` with the robot's link poses and the cube, and
    /// its frame and command when they are new.
    pub fn step(&mut self, s: &StepMsg) -> Result<()> {
        if s.kind() == Some(StepKind::End) {
            return Ok(());
        }
        let c = &s.command;
        if c.seq != 0 && c.frame.seq > self.last_frame {
            self.last_frame = c.frame.seq;
            self.log.frame(&c.frame)?;
        }
        if c.seq > self.last_command {
            self.last_command = c.seq;
            self.log.command(c)?;
        }
        let Some(poses) = StepPoses::of(&self.model, s)? else {
            return Ok(());
        };
        let links: Vec<(&str, Isometry3<f64>)> = self
            .link_names
            .iter()
            .map(String::as_str)
            .zip(poses.links)
            .collect();
        self.log.step(s, &links, poses.cube)?;
        Ok(())
    }

    /// Finishes the log (see [`McapLog::finish`]).
    pub fn finish(self) -> Result<McapSummary> {
        Ok(self.log.finish()?)
    }
}
