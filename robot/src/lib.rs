//! dexbridge-robot: the robot itself, with nothing of the transport.
//!
//! It owns the joint table of the UR5 + Adapt Hand ([`joints`]: the 21
//! action joints, the hand's couplings and fingertips) and its kinematics
//! ([`kinematics`]: the URDF as a validated kinematic tree, forward
//! kinematics of the arm and fingertips, and the UR5's analytic inverse
//! kinematics). The simulator, the expert and the trainers depend on this
//! crate alone; the teleop bridge (`dexbridge-bridge`) builds on it.

pub mod joints;
pub mod kinematics;
