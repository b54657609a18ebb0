//! What a session looks like, for its channels ([`dexbridge_bridge::channels`]):
//! the scene of the task (boxes, cube size, target region) and, for each
//! step message, the robot's link poses, its measured joints and the cube's
//! pose. The channels draw the UR5 + Adapt Hand (the MCAP log and the live
//! view are for the UR5 tasks).

use anyhow::Result;
use dexbridge_bridge::channels::{RobotView, SceneSpec};
use dexbridge_bridge::shm::{StepKind, StepMsg};
use dexbridge_robot::joints::ACTION_DIM;
use dexbridge_robot::kinematics::RobotModel;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use super::joint_positions;
use crate::sim::task::{BOX_SIDE, CUBE_SIDE};
use crate::sim::{TaskKind, TaskSpec};

/// The task's scene: boxes, the cube's size and the target region.
pub(crate) fn scene_spec(spec: &TaskSpec) -> SceneSpec {
    let half = BOX_SIDE / 2.0;
    SceneSpec {
        boxes: spec.boxes.iter().map(|c| (*c, [BOX_SIDE; 3])).collect(),
        cube_size: CUBE_SIDE,
        target_region: (spec.kind == TaskKind::PickPlace && spec.boxes.len() > 1).then(|| {
            let b = spec.boxes[1];
            ([b[0] - half, b[0] + half], [b[1] - half, b[1] + half])
        }),
        target_z: spec.boxes.last().map_or(0.0, |b| b[2] + half),
    }
}

/// The robot and the cube of step message `s` of a `task` session under
/// `model` (after the step; the reset's start for a reset); `None` for the
/// end of a session or a message without a joint observation.
pub(crate) fn robot_view(
    model: &RobotModel,
    task: TaskKind,
    s: &StepMsg,
) -> Result<Option<RobotView>> {
    let o = match s.kind() {
        Some(StepKind::Reset) => s.obs(),
        Some(StepKind::Step) => s.next_obs(),
        Some(StepKind::End) | None => return Ok(None),
    };
    let Some(q) = joint_positions(task, o) else {
        return Ok(None);
    };
    let measured: [f32; ACTION_DIM] = std::array::from_fn(|i| q[i]);
    let a: [f64; ACTION_DIM] = measured.map(f64::from);
    let links = model.link_poses(&model.full_joint_positions(&a))?;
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
    Ok(Some(RobotView {
        links,
        cube,
        measured,
    }))
}
