//! Hyper-parameters of the trainers, with the thesis' defaults (sections
//! 3.2.4, 3.3.5, 3.4.4), read from TOML or JSON files where every field is
//! optional, their bounds, and the default observation keys.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::arm_action::ArmAction;
use super::error::{io_err, Result, TrainError};
use super::model::check_hidden;
use super::nn::{Activation, STD_EPS};
use crate::sim::TaskKind;

/// Most actions one prediction may hold (a config's or a checkpoint's
/// `chunk`).
pub const MAX_CHUNK: usize = 512;

/// Largest mini-batch (pairs) a config may ask for.
pub const MAX_BATCH: usize = 1 << 20;

/// Most evaluation episodes (run side by side, each its own simulator).
pub const MAX_EVAL_EPISODES: usize = 1_000;

/// Most parallel PPO environments.
pub const MAX_ENVS: usize = 1_024;

/// Most transitions one PPO iteration may collect (`num_envs` x
/// `steps_per_env`), each kept in memory for the update.
pub const MAX_TRANSITIONS: usize = 1 << 20;

/// Most threads (simulator or gradient shards) a config may ask for.
pub const MAX_THREADS: usize = 1_024;

/// Largest config file read (bytes); a full one is a few KiB.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// `Ok` when `x` is finite and at least `min` (above it with `strict`),
/// else the message naming `field`.
fn finite_at_least(field: &str, x: f64, min: f64, strict: bool) -> Result<()> {
    let ok = x.is_finite() && if strict { x > min } else { x >= min };
    if ok {
        Ok(())
    } else {
        let rel = if strict { ">" } else { ">=" };
        Err(TrainError::Config(format!(
            "{field} is {x} (must be finite and {rel} {min})"
        )))
    }
}

/// `Ok` when `n` lies in `lo..=hi`, else the message naming `field`.
fn within(field: &str, n: usize, lo: usize, hi: usize) -> Result<()> {
    if (lo..=hi).contains(&n) {
        Ok(())
    } else {
        Err(TrainError::Config(format!(
            "{field} is {n} (must be {lo} to {hi})"
        )))
    }
}

/// The thesis' 24-dimensional observation: arm joints, hand joints, cube position.
pub const DEFAULT_OBS_KEYS: [&str; 3] = ["arm_joint_pos", "hand_joint_pos", "object_pos"];

/// The default observation keys as owned strings.
pub fn default_obs_keys() -> Vec<String> {
    DEFAULT_OBS_KEYS.iter().map(|s| s.to_string()).collect()
}

/// The RL trainers' default observation keys for a task: the thesis' 24
/// values ([`DEFAULT_OBS_KEYS`]) on the UR5 tasks, every key on the Franka
/// tasks (section 3.2.1's 40 values with the gripper, here with the cube in
/// the flange frame too, and its 71 with the Adapt Hand).
pub fn task_obs_keys(kind: TaskKind) -> Vec<String> {
    if kind.on_ur5() {
        default_obs_keys()
    } else {
        kind.obs_keys().iter().map(|(k, _)| k.to_string()).collect()
    }
}

/// The observation keys of PPO's CPU preset for a task, which must carry
/// the previous target its actions step from: BC's keys
/// ([`BC_OBS_KEYS`]) on the UR5 tasks, every key on the Franka tasks.
pub fn cpu_obs_keys(kind: TaskKind) -> Vec<String> {
    if kind.on_ur5() {
        bc_obs_keys()
    } else {
        task_obs_keys(kind)
    }
}

/// BC's default observation (61 values): the thesis' keys plus joint
/// velocities, the end-effector pose, the previous commanded target (which
/// the `prev_action` residual needs) and the cube in the end-effector's
/// frame, which raised pick-and-place success (see BENCHMARKS.md, Trainers).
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

/// Behavioural-cloning loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum BcLoss {
    /// Mean squared error of the mean action (eq. 3.31).
    Mse,
    /// Negative log-likelihood under the Gaussian policy (eq. 3.32).
    Mle,
}

/// What BC's network predicts each joint target relative to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Residual {
    /// The absolute joint target (the thesis' parameterisation).
    Absolute,
    /// The target minus the measured joint position (`arm_joint_pos`,
    /// `hand_joint_pos`): the tracking lead the controller needs.
    JointPos,
    /// The target minus the previous commanded target (`prev_action`).
    PrevAction,
}

