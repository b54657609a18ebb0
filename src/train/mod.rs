//! Trainers: behavioural cloning (MSE and MLE), PPO with RSL-RL semantics,
//! the BC-PPO hybrid of the thesis (section 3.4.4, appendix B) and GAIL /
//! Wd-GAIL (section 3.4.3), with
//! their candle-nn models, checkpoints, evaluation in the simulator, logs
//! and plots.
//!
//! Layout of this module, each file using only those listed before it:
//! - [`error`]: [`TrainError`] and the [`Result`] alias;
//! - [`nn`]: parameter store, MLPs with their own backward pass, the
//!   Gaussian policy, observation normalisation, the compute device;
//! - [`optim`]: AdamW with gradient-norm clipping, in place on the CPU;
//! - [`config`]: the trainers' hyper-parameters and default observation keys;
//! - [`model`]: network shapes and the actor-critic;
//! - [`action`]: action layout, BC's standardisation and residual base,
//!   and their folds into a checkpoint's weights;
//! - [`demos`]: expert state-action pairs from HDF5 datasets (`mask/train`,
//!   `mask/valid`) or from the scripted expert in memory;
//! - [`checkpoint`]: safetensors weights with a JSON sidecar, saved and loaded;
//! - [`policy`]: the inference-only [`policy::Policy`] and the temporal
//!   ensemble of action chunks;
//! - [`eval`]: success rate, episode length and failure modes in the simulator;
//! - [`log`]: the CSV log of iterations and its PNG plots;
//! - [`env`](mod@env): the vectorised environment trait PPO steps (the simulator or a
//!   toy problem);
//! - [`run`]: the training harness every trainer plugs into (resume, log,
//!   periodic evaluation with `best`, `last` and numbered checkpoints,
//!   Ctrl-C stop, plots);
//! - [`bc`], [`ppo`] (which also runs BC-PPO): the trainers' steps;
//! - [`gail`]: GAIL and Wd-GAIL, PPO as the generator of a discriminator's
//!   reward;
//! - [`bench`](mod@bench): BC training throughput against PyTorch, and PPO rollout and
//!   update throughput.

pub mod action;
pub mod arm_action;
pub mod bc;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod demos;
pub mod env;
pub mod error;
pub mod eval;
pub mod gail;
pub mod log;
pub mod model;
pub mod nn;
pub mod optim;
pub mod policy;
pub mod ppo;
pub mod run;

pub use checkpoint::CODE_VERSION;
pub use config::{
    bc_obs_keys, default_obs_keys, BcConfig, BcLoss, LrSchedule, PpoConfig, PpoLrSchedule,
    Residual, BC_OBS_KEYS, DEFAULT_OBS_KEYS,
};
pub use error::{Result, TrainError};
pub use nn::{device_from_name, Activation};
pub use run::StopFlag;
