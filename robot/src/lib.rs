//! dexbridge-robot: the robot itself, with nothing of the transport.
//!
//! It owns the joint tables ([`joints`]: the UR5 + Adapt Hand's 21 action
//! joints, the hand's couplings and fingertips, and beside them the Franka
//! Panda's joints, limits and ready pose with the Franka Hand or the Adapt
//! Hand) and the kinematics ([`kinematics`]: a URDF as a validated kinematic
//! tree, forward kinematics of the arm and fingertips, the UR5's analytic
//! inverse kinematics and the Panda's differential one). The simulator, the
//! expert and the trainers depend on this crate alone; the teleop bridge
//! (`dexbridge-bridge`) builds on it.

pub mod joints;
pub mod kinematics;