/// Learning-rate schedule of PPO over its iterations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PpoLrSchedule {
    /// KL-driven (RSL-RL's): divided by 1.5 when an update's KL exceeds
    /// twice `desired_kl`, times 1.5 below half of it, within 1e-5..1e-2.
    Adaptive,
    /// `lr` throughout.
    Fixed,
    /// From `lr` at the first iteration down to `lr / iterations` at the last.
    Linear,
}

/// Learning-rate schedule of BC over its epochs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// `lr` throughout (the thesis).
    Constant,
    /// Half a cosine from `lr` at the first epoch down to `lr_final` at the
    /// last.
    Cosine,
}

impl LrSchedule {
    /// The learning rate of epoch `epoch` (1-based) of `epochs`, going from
    /// `lr` to `lr_final`.
    pub fn at(self, lr: f64, lr_final: f64, epoch: usize, epochs: usize) -> f64 {
        match self {
            LrSchedule::Constant => lr,
            LrSchedule::Cosine => {
                let span = epochs.saturating_sub(1).max(1) as f64;
                let t = (epoch.saturating_sub(1) as f64 / span).clamp(0.0, 1.0);
                lr_final + 0.5 * (lr - lr_final) * (1.0 + (std::f64::consts::PI * t).cos())
            }
        }
    }
}

/// Behavioural cloning settings (section 3.3.5). The defaults are not the
/// thesis' ([`BcConfig::thesis`]) but the measured best: MSE on
/// `prev_action` residuals of the 61-value observation ([`BC_OBS_KEYS`]),
/// lr 1e-3 decayed by a cosine, action chunks of 20 with temporal
/// ensembling, and a 30-episode success evaluation after every epoch that
/// picks `best` (see BENCHMARKS.md, Trainers).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BcConfig {
    /// Loss. Default `mse`: the deterministic evaluation uses only the
    /// mean, which MSE fits directly.
    pub loss: BcLoss,
    /// Hidden layer sizes of the policy. Default 512, 512.
    pub hidden: Vec<usize>,
    /// Hidden activation. Default `relu`, which the residual fold needs.
    pub activation: Activation,
    /// AdamW (initial) learning rate. Default 1e-3, the fastest rate that
    /// trained the residual policy stably (see BENCHMARKS.md, Trainers).
    pub lr: f64,
    /// Learning-rate schedule over the epochs. Default `cosine` (from `lr`
    /// to `lr_final`); it does not steady closed-loop success by itself,
    /// hence `eval_every` 1.
    pub lr_schedule: LrSchedule,
    /// Learning rate of the last epoch under a decaying schedule. Default 1e-5.
    pub lr_final: f64,
    /// AdamW weight decay (decoupled). Default 1e-4.
    pub weight_decay: f64,
    /// Training mini-batch size (pairs). Default 512.
    pub batch_size: usize,
    /// Validation batch size (pairs). Default 512.
    pub valid_batch_size: usize,
    /// Epochs (full passes over the training demos). Default 10: the best
    /// epochs came early and later ones were no better (see BENCHMARKS.md,
    /// Trainers).
    pub epochs: usize,
    /// Gradient-norm clip (0 disables). Default 0.
    pub max_grad_norm: f64,
    /// Blocks of rows each mini-batch's gradient is computed in, side by
    /// side on the thread pool (see `bc::loss_and_grads`). Default
    /// 2; the result depends on this number, not on the machine's cores.
    pub grad_shards: usize,
    /// Decay of an exponential moving average of the weights, updated after
    /// every optimiser step; the average is what is evaluated and saved.
    /// Default 0 (the weights themselves). A resumed run restarts the
    /// average from the saved weights.
    pub ema_decay: f64,
    /// Evaluate success in the simulator every this many epochs (0 = never;
    /// `best` is then the lowest validation loss). Default 1: the
    /// validation loss does not predict closed-loop success, which swings
    /// between neighbouring epochs (see BENCHMARKS.md, Trainers).
    pub eval_every: usize,
    /// Episodes per success evaluation (seeds other than the reported
    /// evaluation's). Default 30, the size of the reported evaluation.
    pub eval_episodes: usize,
    /// Save a numbered checkpoint every this many epochs (0 = only best/last).
    /// Default 0.
    pub save_every: usize,
    /// Observation keys (concatenated in this order). Default
    /// [`BC_OBS_KEYS`].
    pub obs_keys: Vec<String>,
    /// Normalise observations by the training demos' mean and std. Default on.
    pub normalize_obs: bool,
    /// Added to each observation std before dividing, in the observation's
    /// units (rad, rad/s, m, quaternion). Default [`STD_EPS`] (0.01), so a
    /// joint that barely varies in the demos does not dominate the input.
    pub obs_std_eps: f64,
    /// Train on actions standardised by the training demos' per-joint mean
    /// and std (folded back into the saved weights). Default on: joint
    /// targets normalised by ±2 pi limits move by ~0.005 per step, below
    /// what an unstandardised regression resolves.
    pub standardize_actions: bool,
    /// Residual parameterisation: the network predicts the joint target
    /// relative to an observed joint position (`joint_pos`) or to the
    /// previous target (`prev_action`), and the checkpoint carries that
    /// skip connection in its (ReLU) weights, so `eval` and the action
    /// layout do not change. Default `prev_action` (needs `prev_action`
    /// among the observation keys), with which the defaults were measured.
    pub residual: Residual,
    /// Standard deviation of Gaussian noise added to the normalised
    /// training observations, each batch afresh (0 = none, the default):
    /// the policy sees states a little off the demos with the demos'
    /// actions. The residual base's columns stay clean, since the targets
    /// are relative to them.
    pub obs_noise: f64,
    /// Leave out demo steps on which no joint target moved by this much
    /// (rad) since the step before (0 keeps every step). Default 1e-3
    /// (0.1 rad/s): a demonstrator's pauses teach a policy without memory
    /// to stop there for good (see BENCHMARKS.md, Trainers).
    pub idle_below: f32,
    /// Actions predicted per step (action chunking): the network predicts
    /// the targets of this step and the `chunk - 1` after it (each relative
    /// to this step's residual base), and the deployed policy averages, for
    /// each step, every prediction made for it over the last `chunk` steps
    /// (temporal ensembling). 1 = one action per step. Default 20 (0.2 s),
    /// which steadied the per-epoch success (see BENCHMARKS.md, Trainers).
    pub chunk: usize,
    /// Filter key of the training demos. Default `train`.
    pub train_key: String,
    /// Filter key of the validation demos (empty = no validation). Default `valid`.
    pub valid_key: String,
    /// Threads of the parallel success evaluation (0 = one per core, the default).
    pub threads: usize,
}

