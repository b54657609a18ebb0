//! Kinematics of the UR5 + Adapt Hand and the Franka Panda variants.
//!
//! - [`model`]: a URDF as a kinematic tree validated against a joint table
//!   ([`RobotModel`]): link poses, fingertips, couplings, limits and masses.
//! - [`ur5`]: the UR5 arm alone from its DH parameters: forward kinematics,
//!   the geometric Jacobian and analytic inverse kinematics with a damped
//!   least-squares fallback.
//! - [`panda`]: the Panda arm alone from its modified DH parameters: forward
//!   kinematics, the 6x7 Jacobian and differential inverse kinematics with
//!   null-space joint centring.
//!
//! Everything is `f64` and expressed in the robot's base link (`base_link`
//! for the UR5, the world frame; `panda_link0` for the Panda).

mod error;
pub mod model;
pub mod panda;
pub mod ur5;

pub use error::KinematicsError;

use nalgebra::Isometry3;

/// Position (m) and rotation (rad) residual between two poses.
pub fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let dp = (a.translation.vector - b.translation.vector).norm();
    (dp, a.rotation.angle_to(&b.rotation))
}
pub use model::{
    embedded_urdf, Chain, Joint, JointKind, JointRole, Link, Mimic, RobotModel,
    EMBEDDED_FRANKA_ADAPT_HAND_URDF, EMBEDDED_FRANKA_URDF, EMBEDDED_URDF,
};
