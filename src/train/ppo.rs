//! PPO with RSL-RL semantics (section 3.2.4, appendix B) and BC-PPO
//! (section 3.4.4): rollouts of `steps_per_env` steps from N environments,
//! time-out bootstrapping (`r += gamma * V(s) * timed_out`), GAE, advantages
//! normalised over the batch, `epochs x mini_batches` updates of the clipped
//! surrogate, the clipped value loss and the entropy bonus, gradient-norm
//! clipping and the adaptive KL learning-rate schedule. With `bc_coef > 0`
//! and demos, every update adds `lambda_BC x` the MLE BC loss on
//! `bc_batch_size` expert pairs (BC-PPO), optionally with a sampling
//! schedule, a geometric decay of lambda_BC and a warm start from a BC
//! checkpoint. [`PpoTrainer`] is one iteration at a time; [`super::run`]
//! drives it.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::action::{ActionSpec, ActionTransform};
use super::bc;
use super::checkpoint::{self, CheckpointMeta, TrainProgress, CODE_VERSION};
use super::config::{ActionCentre, PpoConfig, PpoLrSchedule};
use super::demos::{DemoSet, DemoSource};
use super::env::RlEnv;
use super::error::{Result, TrainError};
use super::log::{LogRow, Progress};
use super::model::{ActorCritic, Arch};
use super::nn::{self, GaussianPolicy, ObsNorm};
use super::optim::AdamW;
use super::policy::ChunkEnsemble;
use super::run::{self, Evaluation, RunSettings, StopFlag, Trainer};
use crate::sim::TaskSpec;

/// Generalised advantage estimation over a rollout stored step-major
/// (`[t * n_envs + e]`): `delta_t = r_t + gamma (1 - d_t) V_{t+1} - V_t`,
/// `A_t = delta_t + gamma lambda (1 - d_t) A_{t+1}`, `V_T = last_values`.
/// Returns (returns, advantages), `returns = A + V`.
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    dones: &[bool],
    last_values: &[f32],
    gamma: f64,
    lam: f64,
) -> (Vec<f32>, Vec<f32>) {
    let n = last_values.len();
    let steps = rewards.len() / n.max(1);
    let mut adv = vec![0f32; rewards.len()];
    let mut next_adv = vec![0f64; n];
    for t in (0..steps).rev() {
        for e in 0..n {
            let k = t * n + e;
            let next_v = if t + 1 == steps {
                last_values[e]
            } else {
                values[k + n]
            };
            let not_done = if dones[k] { 0.0 } else { 1.0 };
            let delta =
                f64::from(rewards[k]) + not_done * gamma * f64::from(next_v) - f64::from(values[k]);
            next_adv[e] = delta + not_done * gamma * lam * next_adv[e];
            adv[k] = next_adv[e] as f32;
        }
    }
    let ret = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (ret, adv)
}

/// One iteration's transitions, step-major.
#[derive(Debug, Default, Clone)]
pub struct Rollout {
    /// Normalised observations.
    pub obs: Vec<f32>,
    /// Sampled (unclamped) normalised actions.
    pub actions: Vec<f32>,
    /// Log-probabilities under the acting policy.
    pub logp: Vec<f32>,
    /// Means of the acting policy.
    pub mu: Vec<f32>,
    /// Values of the acting critic.
    pub values: Vec<f32>,
    /// Rewards (with time-out bootstrapping).
    pub rewards: Vec<f32>,
    /// Episode ended after the step.
    pub dones: Vec<bool>,
    /// Returns from GAE.
    pub returns: Vec<f32>,
    /// Normalised advantages.
    pub advantages: Vec<f32>,
    /// Standard deviations of the acting policy.
    pub sigma: Vec<f32>,
}

/// Statistics of one update.
#[derive(Debug, Clone, Default, Serialize)]
pub struct UpdateStats {
    /// Mean surrogate loss.
    pub surrogate: f64,
    /// Mean value loss.
    pub value: f64,
    /// Mean entropy.
    pub entropy: f64,
    /// Mean BC loss (if demos are used).
    pub bc: Option<f64>,
    /// Mean KL.
    pub kl: f64,
    /// Mean total loss.
    pub total: f64,
    /// Mean gradient norm before clipping.
    pub grad_norm: f64,
    /// Learning rate after the update.
    pub lr: f64,
}

