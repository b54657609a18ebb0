//! Kinematics of the UR5 + Adapt Hand.
//!
//! - [`model`]: the URDF as a validated kinematic tree ([`RobotModel`]): link
//!   poses, fingertips, couplings, limits and masses.
//! - [`ur5`]: the arm alone from its DH parameters: forward kinematics, the
//!   geometric Jacobian and analytic inverse kinematics with a damped
//!   least-squares fallback.
//!
//! Everything is `f64` and expressed in `base_link` (the world frame).

mod error;
pub mod model;
pub mod ur5;

pub use error::KinematicsError;
pub use model::{Chain, Joint, JointKind, JointRole, Link, Mimic, RobotModel, EMBEDDED_URDF};