impl Default for BcConfig {
    fn default() -> Self {
        BcConfig {
            loss: BcLoss::Mse,
            hidden: vec![512, 512],
            activation: Activation::Relu,
            lr: 1e-3,
            lr_schedule: LrSchedule::Cosine,
            lr_final: 1e-5,
            weight_decay: 1e-4,
            batch_size: 512,
            valid_batch_size: 512,
            epochs: 10,
            max_grad_norm: 0.0,
            grad_shards: 2,
            ema_decay: 0.0,
            eval_every: 1,
            eval_episodes: 30,
            save_every: 0,
            obs_keys: bc_obs_keys(),
            normalize_obs: true,
            obs_std_eps: STD_EPS,
            standardize_actions: true,
            residual: Residual::PrevAction,
            obs_noise: 0.0,
            idle_below: 1e-3,
            chunk: 20,
            train_key: "train".into(),
            valid_key: "valid".into(),
            threads: 0,
        }
    }
}

impl BcConfig {
    /// The thesis' BC (section 3.3.5): MLE, lr 1e-4 constant, 200 epochs,
    /// absolute targets on the 24-value observation, 10 evaluation
    /// episodes every 20 epochs.
    pub fn thesis() -> Self {
        BcConfig {
            loss: BcLoss::Mle,
            lr: 1e-4,
            lr_schedule: LrSchedule::Constant,
            epochs: 200,
            eval_every: 20,
            eval_episodes: 10,
            obs_keys: default_obs_keys(),
            residual: Residual::Absolute,
            idle_below: 0.0,
            chunk: 1,
            ..BcConfig::default()
        }
    }
}

