//! dexbridge: the application library behind the `dexbridge` binary.
//!
//! It owns the rapier3d simulator of the UR5 + Adapt Hand and its tasks
//! ([`sim`]) and the scripted expert ([`expert`]). Kinematics, the robot's
//! joint table and the teleop pipeline live in the `dexbridge-bridge` crate;
//! the HDF5 episode format lives in `dexbridge-datasets`.

pub mod expert;
pub mod metrics;
pub mod record;
pub mod sim;
pub mod teleop;
pub mod train;
