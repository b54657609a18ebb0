//! The vectorised environment PPO collects rollouts from: a trait over N
//! auto-resetting environments taking normalised actions, implemented by
//! the simulator ([`SimVecEnv`], stepped in parallel on threads through
//! [`crate::sim::VecEnv`]) and by a tiny toy problem ([`ToyEnv`]) that
//! lets tests check learning in milliseconds.

use std::ops::Range;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::action::ActionSpec;
use super::arm_action::{ArmAction, TWIST_NAMES};
use super::config::ActionCentre;
use super::error::Result;
use crate::expert::episode_seed;
use crate::sim::{Env, SimError, TaskSpec, VecEnv};

/// What one step of all environments returned.
#[derive(Debug, Clone, Default)]
pub struct StepBatch {
    /// Next observations, row-major (after an automatic reset where an episode ended).
    pub obs: Vec<f32>,
    /// Rewards.
    pub rewards: Vec<f32>,
    /// With more than one reward group ([`RlEnv::reward_groups`]), each
    /// environment's reward per group, row-major (they sum to `rewards`);
    /// empty with one.
    pub group_rewards: Vec<f32>,
    /// Episode ended (success, failure or time-out).
    pub dones: Vec<bool>,
    /// Episode ended by running out of time (bootstrapped, not terminal).
    pub timeouts: Vec<bool>,
    /// Episode ended in success.
    pub successes: Vec<bool>,
    /// Episode ended because the physics diverged (a failure).
    pub diverged: Vec<bool>,
}

/// One environment's step inside [`SimVecEnv::step`].
struct OneStep {
    obs: Vec<f32>,
    reward: f32,
    split: [f32; 2],
    done: bool,
    timeout: bool,
    success: bool,
    diverged: bool,
}

/// N auto-resetting environments.
pub trait RlEnv {
    /// Number of environments.
    fn num_envs(&self) -> usize;
    /// Observation width.
    fn obs_dim(&self) -> usize;
    /// Action width.
    fn act_dim(&self) -> usize;
    /// Starts every environment; returns the observations.
    fn reset(&mut self) -> Result<Vec<f32>>;
    /// Steps every environment with normalised actions (row-major; values
    /// outside [-1, 1] are clamped by the environment).
    fn step(&mut self, actions: &[f32]) -> Result<StepBatch>;
    /// The reward's groups as the action dimensions each answers to: one
    /// group of every dimension, or where the reward comes split
    /// ([`StepBatch::group_rewards`]) a group whose part only its own
    /// dimensions move.
    fn reward_groups(&self) -> Vec<Range<usize>> {
        one_group(self.act_dim())
    }
}

/// One reward group over all `act_dim` action dimensions.
pub fn one_group(act_dim: usize) -> Vec<Range<usize>> {
    std::iter::once(0..act_dim).collect()
}

/// The simulator as an [`RlEnv`]: observations are the flattened
/// `obs_keys`, actions are mapped from [-1, 1] by the joint limits (or the
/// twist's ranges, [`SimVecEnv::with_arm`]).
pub struct SimVecEnv {
    venv: VecEnv,
    obs_keys: Vec<String>,
    /// The policy's action names and ranges, arm first.
    names: Vec<String>,
    limits: Vec<[f32; 2]>,
    arm: ArmAction,
    /// The reward comes as the arm's part and the hand's ([`SimVecEnv::with_split_rewards`]).
    split: bool,
    obs_dim: usize,
    seed: u64,
    episode_count: Vec<usize>,
}

impl SimVecEnv {
    /// `n` environments of `spec` on `threads` threads (0 = one per core).
    pub fn new(
        spec: &TaskSpec,
        n: usize,
        obs_keys: &[String],
        seed: u64,
        threads: usize,
    ) -> Result<Self> {
        let envs = (0..n)
            .map(|_| Env::new(spec.clone()))
            .collect::<Result<Vec<_>, _>>()?;
        let mut venv = VecEnv::new(envs, threads)?;
        let limits = venv.envs()[0].action_limits().to_vec();
        let probe = venv.envs_mut()[0].reset(0)?;
        let obs_dim = probe.flat(obs_keys)?.len();
        Ok(SimVecEnv {
            names: spec
                .kind
                .robot()
                .action_joints()
                .map(String::from)
                .collect(),
            venv,
            obs_keys: obs_keys.to_vec(),
            limits,
            arm: ArmAction::Joints,
            split: false,
            obs_dim,
            seed,
            episode_count: vec![0; n],
        })
    }