/// The learner: model, optimiser, normaliser and random streams.
pub struct PpoLearner {
    /// Actor and critic.
    pub model: ActorCritic,
    /// Adam over both.
    pub opt: AdamW,
    /// Settings.
    pub cfg: PpoConfig,
    /// Observation normalisation.
    pub norm: ObsNorm,
    rng: ChaCha8Rng,
    bc_rng: ChaCha8Rng,
    /// Expert pairs (BC-PPO).
    pub demos: Option<DemoSet>,
    /// Whether rollouts update the observation normaliser (not after a warm
    /// start, whose actor was trained on the checkpoint's statistics).
    pub update_norm: bool,
    /// From the policy's action space to the environment's: the identity,
    /// or after a warm start the BC checkpoint's standardisation and
    /// residual base, so PPO's steps keep BC's scale.
    pub transform: ActionTransform,
    /// The warm start's policy, frozen, for the KL anchor (`anchor_coef`).
    pub anchor: Option<GaussianPolicy>,
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(f64::from(t.to_scalar::<f32>()?))
}

impl PpoLearner {
    /// A fresh learner for `obs_dim -> act_dim`.
    pub fn new(
        cfg: &PpoConfig,
        obs_dim: usize,
        act_dim: usize,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        cfg.validate()?;
        let arch = Arch {
            obs_dim,
            act_dim,
            actor_hidden: cfg.actor_hidden.clone(),
            critic_hidden: cfg.critic_hidden.clone(),
            activation: cfg.activation,
            init_std: cfg.init_std,
        };
        let model = ActorCritic::new(&arch, seed, device)?;
        let opt = AdamW::new(model.store.vars(), cfg.lr, cfg.weight_decay)?;
        Ok(PpoLearner {
            model,
            opt,
            cfg: cfg.clone(),
            norm: ObsNorm::new(obs_dim, cfg.normalize_obs),
            rng: nn::rng(seed.wrapping_add(1)),
            bc_rng: nn::rng(seed.wrapping_add(2)),
            demos: None,
            update_norm: true,
            transform: ActionTransform::default(),
            anchor: None,
        })
    }