/// PPO settings (RSL-RL defaults as in section 3.2.4) and the BC-PPO terms
/// (section 3.4.4): BC-PPO is PPO with `bc_coef > 0` and a dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Parallel environments. Default 16.
    pub num_envs: usize,
    /// Environment steps per environment per iteration. Default 24 (RSL-RL).
    pub steps_per_env: usize,
    /// Iterations (rollout + update). Default 100.
    pub iterations: usize,
    /// Actor hidden sizes. Default 256, 128, 64 (RSL-RL).
    pub actor_hidden: Vec<usize>,
    /// Critic hidden sizes. Default 256, 128, 64 (RSL-RL).
    pub critic_hidden: Vec<usize>,
    /// Hidden activation of both networks. Default `elu` (RSL-RL).
    pub activation: Activation,
    /// Initial action standard deviation (normalised action units). Default 1.
    pub init_std: f64,
    /// Discount per control step. Default 0.98.
    pub gamma: f64,
    /// GAE lambda. Default 0.95.
    pub lam: f64,
    /// Surrogate and value clip. Default 0.2.
    pub clip: f64,
    /// Clip the value loss as RSL-RL does. Default on.
    pub clipped_value_loss: bool,
    /// Value-loss coefficient c1. Default 1.
    pub value_coef: f64,
    /// Entropy coefficient c2. Default 0.006.
    pub entropy_coef: f64,
    /// Initial learning rate. Default 1e-4.
    pub lr: f64,
    /// Learning-rate schedule. Default `adaptive`.
    pub schedule: PpoLrSchedule,
    /// Target KL of the adaptive schedule. Default 0.01.
    pub desired_kl: f64,
    /// Learning epochs per iteration. Default 5.
    pub epochs: usize,
    /// Mini-batches per epoch. Default 4.
    pub mini_batches: usize,
    /// Gradient-norm clip. Default 1.
    pub max_grad_norm: f64,
    /// Adam weight decay (decoupled). Default 0; the thesis uses 1e-4 for
    /// BC-PPO ([`PpoConfig::bc_ppo`]).
    pub weight_decay: f64,
    /// Normalise observations with running statistics of the rollouts.
    /// Default on.
    pub normalize_obs: bool,
    /// Observation keys. Default [`DEFAULT_OBS_KEYS`], the thesis' 24 values.
    pub obs_keys: Vec<String>,
    /// Simulator threads (0 = one per core, the default).
    pub threads: usize,
    /// Save a numbered checkpoint every this many iterations (0 = only
    /// last/best). Default 50.
    pub save_every: usize,
    /// Evaluate success (deterministic policy) every this many iterations
    /// (0 = never, the default: a plain PPO run has no `best`).
    pub eval_every: usize,
    /// Episodes per success evaluation. Default 10.
    pub eval_episodes: usize,
    /// BC weight lambda_BC (0 = plain PPO, the default).
    pub bc_coef: f64,
    /// Loss of the BC term: `mle`, the negative log-likelihood of the demos'
    /// actions (the thesis', the default), which also narrows the policy's
    /// std; or `mse` of the mean action, which leaves the std to PPO.
    pub bc_loss: BcLoss,
    /// Expert pairs per mini-batch update. Default 512.
    pub bc_batch_size: usize,
    /// Expert sampling schedule: if set, passes over the demos per iteration
    /// (overrides `bc_batch_size`, spread over the iteration's updates).
    /// Default unset.
    pub bc_passes_per_iteration: Option<f64>,
    /// DAPG-style geometric decay of lambda_BC per iteration (1 = constant,
    /// the default).
    pub bc_coef_decay: f64,
    /// Warm start: a BC checkpoint whose actor initialises the policy; the
    /// actor then takes the checkpoint's hidden sizes and activation (which
    /// replace `actor_hidden` and `activation`, the critic's too). Default
    /// unset.
    pub warm_start: Option<String>,
    /// Weight of KL(pi_BC || pi) on the rollout's own states, pi_BC the warm
    /// start's policy, frozen: it holds the policy near BC where the policy
    /// goes, which the BC term (on the demos' states) does not (0 = off, the
    /// default; needs `warm_start`).
    pub anchor_coef: f64,
    /// Filter key of the expert demos. Default `train`.
    pub train_key: String,
    /// What a normalised action of zero commands. Default
    /// [`ActionCentre::Limits`].
    pub action_centre: ActionCentre,
    /// What the arm's actions command: joint targets (the default) or the
    /// flange's twist, through differential IK with null-space centring
    /// (the Panda tasks; no demos or warm start, whose actions are joint
    /// targets).
    pub arm_action: ArmAction,
    /// One value head, one GAE and one normalised advantage per reward
    /// group, each group's clipped surrogate over its own action
    /// dimensions, and each group's rewards divided by the running
    /// deviation of its discounted return: the reach-pinch reward's arm
    /// terms steer the arm's actions and its hand terms the hand's, so
    /// neither part's noise swamps the other's signal, and the pinch's
    /// returns do not swamp the critic. Default off (one value, one
    /// advantage; needs a reward that splits and no chunked warm start).
    pub split_advantages: bool,
    /// Steps of each environment over which the dense reward's penalty
    /// weights rise, replacing the task's (the thesis' 10,000: with 4,096
    /// environments that is 41 M transitions of experience before the
    /// penalties bite, with 32 it is 320 k); `train ppo` sets it on the task
    /// it builds. Default unset: the task's.
    pub penalty_ramp_steps: Option<u64>,
}

