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

use std::ops::Range;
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
use super::env::{one_group, RlEnv};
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

/// One step's rewards of every (environment, group), `[e * groups + g]`,
/// each divided by the running deviation of its group's discounted return
/// (`norm`, updated with this step's): groups whose rewards differ in scale
/// by orders of magnitude give their value heads targets of one scale, and
/// no head's errors dominate the critic's gradient. `returns` carries each
/// pair's discounted return, restarted where its episode ended.
fn scaled_rewards(
    norm: &mut ObsNorm,
    returns: &mut [f64],
    rewards: &[f32],
    dones: &[bool],
    gamma: f32,
) -> Vec<f32> {
    let gs = norm.dim().max(1);
    let mut rows = Vec::with_capacity(rewards.len());
    for (k, (ret, &r)) in returns.iter_mut().zip(rewards).enumerate() {
        *ret = *ret * f64::from(gamma) + f64::from(r);
        rows.push(*ret as f32);
        if dones.get(k / gs).copied().unwrap_or(false) {
            *ret = 0.0;
        }
    }
    norm.update(&rows);
    rewards
        .iter()
        .enumerate()
        .map(|(k, &r)| (f64::from(r) / (norm.var[k % gs].sqrt() + 1e-8)) as f32)
        .collect()
}

/// Advantages stored `[k * groups + g]`, each group standardised over the
/// batch on its own (zero mean, unit sample deviation).
pub fn normalise_advantages(adv: &[f32], groups: usize) -> Vec<f32> {
    let g = groups.max(1);
    let rows = adv.len() / g;
    let mut out = vec![0f32; adv.len()];
    for c in 0..g {
        let col = || adv.iter().skip(c).step_by(g).map(|&a| f64::from(a));
        let m = col().sum::<f64>() / rows.max(1) as f64;
        let var = col().map(|a| (a - m).powi(2)).sum::<f64>() / (rows.max(2) - 1) as f64;
        let sd = var.sqrt() + 1e-8;
        for (o, a) in out.iter_mut().skip(c).step_by(g).zip(col()) {
            *o = ((a - m) / sd) as f32;
        }
    }
    out
}

/// One iteration's transitions, step-major. The per-group fields (`logp`
/// to `advantages`) hold one value per reward group of each transition,
/// `[(t * n_envs + e) * groups + g]`.
#[derive(Debug, Default, Clone)]
pub struct Rollout {
    /// Normalised observations.
    pub obs: Vec<f32>,
    /// Sampled (unclamped) normalised actions.
    pub actions: Vec<f32>,
    /// Log-probabilities under the acting policy, per group.
    pub logp: Vec<f32>,
    /// Means of the acting policy.
    pub mu: Vec<f32>,
    /// Values of the acting critic, per group.
    pub values: Vec<f32>,
    /// Rewards (with time-out bootstrapping), per group.
    pub rewards: Vec<f32>,
    /// Episode ended after the step (repeated per group).
    pub dones: Vec<bool>,
    /// Returns from GAE, per group.
    pub returns: Vec<f32>,
    /// Normalised advantages, per group.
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
    /// The reward groups' action dimensions ([`RlEnv::reward_groups`]),
    /// one value head and one surrogate each.
    groups: Vec<Range<usize>>,
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(f64::from(t.to_scalar::<f32>()?))
}