    /// Maps normalised actions around `centre` (see [`ActionCentre`]): the
    /// joint limits' middle as built, or the task's home configuration
    /// (`Previous` keeps the limits: PPO's policy steps from the previous
    /// target within them).
    pub fn centred(mut self, centre: ActionCentre) -> Self {
        if centre == ActionCentre::Home {
            let env = &self.venv.envs()[0];
            // A twist's values replace the arm's joints: home has none for them.
            let (skip_home, skip_limits) = match self.arm {
                ArmAction::Joints => (0, 0),
                ArmAction::Twist => (env.robot().arm_dof(), TWIST_NAMES.len()),
            };
            let home = &env.spec().home;
            for (r, h) in self
                .limits
                .iter_mut()
                .skip(skip_limits)
                .zip(home.iter().skip(skip_home))
            {
                let [lo, hi] = *r;
                let reach = (h - lo).max(hi - h);
                if reach > 0.0 {
                    *r = [h - reach, h + reach];
                }
            }
        }
        self
    }

    /// The arm's actions command `arm`; an error for a twist on the UR5.
    /// [`SimVecEnv::centred`] centres joint targets only, before or after.
    pub fn with_arm(mut self, arm: ArmAction) -> Result<Self> {
        let arm_dof = self.venv.envs()[0].robot().arm_dof();
        let (names, limits) = arm.layout(&self.names, &self.limits, arm_dof)?;
        self.names = names;
        self.limits = limits;
        self.arm = arm;
        Ok(self)
    }

    /// With `split`, the rewards come as the arm's terms and the hand's
    /// ([`crate::sim::task::reward_split`]), two groups over the arm's
    /// action dimensions and the hand's; an error for a reward that does
    /// not split so.
    pub fn with_split_rewards(mut self, split: bool) -> Result<Self> {
        let reward = self.venv.envs()[0].spec().reward;
        if split && !reward.splits() {
            return Err(super::error::TrainError::Config(format!(
                "split_advantages: the {reward:?} reward does not split into the arm's terms and \
                 the hand's (only the reach-pinch reward does)"
            )));
        }
        self.split = split;
        Ok(self)
    }

    /// The ranges the normalised actions map to: the joint limits, or
    /// wider ones centred on home (targets past a limit are clamped to it),
    /// and a twist's ranges in place of the arm's joints.
    pub fn limits(&self) -> &[[f32; 2]] {
        &self.limits
    }

    /// The actions' names, ranges and arm command, as checkpoints record them.
    pub fn action_spec(&self) -> ActionSpec {
        ActionSpec {
            names: self.names.clone(),
            lower: self.limits.iter().map(|l| l[0]).collect(),
            upper: self.limits.iter().map(|l| l[1]).collect(),
            arm: self.arm,
        }
    }

    fn seed_of(&self, env: usize, episode: usize) -> u64 {
        episode_seed(self.seed, env + self.episode_count.len() * episode)
    }
}

impl RlEnv for SimVecEnv {
    fn num_envs(&self) -> usize {
        self.venv.len()
    }

    fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    fn act_dim(&self) -> usize {
        self.limits.len()
    }

    fn reward_groups(&self) -> Vec<Range<usize>> {
        let ad = self.limits.len();
        if !self.split {
            return one_group(ad);
        }
        let arm = self.arm.policy_width(self.venv.envs()[0].robot().arm_dof());
        vec![0..arm, arm..ad]
    }

    fn reset(&mut self) -> Result<Vec<f32>> {
        let seeds: Vec<u64> = (0..self.venv.len())
            .map(|i| self.seed_of(i, self.episode_count[i]))
            .collect();
        let keys = &self.obs_keys;
        let out = self
            .venv
            .map(|i, e| e.reset(seeds[i]).and_then(|o| o.flat(keys)));
        let mut obs = Vec::new();
        for o in out {
            obs.extend(o?);
        }
        Ok(obs)
    }

