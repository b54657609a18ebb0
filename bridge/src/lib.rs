//! dexbridge-bridge: the robot side of the teleop bridge.
//!
//! It owns the joint table of the UR5 + Adapt Hand ([`robot`]) and its
//! kinematics ([`kinematics`]): the URDF model, forward kinematics of the arm
//! and fingertips, and the UR5's analytic inverse kinematics.
//! Tracking frames, their wire encodings and validation are in [`tracking`].

pub mod kinematics;
pub mod robot;
pub mod tracking;