    /// Samples actions for raw observations (updating the normaliser);
    /// returns the normalised observations, actions, log-probabilities,
    /// means and values.
    #[allow(clippy::type_complexity)]
    pub fn act(
        &mut self,
        raw: &[f32],
    ) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>)> {
        if self.update_norm {
            self.norm.update(raw);
        }
        let mut o = raw.to_vec();
        self.norm.apply(&mut o);
        let dev = self.model.device.clone();
        let x = nn::matrix(o.clone(), self.model.arch.obs_dim, &dev)?;
        let mu_t = self.model.policy.forward_mean(&x)?.detach();
        let mu: Vec<f32> = mu_t.flatten_all()?.to_vec1()?;
        let sigma = self.model.policy.std()?;
        let ad = self.model.arch.act_dim;
        let eps = nn::randn(&mut self.rng, mu.len());
        let a: Vec<f32> = mu
            .iter()
            .zip(&eps)
            .enumerate()
            .map(|(i, (m, e))| m + sigma[i % ad] * e)
            .collect();
        let at = nn::matrix(a.clone(), ad, &dev)?;
        let logp: Vec<f32> = self.model.policy.log_prob(&mu_t, &at)?.to_vec1()?;
        let v: Vec<f32> = self.model.value(&x)?.to_vec1()?;
        Ok((o, a, logp, mu, v))
    }

    /// The policy as a checkpoint holds it: [`PpoLearner::transform`]
    /// folded into the weights.
    pub fn saved_model(&self) -> Result<ActorCritic> {
        self.transform.fold(&self.model, &self.norm)
    }

    /// Mean environment actions (deterministic policy) for raw observation rows.
    pub fn mean_env_actions(&self, rows: Vec<f32>) -> Result<Vec<f32>> {
        bc::env_actions(&self.model, &self.norm, &self.transform, rows)
    }

    /// Values of raw observations (normaliser not updated).
    pub fn values(&self, raw: &[f32]) -> Result<Vec<f32>> {
        let mut o = raw.to_vec();
        self.norm.apply(&mut o);
        let x = nn::matrix(o, self.model.arch.obs_dim, &self.model.device)?;
        Ok(self.model.value(&x)?.to_vec1()?)
    }

    /// Expert pairs per update under the sampling schedule.
    pub fn bc_batch(&self) -> usize {
        let Some(d) = &self.demos else { return 0 };
        match self.cfg.bc_passes_per_iteration {
            Some(p) => {
                let updates = (self.cfg.epochs * self.cfg.mini_batches) as f64;
                ((p * d.len() as f64 / updates).ceil() as usize).max(1)
            }
            None => self.cfg.bc_batch_size,
        }
    }

    /// The PPO (+ BC) update on a rollout whose returns and advantages are set.
    pub fn update(&mut self, r: &Rollout, bc_coef: f64) -> Result<UpdateStats> {
        let od = self.model.arch.obs_dim;
        let ad = self.model.arch.act_dim;
        let n = r.values.len();
        let mb = n / self.cfg.mini_batches;
        if mb == 0 {
            return Err(TrainError::Config("mini-batches are empty".into()));
        }
        let dev = self.model.device.clone();
        let mut st = UpdateStats::default();
        let mut count = 0usize;
        let clip = self.cfg.clip;
        // The frozen anchor's means on every rollout state, once per update.
        let anchor = match &self.anchor {
            Some(p) if self.cfg.anchor_coef > 0.0 => {
                let all = nn::matrix(r.obs.clone(), od, &dev)?;
                let mu: Vec<f32> = p.forward_mean(&all)?.flatten_all()?.to_vec1()?;
                Some((mu, p.log_std.as_tensor().detach()))
            }
            _ => None,
        };
        for _ in 0..self.cfg.epochs {
            let mut perm: Vec<usize> = (0..n).collect();
            perm.shuffle(&mut self.rng);
            for k in 0..self.cfg.mini_batches {
                let idx = &perm[k * mb..(k + 1) * mb];
                let pick = |src: &[f32], w: usize| -> Vec<f32> {
                    let mut out = Vec::with_capacity(idx.len() * w);
                    for &i in idx {
                        out.extend_from_slice(&src[i * w..(i + 1) * w]);
                    }
                    out
                };
                let obs = nn::matrix(pick(&r.obs, od), od, &dev)?;
                let act = nn::matrix(pick(&r.actions, ad), ad, &dev)?;
                let old_logp = Tensor::from_vec(pick(&r.logp, 1), idx.len(), &dev)?;
                let adv = Tensor::from_vec(pick(&r.advantages, 1), idx.len(), &dev)?;
                let ret = Tensor::from_vec(pick(&r.returns, 1), idx.len(), &dev)?;
                let old_v = Tensor::from_vec(pick(&r.values, 1), idx.len(), &dev)?;
                let old_mu = pick(&r.mu, ad);
                let old_sigma = pick(&r.sigma, ad);

                // Autograd differentiates the loss with respect to the
                // networks' outputs (leaves); the networks' own backward
                // passes take those gradients through their layers.
                let actor = &self.model.policy.mean;
                let critic =
                    self.model.critic.as_ref().ok_or_else(|| {
                        TrainError::Config("PPO needs a model with a critic".into())
                    })?;
                let actor_tape = actor.forward_tape(&obs)?;
                let critic_tape = critic.forward_tape(&obs)?;
                let mu = actor_tape.output();
                let logp = self.model.policy.log_prob(mu, &act)?;
                let value = critic_tape.output().squeeze(1)?;
                let entropy = self.model.policy.entropy()?;

                // KL(old || new) of diagonal Gaussians, averaged over the mini-batch.
                let mu_v: Vec<f32> = mu.flatten_all()?.to_vec1()?;
                let sig = self.model.policy.std()?;
                let mut kl = 0f64;
                for (j, (m_new, m_old)) in mu_v.iter().zip(&old_mu).enumerate() {
                    let (s_new, s_old) = (f64::from(sig[j % ad]), f64::from(old_sigma[j]));
                    let dm = f64::from(m_old - m_new);
                    kl += (s_new / s_old).ln() + (s_old * s_old + dm * dm) / (2.0 * s_new * s_new)
                        - 0.5;
                }
                let kl = kl / idx.len() as f64;
                if self.cfg.schedule == PpoLrSchedule::Adaptive {
                    if kl > 2.0 * self.cfg.desired_kl {
                        self.opt.lr = (self.opt.lr / 1.5).max(1e-5);
                    } else if kl < self.cfg.desired_kl / 2.0 && kl > 0.0 {
                        self.opt.lr = (self.opt.lr * 1.5).min(1e-2);
                    }
                }

                let ratio = (logp - old_logp)?.exp()?;
                let s1 = (&ratio * &adv)?.neg()?;
                let s2 = (ratio.clamp(1.0 - clip, 1.0 + clip)? * &adv)?.neg()?;
                let surrogate = s1.maximum(&s2)?.mean_all()?;
                let vl = (&value - &ret)?.sqr()?;
                let value_loss = if self.cfg.clipped_value_loss {
                    let vc = (&old_v + (&value - &old_v)?.clamp(-clip, clip)?)?;
                    let vcl = (vc - &ret)?.sqr()?;
                    vl.maximum(&vcl)?.mean_all()?
                } else {
                    vl.mean_all()?
                };
                let mut loss = ((&surrogate + value_loss.affine(self.cfg.value_coef, 0.0)?)?
                    - entropy.affine(self.cfg.entropy_coef, 0.0)?)?;
                let mut expert = None;
                if let Some(d) = &self.demos {
                    let b = self.bc_batch();
                    let eidx: Vec<usize> = (0..b)
                        .map(|_| self.bc_rng.random_range(0..d.len()))
                        .collect();
                    let (eo, ea) = bc::batch(d, &eidx, &self.norm, &dev)?;
                    let tape = actor.forward_tape(&eo)?;
                    let bc = bc::bc_loss(&self.model.policy, self.cfg.bc_loss, tape.output(), &ea)?;
                    expert = Some(tape);
                    *st.bc.get_or_insert(0.0) += scalar(&bc)?;
                    loss = (loss + bc.affine(bc_coef, 0.0)?)?;
                }
                if let Some((anchor_mu, anchor_ls)) = &anchor {
                    let amu = nn::matrix(pick(anchor_mu, ad), ad, &dev)?;
                    let kl = self.model.policy.kl_from(&amu, anchor_ls, mu)?;
                    loss = (loss + kl.affine(self.cfg.anchor_coef, 0.0)?)?;
                }
                let total = scalar(&loss)?;
                if !total.is_finite() {
                    return Err(TrainError::Diverged(format!("PPO loss is {total}")));
                }
                let mut grads = loss.backward()?;
                let passes = [(actor, &actor_tape), (critic, &critic_tape)];
                let expert_pass = expert.as_ref().map(|t| (actor, t));
                for (net, tape) in passes.into_iter().chain(expert_pass) {
                    net.backward(tape, &mut grads)?;
                }
                st.grad_norm += self.opt.step(&grads, self.cfg.max_grad_norm)?;
                st.surrogate += scalar(&surrogate)?;
                st.value += scalar(&value_loss)?;
                st.entropy += scalar(&entropy)?;
                st.kl += kl;
                st.total += total;
                count += 1;
            }
        }
        let c = count.max(1) as f64;
        st.surrogate /= c;
        st.value /= c;
        st.entropy /= c;
        st.kl /= c;
        st.total /= c;
        st.grad_norm /= c;
        st.bc = st.bc.map(|b| b / c);
        st.lr = self.opt.lr;
        Ok(st)
    }
}