impl PpoLearner {
    /// A fresh learner for `obs_dim -> act_dim` whose reward comes in
    /// `groups`, consecutive ranges that cover the action dimensions (one
    /// group: `[0..act_dim]`).
    pub fn new(
        cfg: &PpoConfig,
        obs_dim: usize,
        act_dim: usize,
        groups: Vec<Range<usize>>,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        cfg.validate()?;
        let covers = !groups.is_empty()
            && groups.iter().all(|g| !g.is_empty())
            && groups.first().is_some_and(|g| g.start == 0)
            && groups.last().is_some_and(|g| g.end == act_dim)
            && groups.windows(2).all(|w| w[0].end == w[1].start);
        if !covers {
            return Err(TrainError::Dimension(format!(
                "reward groups {groups:?} do not cover the {act_dim} action dimensions in order"
            )));
        }
        let arch = Arch {
            obs_dim,
            act_dim,
            actor_hidden: cfg.actor_hidden.clone(),
            critic_hidden: cfg.critic_hidden.clone(),
            activation: cfg.activation,
            init_std: cfg.init_std,
            value_heads: groups.len(),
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
            groups,
        })
    }

    /// Reward groups, each with its value head and advantage.
    pub fn groups(&self) -> usize {
        self.groups.len()
    }

    /// Samples actions for raw observations (updating the normaliser);
    /// returns the normalised observations, actions, log-probabilities
    /// (per group), means and values (per group).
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
        let logp = self
            .model
            .policy
            .log_prob_groups(&mu_t, &at, &self.groups)?;
        let logp: Vec<f32> = logp.flatten_all()?.to_vec1()?;
        let v: Vec<f32> = self.model.value(&x)?.flatten_all()?.to_vec1()?;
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

    /// Values of raw observations, per group (normaliser not updated).
    pub fn values(&self, raw: &[f32]) -> Result<Vec<f32>> {
        let mut o = raw.to_vec();
        self.norm.apply(&mut o);
        let x = nn::matrix(o, self.model.arch.obs_dim, &self.model.device)?;
        Ok(self.model.value(&x)?.flatten_all()?.to_vec1()?)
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
        let gs = self.groups.len();
        let n = r.obs.len() / od.max(1);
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
                let old_logp = nn::matrix(pick(&r.logp, gs), gs, &dev)?;
                let adv = nn::matrix(pick(&r.advantages, gs), gs, &dev)?;
                let ret = nn::matrix(pick(&r.returns, gs), gs, &dev)?;
                let old_v = nn::matrix(pick(&r.values, gs), gs, &dev)?;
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
                let logp = self.model.policy.log_prob_groups(mu, &act, &self.groups)?;
                let value = critic_tape.output();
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

                // Each group's clipped surrogate on its own dimensions'
                // ratio, and each head's value loss, summed over groups.
                let ratio = (logp - old_logp)?.exp()?;
                let s1 = (&ratio * &adv)?.neg()?;
                let s2 = (ratio.clamp(1.0 - clip, 1.0 + clip)? * &adv)?.neg()?;
                let surrogate = s1.maximum(&s2)?.sum(1)?.mean_all()?;
                let vl = (value - &ret)?.sqr()?;
                let vl = if self.cfg.clipped_value_loss {
                    let vc = (&old_v + (value - &old_v)?.clamp(-clip, clip)?)?;
                    vl.maximum(&(vc - &ret)?.sqr()?)?
                } else {
                    vl
                };
                let value_loss = vl.sum(1)?.mean_all()?;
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
    /// With reward groups: the running statistics of each group's
    /// discounted return, and each (environment, group)'s return so far.
    return_norm: Option<ObsNorm>,
    disc_return: Vec<f64>,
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
        // The sidecar's check held its statistics to the critic's heads.
        if let (Some(own), Some(saved)) = (self.return_norm.as_mut(), &meta.progress.return_norm) {
            *own = saved.clone();
        }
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
        // The environments' own rewards (before scaling and bootstrapping).
        let mut reward_sum = 0f64;
        let learner = &mut self.learner;
        let ep_ret = &mut self.ep_ret;
        let sigma = learner.model.policy.std()?;
        let gs = learner.groups();
        for _ in 0..cfg.steps_per_env {
            let (o, a, lp, mu, v) = learner.act(&obs)?;
            let mut env_a = a.clone();
            learner.transform.to_env(&learner.norm, &obs, &mut env_a);
            let b = self.env.step(&self.ensemble.step(&all_envs, &env_a)?)?;
            let parts = if gs == 1 {
                &b.rewards
            } else {
                &b.group_rewards
            };
            if parts.len() != nenv * gs {
                return Err(TrainError::Dimension(format!(
                    "{} rewards for {nenv} environments of {gs} reward groups",
                    parts.len()
                )));
            }
            let scale = self
                .return_norm
                .as_mut()
                .map(|n| scaled_rewards(n, &mut self.disc_return, parts, &b.dones, gamma));
            for (e, ret) in ep_ret.iter_mut().enumerate().take(nenv) {
                *ret += f64::from(b.rewards[e]);
                reward_sum += f64::from(b.rewards[e]);
                for g in 0..gs {
                    let k = e * gs + g;
                    let mut rew = scale.as_ref().map_or(parts[k], |s| s[k]);
                    if b.timeouts[e] {
                        rew += gamma * v[k];
                    }
                    r.rewards.push(rew);
                    r.dones.push(b.dones[e]);
                }
                if b.dones[e] {
                    self.ensemble.reset(e);
                    self.diverged_episodes += u64::from(b.diverged[e]);
                    finished.push(*ret);
                    succ += usize::from(b.successes[e]);
                    *ret = 0.0;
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
        // Each (environment, group) pair is its own GAE sequence.
        let (ret, adv) = gae(&r.rewards, &r.values, &r.dones, &last_v, cfg.gamma, cfg.lam);
        r.advantages = normalise_advantages(&adv, gs);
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
        let mean_reward = reward_sum / n_steps.max(1) as f64;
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
        meta.progress.return_norm = self.return_norm.clone();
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
    let groups = if cfg.split_advantages {
        let groups = env.reward_groups();
        if groups.len() < 2 {
            return Err(TrainError::Config(
                "split_advantages: these environments' reward comes in one group".into(),
            ));
        }
        if chunk > 1 {
            return Err(TrainError::Config(
                "split_advantages takes no warm start that predicts chunks".into(),
            ));
        }
        groups
    } else {
        one_group(ad * chunk)
    };
    let mut learner = PpoLearner::new(&cfg, od, ad * chunk, groups, seed, &device)?;
    let heads = learner.groups();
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
        return_norm: (heads > 1).then(|| ObsNorm::new(heads, true)),
        disc_return: vec![0f64; nenv * heads],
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

    #[test]
    fn each_group_rewards_are_scaled_by_its_own_return_deviation() {
        // Two environments, two groups: group 1 pays 100 times group 0's
        // (random) rewards; episodes of 10 steps.
        let mut norm = ObsNorm::new(2, true);
        let mut returns = vec![0f64; 4];
        let mut rng = nn::rng(5);
        let mut last = vec![];
        for t in 0..400 {
            let r0: Vec<f32> = (0..2).map(|_| rng.random_range(0.0..1.0)).collect();
            let rewards = [r0[0], 100.0 * r0[0], r0[1], 100.0 * r0[1]];
            let done = t % 10 == 9;
            last = scaled_rewards(&mut norm, &mut returns, &rewards, &[done, done], 0.9);
            if done {
                assert!(returns.iter().all(|&r| r == 0.0), "{returns:?}");
            }
        }
        // The same rewards after scaling, each about a return deviation's
        // fraction of one.
        for e in 0..2 {
            let (a, b) = (last[2 * e], last[2 * e + 1]);
            assert!((a - b).abs() < 1e-3 * a.abs().max(1e-3), "{last:?}");
            assert!(a.abs() < 2.0, "{last:?}");
        }
        assert!(
            (norm.var[1] / norm.var[0] - 1e4).abs() < 1.0,
            "{:?}",
            norm.var
        );
    }

    #[test]
    fn advantages_are_standardised_per_group() {
        // Group 0 around 100 with spread 1, group 1 around 0 with spread 1000.
        let adv: Vec<f32> = (0..8)
            .flat_map(|k| {
                let s = if k % 2 == 0 { 1.0 } else { -1.0 };
                [100.0 + s, 1000.0 * s]
            })
            .collect();
        let out = normalise_advantages(&adv, 2);
        for g in 0..2 {
            let col: Vec<f64> = out
                .iter()
                .skip(g)
                .step_by(2)
                .map(|&a| f64::from(a))
                .collect();
            let m = col.iter().sum::<f64>() / 8.0;
            let var = col.iter().map(|a| (a - m).powi(2)).sum::<f64>() / 7.0;
            assert!(
                m.abs() < 1e-6 && (var - 1.0).abs() < 1e-4,
                "group {g}: {col:?}"
            );
        }
        // One group: the whole batch, as PPO always standardised it.
        let one = normalise_advantages(&[1.0, 2.0, 3.0], 1);
        assert!((one[0] + 1.0).abs() < 1e-6 && one[1].abs() < 1e-6 && (one[2] - 1.0).abs() < 1e-6);
    }

    /// One update of a 2-dimensional policy in two reward groups on a
    /// rollout whose group 0 has no advantage: the second dimension's std
    /// moves and the first's does not (no entropy bonus to move it).
    fn log_std_after_update(groups: Vec<Range<usize>>) -> Vec<f32> {
        let cfg = PpoConfig {
            actor_hidden: vec![8],
            critic_hidden: vec![8],
            epochs: 1,
            mini_batches: 1,
            entropy_coef: 0.0,
            schedule: PpoLrSchedule::Fixed,
            lr: 1e-2,
            ..PpoConfig::default()
        };
        let gs = groups.len();
        let mut l = PpoLearner::new(&cfg, 1, 2, groups, 3, &Device::Cpu).unwrap();
        let obs: Vec<f32> = (0..32).map(|i| i as f32 / 32.0 - 0.5).collect();
        let (o, a, logp, mu, v) = l.act(&obs).unwrap();
        let sigma = l.model.policy.std().unwrap();
        // Group 1 (or the only group): +1 where the second action is above
        // its mean, -1 below; group 0: zero.
        let mut adv = vec![0f32; 32 * gs];
        for k in 0..32 {
            adv[k * gs + gs - 1] = if a[2 * k + 1] > mu[2 * k + 1] {
                1.0
            } else {
                -1.0
            };
        }
        let r = Rollout {
            obs: o,
            actions: a,
            logp,
            mu,
            returns: v.clone(),
            values: v,
            advantages: adv,
            sigma: sigma.iter().copied().cycle().take(64).collect(),
            ..Rollout::default()
        };
        l.update(&r, 0.0).unwrap();
        l.model.policy.std().unwrap()
    }

    #[test]
    fn each_group_advantage_moves_only_its_own_action_dimensions() {
        let before = PpoLearner::new(&PpoConfig::default(), 1, 2, one_group(2), 3, &Device::Cpu)
            .unwrap()
            .model
            .policy
            .std()
            .unwrap();
        let split = log_std_after_update(vec![0..1, 1..2]);
        assert!(
            (split[0] - before[0]).abs() < 1e-7,
            "{split:?} from {before:?}"
        );
        assert!(
            (split[1] - before[1]).abs() > 1e-4,
            "{split:?} from {before:?}"
        );
        // One group: the second dimension's advantage moves the first's std too.
        let joint = log_std_after_update(one_group(2));
        assert!(
            (joint[0] - before[0]).abs() > 1e-4,
            "{joint:?} from {before:?}"
        );
    }

    #[test]
    #[allow(clippy::single_range_in_vec_init)] // one-range groups are the point
    fn reward_groups_must_cover_the_actions_in_order() {
        let cfg = PpoConfig::default();
        for groups in [vec![0..1], vec![0..1, 2..3], vec![1..3], vec![0..3, 3..3]] {
            let e = PpoLearner::new(&cfg, 1, 3, groups.clone(), 0, &Device::Cpu)
                .err()
                .unwrap_or_else(|| panic!("{groups:?} accepted"));
            assert!(e.to_string().contains("do not cover"), "{e}");
        }
    }
}
