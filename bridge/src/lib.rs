//! dexbridge-bridge: the robot side of the teleop bridge.
//!
//! It owns the joint table of the UR5 + Adapt Hand ([`robot`]) and its
//! kinematics ([`kinematics`]): the URDF model, forward kinematics of the arm
//! and fingertips, and the UR5's analytic inverse kinematics.
//! Tracking frames, their wire encodings and validation are in [`tracking`];
//! where frames come from in [`source`]; retargeting onto the robot in
//! [`retarget`]; the shared-memory services in [`shm`]; the safety hold in
//! [`safety`]; latency statistics in [`latency`]; MCAP session logs in
//! [`mcap_log`]; the monotonic clock in [`clock`].

pub mod clock;
pub mod hold;
pub mod kinematics;
pub mod latency;
pub mod mcap_log;
pub mod retarget;
pub mod robot;
pub mod safety;
pub mod shm;
pub mod source;
pub mod tracking;