/// Everything a PPO or BC-PPO run needs.
pub struct PpoRun<E: RlEnv> {
    /// Settings.
    pub cfg: PpoConfig,
    /// The environments.
    pub env: E,
    /// The simulator task (evaluation, metadata); `None` for a toy environment.
    pub spec: Option<TaskSpec>,
    /// Action layout written into checkpoints.
    pub action: ActionSpec,
    /// Expert demos (BC-PPO) and their provenance.
    pub demos: Option<(DemoSet, DemoSource)>,
    /// Run folder.
    pub out: PathBuf,
    /// Seed.
    pub seed: u64,
    /// Continue from `out/checkpoints/last`.
    pub resume: bool,
    /// Device.
    pub device: Device,
    /// Set to stop early (the last checkpoint is saved).
    pub stop: Option<StopFlag>,
}

/// What a PPO run achieved.
#[derive(Debug, Clone, Serialize)]
pub struct PpoSummary {
    /// Iterations completed (including resumed ones).
    pub iterations: usize,
    /// Mean reward per step, per iteration of this invocation.
    pub mean_rewards: Vec<f64>,
    /// Mean return of finished episodes, per iteration (None when none finished).
    pub mean_returns: Vec<Option<f64>>,
    /// Best evaluated success (rate, iteration).
    pub best_success: Option<(f64, usize)>,
    /// The last checkpoint.
    pub last_checkpoint: PathBuf,
    /// Stopped by the stop flag.
    pub interrupted: bool,
    /// Environment steps per second (collection and update together).
    pub steps_per_s: f64,
    /// Environment steps per second of the rollouts alone (acting, the
    /// simulator, values and GAE).
    pub rollout_steps_per_s: f64,
    /// Samples per second of the updates alone (every epoch's pass over
    /// the rollout counted, BC-PPO's expert pairs not).
    pub update_samples_per_s: f64,
    /// Episodes of this invocation that ended because the physics diverged.
    pub diverged_episodes: u64,
}