    fn step(&mut self, actions: &[f32]) -> Result<StepBatch> {
        let ad = self.limits.len();
        let n = self.venv.len();
        if actions.len() != n * ad {
            return Err(super::error::TrainError::Dimension(format!(
                "{} action values for {n} environments of {ad}",
                actions.len()
            )));
        }
        let action = self.action_spec();
        let next_seeds: Vec<u64> = (0..n)
            .map(|i| self.seed_of(i, self.episode_count[i] + 1))
            .collect();
        let keys = &self.obs_keys;
        let out = self.venv.map(|i, env| -> Result<OneStep> {
            let raw = action.env_targets(&actions[i * ad..(i + 1) * ad], env.target())?;
            let (reward, split, done, timeout, success, obs) = match env.step(&raw) {
                Ok(s) => (
                    s.reward,
                    s.reward_split.unwrap_or([s.reward, 0.0]),
                    s.done,
                    s.info.timed_out,
                    s.info.progress.success,
                    Some(s.obs),
                ),
                // A diverged episode ends as a failure.
                Err(SimError::Diverged { .. }) => (0.0, [0.0; 2], true, false, false, None),
                Err(e) => return Err(e.into()),
            };
            let diverged = obs.is_none();
            let obs = if done {
                env.reset(next_seeds[i])?
            } else {
                obs.unwrap_or_else(|| env.observe())
            };
            Ok(OneStep {
                obs: obs.flat(keys)?,
                reward,
                split,
                done,
                timeout,
                success,
                diverged,
            })
        });
        let mut b = StepBatch::default();
        for (i, o) in out.into_iter().enumerate() {
            let o = o?;
            b.obs.extend(o.obs);
            b.rewards.push(o.reward);
            if self.split {
                b.group_rewards.extend(o.split);
            }
            b.dones.push(o.done);
            b.timeouts.push(o.timeout);
            b.successes.push(o.success);
            b.diverged.push(o.diverged);
            if o.done {
                self.episode_count[i] += 1;
            }
        }
        Ok(b)
    }
}

/// A toy problem: observe a target `t` in [-0.8, 0.8] and the time, act
/// `a`; reward `1 - (a - t)^2` per step; episodes of `len` steps end by
/// time-out; success when the last action was within 0.1 of the target.
pub struct ToyEnv {
    targets: Vec<f32>,
    t: Vec<usize>,
    len: usize,
    rng: ChaCha8Rng,
}

impl ToyEnv {
    /// `n` environments, episodes of `len` steps, seeded.
    pub fn new(n: usize, len: usize, seed: u64) -> Self {
        ToyEnv {
            targets: vec![0.0; n],
            t: vec![0; n],
            len: len.max(1),
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    fn obs_of(&self, i: usize) -> [f32; 2] {
        [self.targets[i], self.t[i] as f32 / self.len as f32]
    }
}

impl RlEnv for ToyEnv {
    fn num_envs(&self) -> usize {
        self.targets.len()
    }

    fn obs_dim(&self) -> usize {
        2
    }

    fn act_dim(&self) -> usize {
        1
    }

    fn reset(&mut self) -> Result<Vec<f32>> {
        let mut obs = Vec::new();
        for i in 0..self.targets.len() {
            self.targets[i] = self.rng.random_range(-0.8..0.8);
            self.t[i] = 0;
            obs.extend(self.obs_of(i));
        }
        Ok(obs)
    }

    fn step(&mut self, actions: &[f32]) -> Result<StepBatch> {
        let mut b = StepBatch::default();
        for (i, a) in actions.iter().enumerate().take(self.targets.len()) {
            let a = a.clamp(-1.0, 1.0);
            let err = a - self.targets[i];
            self.t[i] += 1;
            let done = self.t[i] >= self.len;
            b.rewards.push(1.0 - err * err);
            b.dones.push(done);
            b.timeouts.push(done);
            b.successes.push(done && err.abs() < 0.1);
            b.diverged.push(false);
            if done {
                self.targets[i] = self.rng.random_range(-0.8..0.8);
                self.t[i] = 0;
            }
            b.obs.extend(self.obs_of(i));
        }
        Ok(b)
    }
}
