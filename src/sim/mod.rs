//! The simulator: rapier3d scenes of the UR5 + Adapt Hand and the Franka
//! Panda (with its gripper or the Adapt Hand) built from their URDFs (a
//! kinematic arm, a multibody per finger), the tasks, and the environment
//! API that teleop, the expert and the trainers drive.

mod env;
pub mod failure;
pub mod home;
mod robot;
pub mod task;
mod vec_env;
pub mod watch;

pub use env::{
    Env, Observation, Step, StepInfo, FRANKA_LIFT_OBS_KEYS, FRANKA_REACH_OBS_KEYS, OBS_KEYS,
    SOLVER_ITERATIONS, VELOCITY_LIMIT,
};
pub use failure::FailureMode;
pub use robot::SERVO_SPEED_LIMIT;
pub use task::{
    ReachSpec, RewardKind, TaskKind, TaskSpec, CONTROL_DT, CONTROL_RATE_HZ, MAX_JOINT_SPEED,
};
pub use vec_env::{par_episodes, VecEnv};

/// Revision of the simulator's dynamics model, recorded in every dataset's
/// `env_args` and every checkpoint's sidecar: data and policies from another
/// revision met different physics. 1 was the single 28-DoF multibody
/// (datasets and checkpoints without the field); 2 is the kinematic arm and
/// wrist with one multibody per finger, at one substep.
pub const SIM_REVISION: u32 = 2;

/// Warns (one line) when `what` (a checkpoint or dataset) came from another
/// simulator revision than [`SIM_REVISION`] (`None`: written before revisions
/// were recorded, revision 1): it met different physics.
pub fn warn_other_revision(what: &str, revision: Option<u32>) {
    let revision = revision.unwrap_or(1);
    if revision != SIM_REVISION {
        tracing::warn!(
            "{what} comes from simulator revision {revision}, this simulator is revision \
             {SIM_REVISION}: its physics differ"
        );
    }
}

/// The UR5 + Adapt Hand's description shipped in the binary.
pub const URDF: &str = include_str!("../../assets/ur5_adapt_hand.urdf");

/// What can go wrong in the simulator.
#[derive(Debug, Clone, thiserror::Error)]
pub enum SimError {
    /// The URDF could not be turned into a scene.
    #[error("robot model: {0}")]
    Urdf(String),
    /// An action of the wrong length.
    #[error(
        "action has {got} values, expected {expected} (the robot's arm then hand joint targets)"
    )]
    ActionLength {
        /// Values given.
        got: usize,
        /// The robot's action width.
        expected: usize,
    },
    /// An action with NaN or infinity in it.
    #[error("action value {index} is {value}: actions must be finite joint targets in radians")]
    NonFiniteAction {
        /// Index in the action vector.
        index: usize,
        /// The offending value.
        value: f32,
    },
    /// `step` after the episode ended.
    #[error("the episode is over: call reset before stepping again")]
    EpisodeOver,
    /// The physics left the physical: non-finite values, or joints moving
    /// faster than [`MAX_JOINT_SPEED`].
    #[error("physics diverged at step {step}: {what}")]
    Diverged {
        /// Step of the episode.
        step: usize,
        /// What was out of bounds.
        what: String,
    },
    /// An observation key that does not exist.
    #[error("unknown observation key {key:?} (this task observes: {known})")]
    UnknownKey {
        /// The key asked for.
        key: String,
        /// The task's keys, comma-separated.
        known: String,
    },
}