/// PPO and BC-PPO as a [`Trainer`]: the learner, the environments it
/// rolls out in and the counters of this invocation.
pub struct PpoTrainer<E: RlEnv> {
    learner: PpoLearner,
    env: E,
    /// The warm start's checkpoint, scored before the first iteration.
    warm_start: bool,
    seed: u64,
    /// Raw observations of the environments (after the first reset).
    obs: Option<Vec<f32>>,
    /// Return of each environment's running episode.
    ep_ret: Vec<f64>,
    /// The temporal ensemble the environments execute.
    ensemble: ChunkEnsemble,
    env_steps: u64,
    /// lambda_BC of the last iteration.
    bc_coef: f64,
    mean_rewards: Vec<f64>,
    mean_returns: Vec<Option<f64>>,
    diverged_episodes: u64,
    steps_this_run: u64,
    rollout_s: f64,
    update_s: f64,
}

impl<E: RlEnv> Trainer for PpoTrainer<E> {
    fn restore(
        &mut self,
        meta: &CheckpointMeta,
        model: &ActorCritic,
        dir: &Path,
        name: &str,
    ) -> Result<()> {
        let l = &mut self.learner;
        l.model = l.transform.unfold(model, &meta.obs_norm)?;
        l.opt = AdamW::new(l.model.store.vars(), meta.progress.lr, l.cfg.weight_decay)?;
        let device = l.model.device.clone();
        checkpoint::load_optimizer(
            dir,
            name,
            &mut l.opt,
            meta.progress.optimizer_steps,
            &device,
        )?;
        l.norm = meta.obs_norm.clone();
        let start = meta.progress.completed;
        self.env_steps = meta.progress.env_steps;
        // Fresh random streams for the continued run.
        let seed = self.seed;
        l.rng = nn::rng(seed.wrapping_add(1).wrapping_add(start as u64 * 7919));
        l.bc_rng = nn::rng(seed.wrapping_add(2).wrapping_add(start as u64 * 7919));
        Ok(())
    }

    fn evaluate_at_start(&self) -> bool {
        self.warm_start
    }

