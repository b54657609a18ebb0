//! dexbridge: the application library behind the `dexbridge` binary.
//!
//! - [`sim`]: the rapier3d simulator of the UR5 + Adapt Hand, its tasks,
//!   failure modes and the environment API;
//! - [`expert`]: the scripted expert; [`record`]: episodes into datasets;
//! - [`teleop`]: a live session, its four stages and the virtual operator;
//! - [`train`]: BC, PPO and BC-PPO over one training harness, checkpoints
//!   and evaluation;
//! - [`metrics`]: success-rate statistics.
//!
//! The robot's joint table and kinematics live in `dexbridge-robot`, the
//! tracking transport and shared-memory pipeline in `dexbridge-bridge`, the
//! HDF5 episode format in `dexbridge-datasets`. Imports point down the list
//! above (teleop and train over expert and record, over sim, over metrics);
//! `tests/integration/architecture.rs` checks it.

pub mod expert;
pub mod metrics;
pub mod record;
pub mod sim;
pub mod teleop;
pub mod train;
