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
mod peers;
pub mod recorder;
pub mod retarget;
mod scene;
pub mod sim;
pub mod source;
pub mod view;

use dexbridge_bridge::shm::{targets_from, Targets};

use crate::sim::{Observation, TaskKind};

pub use peers::PeerLost;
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

/// The joint positions of a flat observation of `task`
/// ([`Observation::flat_all`] order) as [`Targets`], the robot's action
/// layout, as the step messages carry it; `None` for a vector that is not
/// the task's observation.
fn joint_positions(task: TaskKind, flat: &[f32]) -> Option<Targets> {
    Observation::from_flat(task.obs_keys(), flat).map(|o| targets_from(&o.joint_positions()))
}

#[cfg(test)]
mod tests {
    use clap::ValueEnum;
    use dexbridge_bridge::shm::payload::OBS_CAPACITY;
    use dexbridge_bridge::shm::ACTION_CAPACITY;

    use crate::sim::TaskKind;

    #[test]
    fn every_tasks_observation_and_action_fit_a_step_message() {
        for task in TaskKind::value_variants() {
            let obs: usize = task.obs_keys().iter().map(|(_, n)| n).sum();
            assert!(obs <= OBS_CAPACITY, "{task}: {obs} observation values");
            assert!(task.robot().action_dim() <= ACTION_CAPACITY, "{task}");
        }
    }
}