    fn step(&mut self, it: usize) -> Result<Option<run::Step>> {
        let cfg = self.learner.cfg.clone();
        let nenv = self.env.num_envs();
        let gamma = cfg.gamma as f32;
        let mut obs = match self.obs.take() {
            Some(o) => o,
            None => self.env.reset()?,
        };
        let all_envs: Vec<usize> = (0..nenv).collect();
        let ti = std::time::Instant::now();
        let mut r = Rollout::default();
        let mut finished: Vec<f64> = vec![];
        let mut succ = 0usize;
        let learner = &mut self.learner;
        let ep_ret = &mut self.ep_ret;
        let sigma = learner.model.policy.std()?;
        for _ in 0..cfg.steps_per_env {
            let (o, a, lp, mu, v) = learner.act(&obs)?;
            let mut env_a = a.clone();
            learner.transform.to_env(&learner.norm, &obs, &mut env_a);
            let b = self.env.step(&self.ensemble.step(&all_envs, &env_a)?)?;
            for e in 0..nenv {
                let mut rew = b.rewards[e];
                ep_ret[e] += f64::from(rew);
                if b.timeouts[e] {
                    rew += gamma * v[e];
                }
                r.rewards.push(rew);
                r.dones.push(b.dones[e]);
                if b.dones[e] {
                    self.ensemble.reset(e);
                    self.diverged_episodes += u64::from(b.diverged[e]);
                    finished.push(ep_ret[e]);
                    succ += usize::from(b.successes[e]);
                    ep_ret[e] = 0.0;
                }
                r.sigma.extend_from_slice(&sigma);
            }
            r.obs.extend(o);
            r.actions.extend(a);
            r.logp.extend(lp);
            r.mu.extend(mu);
            r.values.extend(v);
            obs = b.obs;
        }
        let last_v = learner.values(&obs)?;
        self.obs = Some(obs);
        let (ret, adv) = gae(&r.rewards, &r.values, &r.dones, &last_v, cfg.gamma, cfg.lam);
        let m = adv.iter().map(|&a| f64::from(a)).sum::<f64>() / adv.len() as f64;
        let var = adv.iter().map(|&a| (f64::from(a) - m).powi(2)).sum::<f64>()
            / (adv.len().max(2) - 1) as f64;
        let sd = var.sqrt() + 1e-8;
        r.advantages = adv
            .iter()
            .map(|&a| ((f64::from(a) - m) / sd) as f32)
            .collect();
        r.returns = ret;
        self.rollout_s += ti.elapsed().as_secs_f64();
        let tu = std::time::Instant::now();
        let bc_coef = cfg.bc_coef * cfg.bc_coef_decay.powi(it as i32 - 1);
        if cfg.schedule == PpoLrSchedule::Linear {
            learner.opt.lr = cfg.lr * (1.0 - (it - 1) as f64 / cfg.iterations.max(1) as f64);
        }
        let st = learner.update(&r, bc_coef)?;
        self.update_s += tu.elapsed().as_secs_f64();
        self.bc_coef = bc_coef;
        let n_steps = (nenv * cfg.steps_per_env) as u64;
        self.env_steps += n_steps;
        self.steps_this_run += n_steps;
        let mean_reward =
            r.rewards.iter().map(|&x| f64::from(x)).sum::<f64>() / r.rewards.len() as f64;
        let mean_return =
            (!finished.is_empty()).then(|| finished.iter().sum::<f64>() / finished.len() as f64);
        self.mean_rewards.push(mean_reward);
        self.mean_returns.push(mean_return);
        let row = LogRow {
            env_steps: Some(self.env_steps),
            train_loss: Some(st.total),
            surrogate_loss: Some(st.surrogate),
            value_loss: Some(st.value),
            entropy: Some(st.entropy),
            bc_loss: st.bc,
            bc_coef: learner.demos.is_some().then_some(bc_coef),
            kl: Some(st.kl),
            lr: Some(st.lr),
            mean_reward: Some(mean_reward),
            mean_return,
            success: (!finished.is_empty()).then(|| succ as f64 / finished.len() as f64),
            grad_norm: Some(st.grad_norm),
            steps_per_s: Some(n_steps as f64 / ti.elapsed().as_secs_f64().max(1e-9)),
            ..Default::default()
        };
        Ok(Some(run::Step {
            row,
            loss: None,
            interrupted: false,
        }))
    }

    fn record(&self, meta: &mut CheckpointMeta) {
        meta.obs_norm = self.learner.norm.clone();
        meta.progress.env_steps = self.env_steps;
        meta.progress.bc_coef = self.learner.demos.is_some().then_some(self.bc_coef);
    }

    fn saved_model(&self) -> Result<ActorCritic> {
        self.learner.saved_model()
    }

    fn eval_actions(&self, rows: Vec<f32>) -> Result<Vec<f32>> {
        self.learner.mean_env_actions(rows)
    }

    fn optimizer(&self) -> &AdamW {
        &self.learner.opt
    }
}