/// Where a normalised action of zero points; the checkpoint records the
/// resulting ranges, so `eval` maps the policy's actions the same way.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionCentre {
    /// The middle of each joint's range: [-1, 1] spans the joint limits.
    #[default]
    Limits,
    /// The task's home configuration: 0 holds home and +-1 reaches the
    /// farther of the joint's limits (Isaac Lab's default offset), so
    /// exploration starts around a useful pose rather than mid-range.
    Home,
    /// The previous joint target: 0 holds it and +-1 moves it by the
    /// largest step the velocity limit allows ([`crate::sim::VELOCITY_LIMIT`]
    /// x one control period), so exploration noise is a small step rather
    /// than a jump across the joint's range. Checkpoints hold the step
    /// folded into plain absolute weights (a ReLU actor, see
    /// [`super::action::fold_residual`]).
    Previous,
}

impl PpoConfig {
    /// The CPU preset: fewer environments and more samples per update than
    /// RSL-RL's GPU settings, for sample efficiency on a few cores: 32
    /// environments x 32 steps per iteration, discount 0.99, no entropy
    /// bonus, learning rate 3e-4 (adaptive), a ReLU actor whose actions
    /// step from the previous target ([`ActionCentre::Previous`], initial
    /// standard deviation one full step), an unclipped value loss (clipping
    /// each update's value change to `clip` holds a critic whose returns run
    /// to thousands near zero), the penalty curriculum over 100,000 steps
    /// per environment (3.2 M transitions). The defaults
    /// ([`PpoConfig::default`]) stay RSL-RL's.
    pub fn cpu() -> Self {
        PpoConfig {
            num_envs: 32,
            steps_per_env: 32,
            init_std: 1.0,
            activation: Activation::Relu,
            action_centre: ActionCentre::Previous,
            clipped_value_loss: false,
            penalty_ramp_steps: Some(100_000),
            gamma: 0.99,
            entropy_coef: 0.0,
            lr: 3e-4,
            ..PpoConfig::default()
        }
    }
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            num_envs: 16,
            steps_per_env: 24,
            iterations: 100,
            actor_hidden: vec![256, 128, 64],
            critic_hidden: vec![256, 128, 64],
            activation: Activation::Elu,
            init_std: 1.0,
            gamma: 0.98,
            lam: 0.95,
            clip: 0.2,
            clipped_value_loss: true,
            value_coef: 1.0,
            entropy_coef: 0.006,
            lr: 1e-4,
            schedule: PpoLrSchedule::Adaptive,
            desired_kl: 0.01,
            epochs: 5,
            mini_batches: 4,
            max_grad_norm: 1.0,
            weight_decay: 0.0,
            normalize_obs: true,
            obs_keys: default_obs_keys(),
            threads: 0,
            save_every: 50,
            eval_every: 0,
            eval_episodes: 10,
            bc_coef: 0.0,
            bc_batch_size: 512,
            bc_passes_per_iteration: None,
            bc_coef_decay: 1.0,
            bc_loss: BcLoss::Mle,
            warm_start: None,
            anchor_coef: 0.0,
            train_key: "train".into(),
            action_centre: ActionCentre::Limits,
            arm_action: ArmAction::Joints,
            split_advantages: false,
            penalty_ramp_steps: None,
        }
    }
}

impl PpoConfig {
    /// The BC-PPO defaults of the thesis: PPO plus lambda_BC 0.1, 512 expert
    /// pairs per update, a 512-512 actor and weight decay 1e-4.
    pub fn bc_ppo() -> Self {
        PpoConfig {
            actor_hidden: vec![512, 512],
            bc_coef: 0.1,
            weight_decay: 1e-4,
            ..PpoConfig::default()
        }
    }

