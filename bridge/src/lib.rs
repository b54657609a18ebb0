//! dexbridge-bridge: the teleop bridge between a hand tracker and the
//! robot (whose joint table and kinematics are in `dexbridge-robot`).
//!
//! Tracking frames, their wire encodings and validation are in [`tracking`];
//! where frames come from in [`source`]; retargeting onto the robot in
//! [`retarget`]; the shared-memory services in [`shm`]; the safety hold in
//! [`safety`]; latency statistics in [`latency`]; the channels a
//! session publishes (Foxglove SDK) in [`channels`], its MCAP log in
//! [`mcap_log`]; the targets to the real robot in [`hardware`]; the
//! monotonic clock in [`clock`].

pub mod channels;
pub mod clock;
pub mod hardware;
pub mod hold;
pub mod latency;
pub mod mcap_log;
pub mod retarget;
pub mod safety;
pub mod shm;
pub mod source;
pub mod tracking;