/// Runs PPO (or BC-PPO when `cfg.bc_coef > 0` and demos are given).
pub fn train_ppo<E: RlEnv>(run: PpoRun<E>, progress: Progress<'_>) -> Result<PpoSummary> {
    let PpoRun {
        mut cfg,
        env,
        spec,
        action,
        demos,
        out,
        seed,
        resume,
        device,
        stop,
    } = run;
    cfg.validate()?;
    let (od, ad) = (env.obs_dim(), env.act_dim());
    let nenv = env.num_envs();
    // A warm start's actor is the BC network as it was trained (its
    // standardisation and residual base unfolded from the checkpoint), with
    // its shape, activation and chunks.
    let warm = match &cfg.warm_start {
        Some(ws) => {
            let (m, bc_model) = checkpoint::load(Path::new(ws), &device)?;
            crate::sim::warn_other_revision(&format!("warm start {ws}"), m.sim_revision);
            let chunk = m.chunk;
            if m.arch.obs_dim != od || m.arch.act_dim != ad * chunk {
                return Err(TrainError::Dimension(format!(
                    "warm start {ws}: its actor maps {} observation values to {} actions \
                     (chunks of {chunk}), the environment has {od} and {ad}",
                    m.arch.obs_dim, m.arch.act_dim
                )));
            }
            let transform = m.action_transform(&action.limits())?;
            let unfolded = transform.unfold(&bc_model, &m.obs_norm)?;
            cfg.actor_hidden = unfolded.arch.actor_hidden.clone();
            cfg.activation = m.arch.activation;
            Some((ws.clone(), m, unfolded, transform))
        }
        None => None,
    };
    // Actions per prediction: a warm start from a chunking BC policy keeps
    // its chunks (the policy's action is the whole chunk, and the
    // environments execute their temporal ensemble, as deployment does).
    let chunk = warm.as_ref().map_or(1, |w| w.1.chunk);
    let mut learner = PpoLearner::new(&cfg, od, ad * chunk, seed, &device)?;
    if cfg.action_centre == ActionCentre::Previous {
        let Some(task) = spec.as_ref().map(|s| s.kind) else {
            return Err(TrainError::Config(
                "action_centre = \"previous\" needs a simulated task".into(),
            ));
        };
        learner.transform = super::action::previous_target_transform(task, &cfg.obs_keys, &action)?;
    }
    let mut source = None;
    if let Some((set, src)) = demos {
        if set.is_empty() {
            return Err(TrainError::Empty(
                "the expert demos have no state-action pairs".into(),
            ));
        }
        if set.obs_dim != od || set.act_dim != ad {
            return Err(TrainError::Dimension(format!(
                "the demos have {} + {} values per step, the environment {od} + {ad}",
                set.obs_dim, set.act_dim
            )));
        }
        learner.demos = Some(set);
        source = Some(src);
    }
    // The expert's targets as steps from its previous ones (exact: the
    // base reads the raw previous target back through the normaliser).
    if let (ActionCentre::Previous, Some(d)) = (cfg.action_centre, learner.demos.as_mut()) {
        learner
            .transform
            .from_env(&learner.norm, &d.obs, &mut d.actions);
    }
    let algorithm = if learner.demos.is_some() {
        "bc-ppo"
    } else {
        "ppo"
    };
    if let Some((ws, m, bc_model, transform)) = warm {
        learner
            .model
            .store
            .load_from(&bc_model.store.to_map(), "actor.", Path::new(&ws))?;
        if m.obs_norm.dim() == od {
            learner.norm = m.obs_norm.clone();
            learner.norm.enabled = cfg.normalize_obs;
            learner.update_norm = false;
        }
        // BC-PPO's expert pairs in the policy's action space (chunked as
        // BC's were).
        if let Some(d) = learner.demos.as_mut() {
            if chunk > 1 {
                *d = d.chunked(chunk);
            }
            transform.from_env(&learner.norm, &d.obs, &mut d.actions);
        }
        learner.transform = transform;
        learner.anchor = (cfg.anchor_coef > 0.0).then_some(bc_model.policy);
        tracing::info!("warm start from {ws} (exploration from BC's learned std)");
    }
    let mut meta = CheckpointMeta {
        algorithm: algorithm.into(),
        code_version: CODE_VERSION.into(),
        created_unix: 0,
        task: spec
            .as_ref()
            .map(|s| s.kind.name().to_string())
            .unwrap_or_else(|| "toy".into()),
        obs_keys: cfg.obs_keys.clone(),
        arch: learner.saved_model()?.arch.clone(),
        obs_norm: learner.norm.clone(),
        action,
        dataset: source,
        hyper_parameters: serde_json::to_value(&cfg).unwrap_or_default(),
        seed,
        progress: TrainProgress {
            lr: cfg.lr,
            ..Default::default()
        },
        action_norm: None,
        chunk,
        sim_revision: spec.as_ref().map(|_| crate::sim::SIM_REVISION),
    };
    let settings = RunSettings {
        out,
        steps: cfg.iterations,
        eval_every: cfg.eval_every,
        save_every: cfg.save_every,
        numbered: "iter",
        resume,
        device,
        stop,
        evaluation: spec.map(|spec| Evaluation {
            spec,
            obs_keys: cfg.obs_keys.clone(),
            episodes: cfg.eval_episodes,
            seed,
            threads: cfg.threads,
            chunk,
            act_dim: ad,
        }),
    };
    let mut trainer = PpoTrainer {
        learner,
        env,
        warm_start: cfg.warm_start.is_some(),
        seed,
        obs: None,
        ep_ret: vec![0f64; nenv],
        ensemble: ChunkEnsemble::new(chunk, ad, nenv),
        env_steps: 0,
        bc_coef: 0.0,
        mean_rewards: vec![],
        mean_returns: vec![],
        diverged_episodes: 0,
        steps_this_run: 0,
        rollout_s: 0.0,
        update_s: 0.0,
    };
    let outcome = run::run(&mut trainer, &mut meta, settings, progress)?;
    let steps = trainer.steps_this_run;
    Ok(PpoSummary {
        iterations: outcome.completed,
        mean_rewards: trainer.mean_rewards,
        mean_returns: trainer.mean_returns,
        best_success: outcome.best,
        last_checkpoint: outcome.last_checkpoint,
        interrupted: outcome.interrupted,
        steps_per_s: steps as f64 / outcome.seconds.max(1e-9),
        rollout_steps_per_s: steps as f64 / trainer.rollout_s.max(1e-9),
        update_samples_per_s: (steps * cfg.epochs as u64) as f64 / trainer.update_s.max(1e-9),
        diverged_episodes: trainer.diverged_episodes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gae_matches_a_hand_computed_example() {
        // One environment, three steps, the episode ends after step 1.
        let rewards = [1.0f32, 2.0, 3.0];
        let values = [0.5f32, 1.0, 1.5];
        let dones = [false, true, false];
        let last = [2.0f32];
        let (g, l) = (0.9f64, 0.8f64);
        let (ret, adv) = gae(&rewards, &values, &dones, &last, g, l);
        // t=2: delta = 3 + 0.9*2 - 1.5 = 3.3; A = 3.3
        // t=1: terminal: delta = 2 - 1 = 1; A = 1
        // t=0: delta = 1 + 0.9*1.0 - 0.5 = 1.4; A = 1.4 + 0.72*1 = 2.12
        let want = [2.12f32, 1.0, 3.3];
        for i in 0..3 {
            assert!(
                (adv[i] - want[i]).abs() < 1e-5,
                "{i}: {} vs {}",
                adv[i],
                want[i]
            );
            assert!((ret[i] - (want[i] + values[i])).abs() < 1e-5);
        }
    }

    #[test]
    fn gae_interleaves_environments() {
        // Two environments, two steps: env 0 never ends, env 1 ends at t=0.
        let rewards = [1.0f32, 0.0, 1.0, 1.0];
        let values = [0.0f32; 4];
        let dones = [false, true, false, false];
        let (_, adv) = gae(&rewards, &values, &dones, &[0.0, 10.0], 0.5, 1.0);
        assert!((adv[0] - 1.5).abs() < 1e-6); // 1 + 0.5 * 1
        assert!((adv[1] - 0.0).abs() < 1e-6); // terminal, reward 0
        assert!((adv[2] - 1.0).abs() < 1e-6);
        assert!((adv[3] - 6.0).abs() < 1e-6); // 1 + 0.5 * 10
    }
}