    /// Checks ranges (the bounds above, finite rates); the error names the
    /// field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(TrainError::Config(m.to_string()));
        within("num_envs", self.num_envs, 1, MAX_ENVS)?;
        within("steps_per_env", self.steps_per_env, 1, MAX_TRANSITIONS)?;
        if self.num_envs * self.steps_per_env > MAX_TRANSITIONS {
            return Err(TrainError::Config(format!(
                "num_envs x steps_per_env is {} transitions per iteration (at most {MAX_TRANSITIONS})",
                self.num_envs * self.steps_per_env
            )));
        }
        check_hidden("actor_hidden", &self.actor_hidden).map_err(TrainError::Config)?;
        check_hidden("critic_hidden", &self.critic_hidden).map_err(TrainError::Config)?;
        if self.critic_hidden.is_empty() {
            return bad("critic_hidden is empty (PPO needs a critic)");
        }
        finite_at_least("lr", self.lr, 0.0, true)?;
        finite_at_least("init_std", self.init_std, 0.0, true)?;
        finite_at_least("clip", self.clip, 0.0, true)?;
        finite_at_least("value_coef", self.value_coef, 0.0, false)?;
        finite_at_least("entropy_coef", self.entropy_coef, f64::MIN, false)?;
        finite_at_least("desired_kl", self.desired_kl, 0.0, true)?;
        finite_at_least("max_grad_norm", self.max_grad_norm, 0.0, false)?;
        finite_at_least("weight_decay", self.weight_decay, 0.0, false)?;
        finite_at_least("bc_coef", self.bc_coef, 0.0, false)?;
        finite_at_least("anchor_coef", self.anchor_coef, 0.0, false)?;
        within("bc_batch_size", self.bc_batch_size, 1, MAX_BATCH)?;
        if let Some(p) = self.bc_passes_per_iteration {
            finite_at_least("bc_passes_per_iteration", p, 0.0, true)?;
        }
        within("eval_episodes", self.eval_episodes, 0, MAX_EVAL_EPISODES)?;
        within("threads", self.threads, 0, MAX_THREADS)?;
        if self.num_envs == 0 || self.steps_per_env == 0 {
            return bad("num_envs and steps_per_env must be at least 1");
        }
        if self.mini_batches == 0 || self.epochs == 0 {
            return bad("epochs and mini_batches must be at least 1");
        }
        if self.mini_batches > self.num_envs * self.steps_per_env {
            return bad("more mini-batches than transitions per iteration");
        }
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.lam) {
            return bad("gamma and lam must lie in [0, 1]");
        }
        if !(self.lr > 0.0 && self.init_std > 0.0 && self.clip > 0.0) {
            return bad("lr, init_std and clip must be positive");
        }
        if self.bc_coef < 0.0 || !(self.bc_coef_decay > 0.0 && self.bc_coef_decay <= 1.0) {
            return bad("bc_coef must be >= 0 and bc_coef_decay in (0, 1]");
        }
        if self.action_centre != ActionCentre::Limits && self.warm_start.is_some() {
            return bad(
                "a warm start keeps its BC checkpoint's action space: give action_centre = \"limits\"",
            );
        }
        if self.action_centre == ActionCentre::Home && self.bc_coef > 0.0 {
            return bad(
                "action_centre = \"home\" cannot take demos, whose actions span the joint limits (\"previous\" can)",
            );
        }
        if self.arm_action == ArmAction::Twist && (self.bc_coef > 0.0 || self.warm_start.is_some())
        {
            return bad("arm_action = \"twist\" takes no demos or warm start: their actions are joint targets");
        }
        if self.action_centre == ActionCentre::Previous && self.activation != Activation::Relu {
            return bad("action_centre = \"previous\" needs activation = \"relu\" (its checkpoints fold the step into a ReLU actor)");
        }
        if self.anchor_coef < 0.0 || (self.anchor_coef > 0.0 && self.warm_start.is_none()) {
            return bad("anchor_coef must be >= 0, and above 0 it needs a warm_start");
        }
        if self.obs_keys.is_empty() {
            return bad("obs_keys is empty");
        }
        Ok(())
    }
}

