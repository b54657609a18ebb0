//! What a session looks like, for its channels ([`dexbridge_bridge::channels`]):
//! the scene of the task (boxes, cube size, target region) and, for each
//! step message, the robot's link poses, its measured joints and the cube's
//! pose, on the task's robot (the UR5 or the Franka Panda, each with its
//! hand).

use anyhow::Result;
use dexbridge_bridge::channels::{RobotView, SceneSpec};
use dexbridge_bridge::shm::{StepKind, StepMsg};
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
/// `model`, the task's robot (after the step; the reset's start for a
/// reset); `None` for the end of a session or a message without a joint
/// observation.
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
    let dim = model.action_dim();
    let measured: Vec<f32> = q.iter().take(dim).copied().collect();
    let a: Vec<f64> = measured.iter().map(|v| f64::from(*v)).collect();
    let links = model.link_poses(&model.full_positions(&a)?)?;
    // The state: the robot's positions and velocities, the cube's pose and
    // velocities, then the commanded targets.
    let st = s.state();
    let nd = (st.len().saturating_sub(3 + 4 + 6 + dim)) / 2;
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

#[cfg(test)]
mod tests {
    use clap::ValueEnum;
    use dexbridge_bridge::shm::{StepKind, StepMsg};
    use dexbridge_robot::kinematics::RobotModel;

    use super::robot_view;
    use crate::sim::{Env, TaskKind, TaskSpec};

    #[test]
    fn every_tasks_reset_shows_its_robot_and_its_cube() {
        for &task in TaskKind::value_variants() {
            let robot = task.robot();
            let model = RobotModel::embedded_robot(robot).expect("the model");
            let mut env = Env::new(TaskSpec::new(task)).expect("the env");
            let obs = env.reset(7).expect("reset");
            let flat = obs.flat_all();
            let mut s = StepMsg {
                kind: StepKind::Reset.wire(),
                ..StepMsg::EMPTY
            };
            s.set_vectors(&flat, &flat, &env.state());
            let view = robot_view(&model, task, &s)
                .expect("a view")
                .expect("a joint observation");
            assert_eq!(view.links.len(), model.links().len(), "{task}");
            let q = obs.joint_positions();
            assert_eq!(view.measured, q[..robot.action_dim()], "{task}");
            if task.has_object() {
                let cube = obs.key("object_pos").expect("object_pos");
                let p = view.cube.translation.vector;
                let d = (0..3).map(|i| (p[i] - f64::from(cube[i])).abs());
                assert!(d.fold(0.0, f64::max) < 1e-5, "{task}: {p:?} vs {cube:?}");
            }
        }
    }
}
