//! Where every episode starts: the hand's grasp frame on `tool0` and the
//! arm configuration, solved by the UR5's analytic IK, that puts the grasp
//! centre at [`START_OFFSET`] from a cube on the task's first box.

use dexbridge_robot::joints::{ACTION_DIM, ARM_DOF};
use dexbridge_robot::kinematics::{ur5, KinematicsError};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// The grasp centre in the tool0 frame: midway between the open thumb and
/// finger pads, 3.5 cm beyond the finger knuckles.
pub const GRASP_IN_TOOL0: [f64; 3] = [0.0, -0.05225, 0.175];

/// Where the grasp centre starts relative to the cube: 12 cm behind it
/// (towards the robot) and 9 cm up, 15 cm away.
pub const START_OFFSET: [f64; 3] = [-0.12, 0.0, 0.09];

/// Hand joint targets (the 15 hand entries of an action) of the open hand.
pub const HAND_OPEN: [f32; 15] = [0.0; 15];

/// Orientation of tool0 for the side grasp: fingers pointing away from the
/// robot (tool0 z = world x), thumb on the cube's -y side, finger row
/// vertical (tool0 x = world -z, y = world y).
pub fn grasp_rotation() -> UnitQuaternion<f64> {
    let m = Matrix3::from_columns(&[
        Vector3::new(0.0, 0.0, -1.0),
        Vector3::new(0.0, 1.0, 0.0),
        Vector3::new(1.0, 0.0, 0.0),
    ]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// tool0 pose that puts the grasp centre at `g` (world) with the side-grasp orientation.
pub fn tool_pose_for_grasp(g: Vector3<f64>) -> Isometry3<f64> {
    let r = grasp_rotation();
    let offset = r * Vector3::from(GRASP_IN_TOOL0);
    Isometry3::from_parts(Translation3::from(g - offset), r)
}

/// A nominal elbow-up, wrist-down configuration the IK starts near.
pub const NOMINAL: [f64; 6] = [-0.3, -2.0, 2.0, 0.0, 1.3, -1.57];

/// Joint configuration with the grasp centre at [`START_OFFSET`] from a cube
/// centred at `cube` (world, m), and the hand open.
pub fn home_configuration(cube: [f64; 3]) -> Result<[f32; ACTION_DIM], KinematicsError> {
    let g = Vector3::from(cube) + Vector3::from(START_OFFSET);
    let q = ur5::ik_nearest(&tool_pose_for_grasp(g), &NOMINAL)?;
    let mut out = [0.0; ACTION_DIM];
    for (o, v) in out.iter_mut().zip(q) {
        *o = v as f32;
    }
    out[ARM_DOF..].copy_from_slice(&HAND_OPEN);
    Ok(out)
}