impl BcConfig {
    /// Checks ranges (the bounds above, finite rates); the error names the
    /// field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(TrainError::Config(m.to_string()));
        check_hidden("hidden", &self.hidden).map_err(TrainError::Config)?;
        within("batch_size", self.batch_size, 1, MAX_BATCH)?;
        within("valid_batch_size", self.valid_batch_size, 1, MAX_BATCH)?;
        finite_at_least("lr", self.lr, 0.0, true)?;
        finite_at_least("weight_decay", self.weight_decay, 0.0, false)?;
        finite_at_least("max_grad_norm", self.max_grad_norm, 0.0, false)?;
        within("chunk", self.chunk, 1, MAX_CHUNK)?;
        within("grad_shards", self.grad_shards, 1, MAX_THREADS)?;
        within("eval_episodes", self.eval_episodes, 0, MAX_EVAL_EPISODES)?;
        within("threads", self.threads, 0, MAX_THREADS)?;
        if self.batch_size == 0 || self.valid_batch_size == 0 {
            return bad("batch sizes must be at least 1");
        }
        if self.lr.is_nan() || self.lr <= 0.0 || self.weight_decay < 0.0 {
            return bad("lr must be positive and weight_decay non-negative");
        }
        if !(self.lr_final > 0.0 && self.lr_final <= self.lr) {
            return bad("lr_final must be positive and at most lr");
        }
        if self.obs_keys.is_empty() {
            return bad("obs_keys is empty");
        }
        if !(self.obs_std_eps.is_finite() && self.obs_std_eps > 0.0) {
            return bad("obs_std_eps must be positive");
        }
        if !(self.obs_noise.is_finite() && self.obs_noise >= 0.0) {
            return bad("obs_noise must be finite and >= 0");
        }
        if !(0.0..1.0).contains(&self.ema_decay) {
            return bad("ema_decay must be in [0, 1)");
        }
        if self.grad_shards == 0 {
            return bad("grad_shards must be at least 1");
        }
        if self.chunk == 0 {
            return bad("chunk must be at least 1 (actions per prediction)");
        }
        if !(self.idle_below.is_finite() && self.idle_below >= 0.0) {
            return bad("idle_below must be finite and >= 0 (rad)");
        }
        if self.train_key.is_empty() {
            return bad("train_key is empty");
        }
        if self.residual != Residual::Absolute && self.activation != Activation::Relu {
            return bad("a residual parameterisation needs activation = \"relu\"");
        }
        Ok(())
    }
}

/// Reads a config file over `base`: TOML for `.toml`, JSON otherwise; the
/// fields it sets replace those of `base` (nested tables field by field),
/// unknown fields are an error.
pub fn load_config_over<T: Serialize + serde::de::DeserializeOwned>(
    path: &Path,
    base: T,
) -> Result<T> {
    let perr = |detail: String| TrainError::Parse {
        path: path.to_path_buf(),
        detail,
    };
    let len = std::fs::metadata(path).map_err(io_err(path))?.len();
    if len > MAX_CONFIG_BYTES {
        return Err(perr(format!(
            "a config of {len} bytes (at most {MAX_CONFIG_BYTES})"
        )));
    }
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let is_toml = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("toml"));
    let file: serde_json::Value = if is_toml {
        toml::from_str(&text).map_err(|e| perr(e.to_string()))?
    } else {
        serde_json::from_str(&text).map_err(|e| perr(e.to_string()))?
    };
    let serde_json::Value::Object(over) = file else {
        return Err(perr("expected a table of settings".into()));
    };
    let mut merged = serde_json::to_value(base).map_err(|e| perr(e.to_string()))?;
    merge(&mut merged, serde_json::Value::Object(over));
    serde_json::from_value(merged).map_err(|e| perr(e.to_string()))
}

