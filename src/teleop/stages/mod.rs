//! The four stage loops of a teleop session and the harness they share.
//!
//! | stage | reads | writes | module |
//! | --- | --- | --- | --- |
//! | source | steps | frames | [`source`] |
//! | retarget | frames, steps | commands | [`retarget`] |

//! | sim | commands | steps | [`sim`] |
//! | recorder | steps | dataset, MCAP log | [`recorder`] |
//! | view (optional) | steps | the live 3D view | [`view`] |
//!
//! In `dexbridge teleop` the source and retarget stages share a thread and
//! the frames go from one to the other directly
//! ([`source::run_source_and_retarget`]).
//!
//! Each stage opens its own iceoryx2 node and ports through the
//! [`harness`], so a stage runs the same as a thread of `teleop` or as its
//! own process (`dexbridge node <stage>`), and returns its report.
//!
//! Start-up order is carried by the services themselves: the simulator
//! waits until the source, retargeter and recorder have subscribed to its
//! steps, and the source releases no frame before the first episode reset,
//! so nothing is published before its readers exist.

mod harness;
mod log;
pub mod recorder;
pub mod retarget;
mod scene;
pub mod sim;
pub mod source;
pub mod view;

use dexbridge_robot::joints::ACTION_DIM;

use crate::sim::{Observation, OBS_KEYS};

pub use harness::PeerLost;
pub use recorder::{run_recorder, EpisodeSummary, RecorderReport};
pub use retarget::{run_retarget, RetargetReport, CALIBRATION_DELAY_S};
pub use sim::{run_sim, SimReport, LOCKSTEP_TIMEOUT, STARTUP_TIMEOUT, STEP_SUBSCRIBERS};
pub use source::{
    open_source, run_source, run_source_and_retarget, validator_config, SourceReport,
};

/// Seconds of a monotonic stamp (ns).
fn seconds(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

/// The 21 joint positions of a flat observation ([`Observation::flat_all`]
/// order), as the step messages carry it.
fn joint_positions(flat: &[f32]) -> Option<[f32; ACTION_DIM]> {
    Observation::from_flat(&OBS_KEYS, flat).map(|o| ur5_targets(&o.joint_positions()))
}

/// The UR5 + Adapt Hand's 21 action values of `v` (teleop runs that robot
/// only, so `v` has 21; missing entries would be zero).
pub(crate) fn ur5_targets(v: &[f32]) -> [f32; ACTION_DIM] {
    let mut out = [0.0; ACTION_DIM];
    for (o, x) in out.iter_mut().zip(v) {
        *o = *x;
    }
    out
}
