//! Trainers: behavioural cloning (MSE and MLE), PPO with RSL-RL semantics
//! and the BC-PPO hybrid of the thesis (section 3.4.4, appendix B), with
//! their candle-nn models, checkpoints, evaluation in the simulator, logs
//! and plots.
//!
//! Layout of this module:
//! - [`nn`]: parameter store, MLPs with their own backward pass, the
//!   Gaussian policy, observation normalisation;
//! - [`optim`]: AdamW with gradient-norm clipping, in place on the CPU;
//! - [`demos`]: expert state-action pairs from HDF5 datasets (`mask/train`,
//!   `mask/valid`) or from the scripted expert in memory;
//! - [`checkpoint`]: safetensors weights with a JSON sidecar, and the
//!   inference-only [`checkpoint::Policy`];
//! - [`bc`], [`ppo`] (which also runs BC-PPO): the training loops;
//! - [`env`](mod@env): the vectorised environment trait PPO steps (the simulator or a
//!   toy problem);
//! - [`eval`]: success rate, episode length and failure modes in the simulator;
//! - [`log`]: the CSV log of iterations and its PNG plots;
//! - [`bench`](mod@bench): BC training throughput against PyTorch, and PPO rollout and
//!   update throughput.

pub mod bc;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod demos;
pub mod env;
pub mod eval;
pub mod log;
pub mod nn;
pub mod optim;
pub mod ppo;

pub use config::{Activation, BcConfig, BcLoss, LrSchedule, PpoConfig, Residual};

use std::path::PathBuf;

/// The thesis' 24-dimensional observation: arm joints, hand joints, cube position.
pub const DEFAULT_OBS_KEYS: [&str; 3] = ["arm_joint_pos", "hand_joint_pos", "object_pos"];

/// The default observation keys as owned strings.
pub fn default_obs_keys() -> Vec<String> {
    DEFAULT_OBS_KEYS.iter().map(|s| s.to_string()).collect()
}

/// BC's default observation (61 values): the thesis' keys plus joint
/// velocities, the end-effector pose, the previous commanded target, which
/// the `prev_action` residual needs and without which 300 DART lift demos
/// did not reach 90% success, and the cube in the end-effector's frame,
/// with which pick-and-place BC went from 4/30 to 20/30 and from 20/30 to
/// 27/30 on two 100-demo draws.
pub const BC_OBS_KEYS: [&str; 7] = [
    "arm_joint_pos",
    "arm_joint_vel",
    "hand_joint_pos",
    "eef_pose",
    "object_pos",
    "prev_action",
    "object_in_eef",
];

/// BC's default observation keys as owned strings.
pub fn bc_obs_keys() -> Vec<String> {
    BC_OBS_KEYS.iter().map(|s| s.to_string()).collect()
}

/// Version of the code that wrote a checkpoint.
pub const CODE_VERSION: &str = env!("CARGO_PKG_VERSION");

/// What can go wrong while training or evaluating.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A tensor operation failed.
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
    /// The simulator refused something.
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    /// The dataset could not be read.
    #[error(transparent)]
    Dataset(#[from] dexbridge_datasets::DatasetError),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A JSON or TOML document was malformed.
    #[error("{path}: {detail}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        detail: String,
    },
    /// The data has no usable samples.
    #[error("empty dataset: {0}")]
    Empty(String),
    /// Sizes that must agree do not.
    #[error("dimension mismatch: {0}")]
    Dimension(String),
    /// A setting outside its valid range.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A checkpoint is missing, incomplete or does not fit.
    #[error("checkpoint {path}: {detail}")]
    Checkpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What was wrong.
        detail: String,
    },
    /// Training produced non-finite values.
    #[error("training diverged: {0}")]
    Diverged(String),
}

/// Result alias of the trainers.
pub type Result<T, E = TrainError> = std::result::Result<T, E>;

/// Wraps an I/O error with its path.
pub(crate) fn io_err(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> TrainError {
    let path = path.into();
    move |source| TrainError::Io { path, source }
}

/// The compute device from its name: `cpu`, or `cuda` / `cuda:N` (needs the
/// `cuda` cargo feature).
pub fn device_from_name(name: &str) -> Result<candle_core::Device> {
    match name {
        "cpu" => Ok(candle_core::Device::Cpu),
        n if n == "cuda" || n.starts_with("cuda:") => {
            let ord = n
                .strip_prefix("cuda:")
                .map(|s| s.parse::<usize>())
                .transpose()
                .map_err(|_| TrainError::Config(format!("bad device {n:?}")))?
                .unwrap_or(0);
            Ok(candle_core::Device::new_cuda(ord)?)
        }
        other => Err(TrainError::Config(format!(
            "unknown device {other:?} (use cpu, cuda or cuda:N)"
        ))),
    }
}

/// A flag set from outside (Ctrl-C) that asks a training loop to save a
/// checkpoint and stop.
pub type StopFlag = std::sync::Arc<std::sync::atomic::AtomicBool>;
