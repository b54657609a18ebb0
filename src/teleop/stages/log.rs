//! The recorder's MCAP session log ([`dexbridge_bridge::mcap_log`]): each
//! step message with the robot's link poses and the cube, and the frames
//! and commands that drove the steps.

use std::path::Path;

use anyhow::{Context, Result};
use dexbridge_bridge::mcap_log::{McapLog, McapSummary, SceneSpec};
use dexbridge_bridge::shm::{StepKind, StepMsg};
use dexbridge_robot::joints::ACTION_DIM;
use dexbridge_robot::kinematics::RobotModel;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use super::joint_positions;
use crate::sim::task::{BOX_SIDE, CUBE_SIDE};
use crate::sim::TaskKind;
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
        let half = BOX_SIDE / 2.0;
        let spec = &cfg.spec;
        let scene = SceneSpec {
            boxes: spec.boxes.iter().map(|c| (*c, [BOX_SIDE; 3])).collect(),
            cube_size: CUBE_SIDE,
            target_region: (spec.kind == TaskKind::PickPlace && spec.boxes.len() > 1).then(|| {
                let b = spec.boxes[1];
                ([b[0] - half, b[0] + half], [b[1] - half, b[1] + half])
            }),
            target_z: spec.boxes.last().map_or(0.0, |b| b[2] + half),
        };
        let model = RobotModel::embedded().context("loading the robot model")?;
        let link_names = model.links().iter().map(|l| l.name.clone()).collect();
        Ok(SessionLog {
            log: McapLog::create(path, scene, cfg.side)?,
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
        let o = if s.kind() == Some(StepKind::Reset) {
            s.obs()
        } else {
            s.next_obs()
        };
        let Some(q) = joint_positions(o) else {
            return Ok(());
        };
        let a: [f64; ACTION_DIM] = q.map(f64::from);
        let poses = self
            .model
            .link_poses(&self.model.full_joint_positions(&a))?;
        let links: Vec<(&str, Isometry3<f64>)> = self
            .link_names
            .iter()
            .map(String::as_str)
            .zip(poses)
            .collect();
        // The cube's pose follows the robot's positions and velocities in the state.
        let st = s.state();
        let nd = (st.len().saturating_sub(3 + 4 + 6 + ACTION_DIM)) / 2;
        let cube = match st.get(2 * nd..2 * nd + 7) {
            Some(c) => Isometry3::from_parts(
                Translation3::new(c[0] as f64, c[1] as f64, c[2] as f64),
                UnitQuaternion::from_quaternion(Quaternion::new(
                    c[3] as f64,
                    c[4] as f64,
                    c[5] as f64,
                    c[6] as f64,
                )),
            ),
            None => Isometry3::identity(),
        };
        self.log.step(s, &links, cube)?;
        Ok(())
    }

    /// Finishes the log (see [`McapLog::finish`]).
    pub fn finish(self) -> Result<McapSummary> {
        Ok(self.log.finish()?)
    }
}