/// Writes `over` onto `base`: tables merge key by key (so a nested table
/// sets only the fields it names), anything else replaces.
fn merge(base: &mut serde_json::Value, over: serde_json::Value) {
    match (base, over) {
        (serde_json::Value::Object(b), serde_json::Value::Object(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

/// Reads a config file: TOML for `.toml`, JSON otherwise; missing fields
/// take their defaults, unknown fields are an error.
pub fn load_config<T: Serialize + serde::de::DeserializeOwned + Default>(path: &Path) -> Result<T> {
    load_config_over(path, T::default())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_goes_from_lr_to_lr_final() {
        let c = LrSchedule::Cosine;
        assert!((c.at(1e-3, 1e-5, 1, 11) - 1e-3).abs() < 1e-12);
        assert!((c.at(1e-3, 1e-5, 6, 11) - 0.505e-3).abs() < 1e-9);
        assert!((c.at(1e-3, 1e-5, 11, 11) - 1e-5).abs() < 1e-12);
        assert!((c.at(1e-3, 1e-5, 1, 1) - 1e-3).abs() < 1e-12);
        assert_eq!(LrSchedule::Constant.at(1e-3, 1e-5, 9, 11), 1e-3);
    }

    #[test]
    fn out_of_range_settings_are_errors_naming_the_field() {
        assert!(BcConfig::default().validate().is_ok());
        assert!(BcConfig::thesis().validate().is_ok());
        assert!(PpoConfig::default().validate().is_ok());
        assert!(PpoConfig::bc_ppo().validate().is_ok());
        assert!(PpoConfig::cpu().validate().is_ok());
        let bc = |f: fn(&mut BcConfig)| {
            let mut c = BcConfig::default();
            f(&mut c);
            c.validate().unwrap_err().to_string()
        };
        for (e, field) in [
            (bc(|c| c.hidden = vec![512, 0]), "hidden[1]"),
            (bc(|c| c.hidden = vec![1_000_000_000]), "hidden[0]"),
            (bc(|c| c.hidden = vec![8; 100]), "hidden has 100 layers"),
            (bc(|c| c.lr = -1e-3), "lr is -0.001"),
            (bc(|c| c.lr = f64::INFINITY), "lr is inf"),
            (bc(|c| c.batch_size = 0), "batch_size is 0"),
            (bc(|c| c.batch_size = usize::MAX), "batch_size is"),
            (bc(|c| c.chunk = 1_000_000), "chunk is 1000000"),
            (bc(|c| c.weight_decay = f64::NAN), "weight_decay is NaN"),
            (bc(|c| c.eval_episodes = 1 << 40), "eval_episodes"),
            (bc(|c| c.threads = 1 << 40), "threads"),
        ] {
            assert!(e.contains(field), "{field}: {e}");
            assert!(!e.contains('\n'), "{e}");
        }
        let ppo = |f: fn(&mut PpoConfig)| {
            let mut c = PpoConfig::default();
            f(&mut c);
            c.validate().unwrap_err().to_string()
        };
        for (e, field) in [
            (ppo(|c| c.actor_hidden = vec![0]), "actor_hidden[0]"),
            (ppo(|c| c.critic_hidden = vec![]), "critic_hidden is empty"),
            (ppo(|c| c.num_envs = 1 << 30), "num_envs"),
            (ppo(|c| c.steps_per_env = 1 << 19), "transitions"),
            (ppo(|c| c.lr = -1.0), "lr is -1"),
            (ppo(|c| c.desired_kl = f64::NAN), "desired_kl"),
            (ppo(|c| c.bc_batch_size = 0), "bc_batch_size is 0"),
            (
                ppo(|c| c.bc_passes_per_iteration = Some(-1.0)),
                "bc_passes_per_iteration",
            ),
            (
                ppo(|c| {
                    c.action_centre = ActionCentre::Home;
                    c.bc_coef = 0.1;
                }),
                "action_centre",
            ),
            (
                ppo(|c| {
                    c.action_centre = ActionCentre::Previous;
                    c.activation = Activation::Elu;
                }),
                "needs activation = \"relu\"",
            ),
        ] {
            assert!(e.contains(field), "{field}: {e}");
        }
    }

    #[test]
    fn a_partial_file_overrides_only_what_it_sets() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        std::fs::write(&p, "iterations = 7\nnum_envs = 3\n").unwrap();
        let c: PpoConfig = load_config_over(&p, PpoConfig::bc_ppo()).unwrap();
        assert_eq!((c.iterations, c.num_envs), (7, 3));
        assert_eq!(c.bc_coef, 0.1);
        assert_eq!(c.actor_hidden, vec![512, 512]);
        let e = load_config::<BcConfig>(&p).unwrap_err();
        assert!(e.to_string().contains("iterations"), "{e}");
        let huge = dir.path().join("huge.toml");
        let f = std::fs::File::create(&huge).unwrap();
        f.set_len(MAX_CONFIG_BYTES + 1).unwrap();
        let e = load_config::<BcConfig>(&huge).unwrap_err().to_string();
        assert!(e.contains("huge.toml") && e.contains("bytes"), "{e}");
        let j = dir.path().join("c.json");
        std::fs::write(&j, "{\"loss\": \"mse\", \"hidden\": [64]}").unwrap();
        let b: BcConfig = load_config(&j).unwrap();
        let mut nested = serde_json::json!({"a": {"x": 1, "y": 2}, "b": 3});
        merge(&mut nested, serde_json::json!({"a": {"y": 5}, "c": 4}));
        assert_eq!(
            nested,
            serde_json::json!({"a": {"x": 1, "y": 5}, "b": 3, "c": 4})
        );
        assert_eq!(
            (b.loss, b.hidden.clone(), b.batch_size),
            (BcLoss::Mse, vec![64], 512)
        );
    }
}
