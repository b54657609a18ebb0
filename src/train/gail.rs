//! GAIL and Wasserstein GAIL (Wd-GAIL; thesis sections 3.4.3, 4.4.1): the
//! existing PPO ([`super::ppo::PpoLearner`], unchanged) as the generator,
//! rewarded by a discriminator (JS-GAIL) or critic (Wasserstein) MLP over
//! (normalised observation, action) pairs.
//!
//! - JS-GAIL: the discriminator's logit `D` is trained by logistic
//!   regression, expert pairs as 1; the reward is
//!   `log sigma(D) - log(1 - sigma(D)) = D`.
//! - Wasserstein: the critic minimises `E_pi[D] - E_E[D] + lambda_GP
//!   E[(|grad_x D(x^)| - 1)^2]` on random interpolates `x^` of expert and
//!   policy pairs; the reward is `D`.
//!
//! candle has no double backward, so the gradient penalty's input gradient
//! is built as an explicit tensor expression of the weights and
//! pre-activations ([`Discriminator::input_grad`]: `grad_x D = W_1
//! diag(s'(z_1)) W_2 ... w_L` with `s'` a differentiable tensor function),
//! through which autograd then takes the penalty to the weights.
//!
//! The observation normaliser starts from the demos' statistics and then
//! follows the rollouts, as PPO's does. Every iteration collects a PPO
//! rollout, takes `epochs x mini_batches / update_ratio` discriminator
//! steps on it against the expert pairs (the thesis' 5:1; the expert's
//! actions carry the policy's current exploration noise, so the
//! discriminator compares the actions' means, not their noise), rewards the
//! rollout with the updated discriminator, scales the rewards by the
//! running spread of their discounted return and runs PPO's update. Every
//! episode end but a failure is bootstrapped: the imitation reward
//! does not stop at the task's success, so ending there must not change
//! the return. On a task that commands only some joints (hand-pose) the
//! policy acts on those alone, and its checkpoints hold the full 21-wide
//! actor (the others' outputs are the home pose), so `eval` and `bench`
//! load them as any other.

use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::action::ActionSpec;
use super::checkpoint::{self, CheckpointMeta, TrainProgress, CODE_VERSION};
use super::config::{PpoConfig, PpoLrSchedule};
use super::demos::{DemoSet, DemoSource};
use super::env::{one_group, RlEnv, StepBatch};
use super::error::{io_err, Result, TrainError};
use super::log::{LogRow, Progress};
use super::model::{check_hidden, ActorCritic, Arch};
use super::nn::{self, Activation, Mlp, ObsNorm, ParamStore};
use super::optim::AdamW;
use super::ppo::{gae, normalise_advantages, PpoLearner, Rollout};
use super::run::{self, Evaluation, RunSettings, StopFlag, Trainer};
use crate::sim::{TaskKind, TaskSpec};

/// Which adversarial objective the discriminator learns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum GailVariant {
    /// The Wasserstein critic with gradient penalty (Wd-GAIL, the thesis').
    Wasserstein,
    /// The Jensen-Shannon discriminator of the original GAIL.
    Js,
}

/// GAIL settings: the generator's PPO and the discriminator's own.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GailConfig {
    /// Objective. Default `wasserstein`.
    pub variant: GailVariant,
    /// The generator (PPO's settings; `bc_coef` and `warm_start` must stay
    /// unset). Default [`PpoConfig::default`] with 300 iterations, an
    /// evaluation of 10 episodes every 10, and a quieter, steadier policy:
    /// initial std 0.2, no entropy bonus and a fixed rate of 3e-4. The
    /// discriminator tells the policy's sampled actions from the expert's
    /// by their noise first; PPO's std 1, its entropy bonus (which grew the
    /// std) and the adaptive rate (which fell to its 1e-5 floor at small
    /// stds) left hand-pose at 0% after 300 iterations (see BENCHMARKS.md,
    /// Wd-GAIL).
    pub generator: PpoConfig,
    /// Hidden sizes of the discriminator. Default 256, 128, 64 (the thesis).
    pub disc_hidden: Vec<usize>,
    /// Hidden activation of the discriminator. Default `tanh`, smooth, so
    /// the gradient penalty reaches every weight.
    pub disc_activation: Activation,
    /// Discriminator learning rate (Adam). Default 3e-4.
    pub disc_lr: f64,
    /// Expert and policy pairs per discriminator step (each). Default 256.
    pub disc_batch_size: usize,
    /// lambda_GP, the weight of the gradient penalty. Default 10 (the
    /// thesis); it applies to both variants (0 = none).
    pub grad_penalty: f64,
    /// Generator to discriminator gradient steps per iteration: PPO takes
    /// `epochs x mini_batches` and the discriminator that divided by this
    /// (at least one). Default 5, the thesis' 5:1.
    pub update_ratio: usize,
    /// Divide the imitation rewards by the running standard deviation of
    /// their discounted return (clipped to ±10), so the critic's targets
    /// keep a unit scale whatever the discriminator's. Default on.
    pub normalize_reward: bool,
    /// Filter key of the expert demos. Default `train`.
    pub train_key: String,
}

impl Default for GailConfig {
    fn default() -> Self {
        GailConfig {
            variant: GailVariant::Wasserstein,
            generator: PpoConfig {
                iterations: 300,
                eval_every: 10,
                eval_episodes: 10,
                init_std: 0.2,
                entropy_coef: 0.0,
                schedule: PpoLrSchedule::Fixed,
                lr: 3e-4,
                ..PpoConfig::default()
            },
            disc_hidden: vec![256, 128, 64],
            disc_activation: Activation::Tanh,
            disc_lr: 3e-4,
            disc_batch_size: 256,
            grad_penalty: 10.0,
            update_ratio: 5,
            normalize_reward: true,
            train_key: "train".into(),
        }
    }
}

impl GailConfig {
    /// The defaults for a task: hand-pose observes its 15 hand and wrist
    /// joint angles (the target is the same every episode, so nothing else
    /// is needed), the others PPO's default observation.
    pub fn for_task(spec: &TaskSpec) -> Self {
        let mut cfg = GailConfig::default();
        if spec.kind == TaskKind::HandPose {
            cfg.generator.obs_keys = vec!["hand_joint_pos".into()];
        }
        cfg
    }

    /// Checks ranges; the error names the field.
    pub fn validate(&self) -> Result<()> {
        self.generator.validate()?;
        let bad = |m: String| Err(TrainError::Config(m));
        if self.generator.bc_coef != 0.0 || self.generator.warm_start.is_some() {
            return bad(
                "generator.bc_coef and generator.warm_start are BC-PPO's, not GAIL's".into(),
            );
        }
        if self.generator.action_centre != super::config::ActionCentre::Limits {
            return bad(
                "generator.action_centre must be \"limits\": the discriminator compares the \
                 policy's actions with the demos', which span the joint limits"
                    .into(),
            );
        }
        check_hidden("disc_hidden", &self.disc_hidden).map_err(TrainError::Config)?;
        if !(self.disc_lr.is_finite() && self.disc_lr > 0.0) {
            return bad(format!(
                "disc_lr is {} (must be finite and > 0)",
                self.disc_lr
            ));
        }
        if !(self.grad_penalty.is_finite() && self.grad_penalty >= 0.0) {
            return bad(format!(
                "grad_penalty is {} (must be finite and >= 0)",
                self.grad_penalty
            ));
        }
        if !(1..=super::config::MAX_BATCH).contains(&self.disc_batch_size) {
            return bad(format!(
                "disc_batch_size is {} (must be 1 to {})",
                self.disc_batch_size,
                super::config::MAX_BATCH
            ));
        }
        if self.update_ratio == 0 {
            return bad("update_ratio is 0 (must be at least 1)".into());
        }
        Ok(())
    }

    /// Discriminator steps per iteration.
    pub fn disc_steps(&self) -> usize {
        (self.generator.epochs * self.generator.mini_batches / self.update_ratio).max(1)
    }
}

/// The discriminator (or critic): an MLP from a pair to one logit, on
/// candle's autograd, with its input gradient as a differentiable tensor
/// expression.
pub struct Discriminator {
    /// Its parameters (`disc.{i}.weight` `(in, out)`, `disc.{i}.bias`).
    pub store: ParamStore,
    mlp: Mlp,
}

impl Discriminator {
    /// `in_dim -> hidden... -> 1`, PyTorch's default initialisation from `seed`.
    pub fn new(
        in_dim: usize,
        hidden: &[usize],
        activation: Activation,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let mut store = ParamStore::new();
        let mut rng = nn::rng(seed);
        let mlp = Mlp::new(
            &mut store, "disc", in_dim, hidden, 1, activation, &mut rng, device,
        )?;
        Ok(Discriminator { store, mlp })
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.mlp.in_dim()
    }

    fn act(&self, z: &Tensor) -> Result<Tensor> {
        Ok(match self.mlp.activation() {
            Activation::Relu => z.relu()?,
            Activation::Elu => z.elu(1.0)?,
            Activation::Tanh => z.tanh()?,
        })
    }

    /// The activation's derivative at the pre-activations `z`, as a tensor
    /// expression autograd differentiates further (ReLU's is a step, whose
    /// derivative is 0 almost everywhere).
    fn act_derivative(&self, z: &Tensor) -> Result<Tensor> {
        Ok(match self.mlp.activation() {
            Activation::Relu => z.gt(0.0)?.to_dtype(DType::F32)?,
            // exp(min(z, 0)) = exp(-relu(-z)).
            Activation::Elu => z.neg()?.relu()?.neg()?.exp()?,
            Activation::Tanh => z.tanh()?.sqr()?.affine(-1.0, 1.0)?,
        })
    }

    /// Pre-activations of every hidden layer and the output `(batch,)`.
    fn forward_keep(&self, x: &Tensor) -> Result<(Vec<Tensor>, Tensor)> {
        let n = self.mlp.layers().len();
        let mut zs = Vec::with_capacity(n);
        let mut h = x.clone();
        for (i, (w, b)) in self.mlp.layers().iter().enumerate() {
            let z = h.matmul(w.as_tensor())?.broadcast_add(b.as_tensor())?;
            if i + 1 < n {
                h = self.act(&z)?;
                zs.push(z);
            } else {
                h = z;
            }
        }
        Ok((zs, h.squeeze(1)?))
    }

    /// `D(x)` of a `(batch, in)` tensor, shape `(batch,)`, differentiable in
    /// the weights.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.forward_keep(x)?.1)
    }

    /// `grad_x D(x)`, shape `(batch, in)`: the chain rule written out,
    /// `g_L = w_L^T`, `g_{l-1} = (g_l * s'(z_l)) W_l^T`, differentiable in the
    /// weights (the penalty's parameter gradient flows through it).
    pub fn input_grad(&self, x: &Tensor) -> Result<Tensor> {
        let (zs, _) = self.forward_keep(x)?;
        let batch = x.dim(0)?;
        let n = self.mlp.layers().len();
        let w_last = self.mlp.layers()[n - 1].0.as_tensor();
        let width = w_last.dim(0)?;
        let mut g = w_last.t()?.broadcast_as((batch, width))?;
        for i in (0..n - 1).rev() {
            let gz = (g * self.act_derivative(&zs[i])?)?;
            g = gz.matmul(&self.mlp.layers()[i].0.as_tensor().t()?)?;
        }
        Ok(g)
    }

    /// `E[(|grad_x D(x)| - 1)^2]` over the rows of `x`, a scalar.
    pub fn gradient_penalty(&self, x: &Tensor) -> Result<Tensor> {
        let g = self.input_grad(x)?;
        let norm = g.sqr()?.sum(1)?.affine(1.0, 1e-12)?.sqrt()?;
        Ok(norm.affine(1.0, -1.0)?.sqr()?.mean_all()?)
    }

    /// `D` of row-major pairs, outside any graph.
    pub fn values(&self, rows: Vec<f32>) -> Result<Vec<f32>> {
        let dev = self.mlp.layers()[0].0.device().clone();
        let x = nn::matrix(rows, self.in_dim(), &dev)?;
        Ok(self.forward(&x)?.detach().to_vec1()?)
    }
}

/// `log(1 + exp(x))`, elementwise and stable: `relu(x) + log(1 + exp(-|x|))`.
fn softplus(x: &Tensor) -> Result<Tensor> {
    Ok((x.relu()? + x.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?)?)
}

/// What one discriminator step measured.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct DiscStats {
    /// Its loss (the gradient penalty included).
    pub loss: f64,
    /// The gradient penalty (before lambda_GP).
    pub penalty: f64,
    /// `E_E[D] - E_pi[D]`: the Wasserstein estimate of the critic.
    pub wasserstein: f64,
    /// Fraction of pairs on the right side: `D > 0` for expert pairs and
    /// `D < 0` for the policy's (JS), or of the midpoint of the two means
    /// (Wasserstein).
    pub accuracy: f64,
}

/// One discriminator step on `expert` and `policy` pairs (`(batch, in)`
/// each, the same batch): the variant's loss plus `lambda_gp` x the
/// gradient penalty on interpolates drawn from `rng`, then `opt`'s step.
pub fn disc_step(
    disc: &Discriminator,
    opt: &mut AdamW,
    variant: GailVariant,
    lambda_gp: f64,
    expert: &Tensor,
    policy: &Tensor,
    rng: &mut ChaCha8Rng,
) -> Result<DiscStats> {
    let de = disc.forward(expert)?;
    let dp = disc.forward(policy)?;
    let mut loss = match variant {
        GailVariant::Wasserstein => (dp.mean_all()? - de.mean_all()?)?,
        GailVariant::Js => (softplus(&de.neg()?)?.mean_all()? + softplus(&dp)?.mean_all()?)?,
    };
    let mut penalty = 0.0;
    if lambda_gp > 0.0 {
        let n = expert.dim(0)?;
        let eps: Vec<f32> = (0..n).map(|_| rng.random::<f32>()).collect();
        let eps = Tensor::from_vec(eps, (n, 1), expert.device())?;
        let mix = (expert.broadcast_mul(&eps)? + policy.broadcast_mul(&eps.affine(-1.0, 1.0)?)?)?;
        let gp = disc.gradient_penalty(&mix.detach())?;
        penalty = f64::from(gp.to_scalar::<f32>()?);
        loss = (loss + gp.affine(lambda_gp, 0.0)?)?;
    }
    let total = f64::from(loss.to_scalar::<f32>()?);
    if !total.is_finite() {
        return Err(TrainError::Diverged(format!(
            "discriminator loss is {total}"
        )));
    }
    let grads = loss.backward()?;
    opt.step(&grads, 0.0)?;
    let e: Vec<f32> = de.detach().to_vec1()?;
    let p: Vec<f32> = dp.detach().to_vec1()?;
    let mean = |v: &[f32]| v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len().max(1) as f64;
    let (me, mp) = (mean(&e), mean(&p));
    let threshold = match variant {
        GailVariant::Js => 0.0,
        GailVariant::Wasserstein => 0.5 * (me + mp),
    };
    let right = e.iter().filter(|&&x| f64::from(x) > threshold).count()
        + p.iter().filter(|&&x| f64::from(x) < threshold).count();
    Ok(DiscStats {
        loss: total,
        penalty,
        wasserstein: me - mp,
        accuracy: right as f64 / (e.len() + p.len()).max(1) as f64,
    })
}

/// The policy's action entries among the environment's: a task that
/// commands `cols` of `total` joints gets a policy over those alone, and
/// its checkpoints the full actor with `fill` (normalised actions: the home
/// pose) as the other outputs.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionColumns {
    /// The commanded entries.
    pub cols: Range<usize>,
    /// Normalised actions of every entry (the others' outputs).
    pub fill: Vec<f32>,
}

impl ActionColumns {
    /// The entries `spec`'s task commands, the others at its home pose
    /// (normalised by the joint limits `limits`).
    pub fn for_task(spec: &TaskSpec, limits: &[[f32; 2]]) -> Self {
        ActionColumns {
            cols: spec.kind.commanded(),
            fill: super::demos::normalise_action(&spec.home, limits),
        }
    }

    /// Whether the policy acts on every entry.
    pub fn is_all(&self) -> bool {
        self.cols.len() == self.fill.len()
    }

    /// Environment action rows from policy action rows.
    pub fn widen(&self, rows: &[f32]) -> Vec<f32> {
        let (k, n) = (self.cols.len(), self.fill.len());
        let mut out = Vec::with_capacity(rows.len() / k.max(1) * n);
        for r in rows.chunks(k.max(1)) {
            let start = out.len();
            out.extend_from_slice(&self.fill);
            out[start + self.cols.start..start + self.cols.end].copy_from_slice(r);
        }
        out
    }

    /// Policy action rows (the commanded entries) from environment rows.
    pub fn narrow(&self, rows: &[f32]) -> Vec<f32> {
        rows.chunks(self.fill.len().max(1))
            .flat_map(|r| r[self.cols.clone()].iter().copied())
            .collect()
    }

    /// The checkpoint form of a policy over the commanded entries: the
    /// actor's last layer and log std widened to every entry (the others'
    /// weights 0, their bias the fill, their log std 0).
    pub fn widen_model(&self, model: &ActorCritic) -> Result<ActorCritic> {
        self.convert(model, true)
    }

    /// The inverse of [`ActionColumns::widen_model`].
    pub fn narrow_model(&self, model: &ActorCritic) -> Result<ActorCritic> {
        self.convert(model, false)
    }

    fn convert(&self, model: &ActorCritic, widen: bool) -> Result<ActorCritic> {
        if self.is_all() {
            return Ok(model.clone());
        }
        let (k, n) = (self.cols.len(), self.fill.len());
        let (from, to) = if widen { (k, n) } else { (n, k) };
        if model.arch.act_dim != from {
            return Err(TrainError::Dimension(format!(
                "a policy of {} actions where {from} were expected",
                model.arch.act_dim
            )));
        }
        let arch = Arch {
            act_dim: to,
            ..model.arch.clone()
        };
        let out = ActorCritic::new(&arch, 0, &model.device)?;
        let last = format!("actor.{}.", model.arch.actor_hidden.len());
        let mut map = model.store.to_map();
        let cols = self.cols.clone();
        // Column j of a wide row is the policy's j - cols.start when commanded.
        let remap = |v: Vec<f32>, rows: usize, fill: &dyn Fn(usize) -> f32| -> Vec<f32> {
            let mut o = Vec::with_capacity(rows * to);
            for r in 0..rows {
                let row = &v[r * from..(r + 1) * from];
                if widen {
                    for j in 0..n {
                        o.push(if cols.contains(&j) {
                            row[j - cols.start]
                        } else {
                            fill(j)
                        });
                    }
                } else {
                    o.extend_from_slice(&row[cols.clone()]);
                }
            }
            o
        };
        for (name, fill) in [
            (format!("{last}weight"), 0),
            (format!("{last}bias"), 1),
            ("actor.log_std".to_string(), 2),
        ] {
            let t = map.get(&name).ok_or_else(|| TrainError::Checkpoint {
                path: PathBuf::from("<policy>"),
                detail: format!("missing tensor {name}"),
            })?;
            let dims = t.dims().to_vec();
            let v: Vec<f32> = t.flatten_all()?.to_vec1()?;
            let rows = v.len() / from;
            let f = |j: usize| match fill {
                1 => self.fill[j],
                _ => 0.0,
            };
            let data = remap(v, rows, &f);
            let shape: Vec<usize> = if dims.len() == 2 {
                vec![dims[0], to]
            } else {
                vec![to]
            };
            map.insert(name, Tensor::from_vec(data, shape, &model.device)?);
        }
        out.store.load_from(&map, "", Path::new("<policy>"))?;
        Ok(out)
    }
}

/// Everything a GAIL run needs.
pub struct GailRun<E: RlEnv> {
    /// Settings.
    pub cfg: GailConfig,
    /// The environments (full action width).
    pub env: E,
    /// The simulator task (evaluation, metadata); `None` for a toy environment.
    pub spec: Option<TaskSpec>,
    /// Action layout written into checkpoints.
    pub action: ActionSpec,
    /// The policy's entries of the environment's actions.
    pub columns: ActionColumns,
    /// Expert pairs (environment-wide normalised actions) and their provenance.
    pub demos: (DemoSet, DemoSource),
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

/// What a GAIL run achieved.
#[derive(Debug, Clone, Serialize)]
pub struct GailSummary {
    /// Objective.
    pub variant: GailVariant,
    /// Iterations completed (including resumed ones).
    pub iterations: usize,
    /// Best evaluated success (rate, iteration).
    pub best_success: Option<(f64, usize)>,
    /// The last iteration's discriminator statistics (means over its steps).
    pub last_disc: Option<DiscStats>,
    /// The last checkpoint.
    pub last_checkpoint: PathBuf,
    /// Stopped by the stop flag.
    pub interrupted: bool,
    /// Environment steps per second (collection and both updates).
    pub steps_per_s: f64,
}

/// What a checkpoint keeps of the discriminator beside the policy, in
/// `NAME.disc.json` (its weights and Adam moments in `NAME.disc.safetensors`).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct DiscState {
    optimizer_steps: u64,
    reward_norm: ObsNorm,
}

fn disc_paths(dir: &Path, name: &str) -> (PathBuf, PathBuf) {
    (
        dir.join(format!("{name}.disc.safetensors")),
        dir.join(format!("{name}.disc.json")),
    )
}

/// GAIL as a [`Trainer`].
pub struct GailTrainer<E: RlEnv> {
    learner: PpoLearner,
    cfg: GailConfig,
    env: E,
    columns: ActionColumns,
    disc: Discriminator,
    disc_opt: AdamW,
    /// Running statistics of the discounted imitation returns (the scale
    /// of the rewards).
    reward_norm: ObsNorm,
    expert_obs: Vec<f32>,
    expert_act: Vec<f32>,
    rng: ChaCha8Rng,
    seed: u64,
    obs: Option<Vec<f32>>,
    ep_ret: Vec<f64>,
    /// Each environment's running discounted imitation return (reward
    /// normalisation; restarts on resume).
    disc_return: Vec<f64>,
    env_steps: u64,
    last_disc: Option<DiscStats>,
    steps_this_run: u64,
}

impl<E: RlEnv> GailTrainer<E> {
    /// Rows of `(normalised observation, action)` pairs.
    fn pairs(&self, obs: &[f32], act: &[f32], idx: &[usize]) -> Vec<f32> {
        let (od, ad) = (self.learner.model.arch.obs_dim, self.columns.cols.len());
        let mut out = Vec::with_capacity(idx.len() * (od + ad));
        for &i in idx {
            let mut o = obs[i * od..(i + 1) * od].to_vec();
            self.learner.norm.apply(&mut o);
            out.extend(o);
            out.extend_from_slice(&act[i * ad..(i + 1) * ad]);
        }
        out
    }

    /// The expert's observation rows `idx`.
    fn expert_rows(&self, idx: &[usize]) -> Vec<f32> {
        let od = self.learner.model.arch.obs_dim;
        idx.iter()
            .flat_map(|&i| self.expert_obs[i * od..(i + 1) * od].iter().copied())
            .collect()
    }

    fn disc_update(&mut self, obs: &[f32], act: &[f32]) -> Result<DiscStats> {
        let ad = self.columns.cols.len();
        let n_pol = act.len() / ad;
        let n_exp = self.expert_act.len() / ad;
        let b = self.cfg.disc_batch_size;
        let dev = self.learner.model.device.clone();
        let width = self.disc.in_dim();
        let mut sum = DiscStats::default();
        let steps = self.cfg.disc_steps();
        let sigma = self.learner.model.policy.std()?;
        for _ in 0..steps {
            let pi: Vec<usize> = (0..b).map(|_| self.rng.random_range(0..n_pol)).collect();
            let ei: Vec<usize> = (0..b).map(|_| self.rng.random_range(0..n_exp)).collect();
            let policy = nn::matrix(self.pairs(obs, act, &pi), width, &dev)?;
            // The expert's actions with the policy's exploration noise
            // (instance noise), clamped as the policy's are.
            let mut noisy = Vec::with_capacity(ei.len() * ad);
            for &i in &ei {
                let eps = nn::randn(&mut self.rng, ad);
                let row = &self.expert_act[i * ad..(i + 1) * ad];
                noisy.extend(
                    row.iter()
                        .zip(&eps)
                        .zip(&sigma)
                        .map(|((a, e), s)| (a + s * e).clamp(-1.0, 1.0)),
                );
            }
            let expert_obs = self.expert_rows(&ei);
            let all: Vec<usize> = (0..ei.len()).collect();
            let expert = nn::matrix(self.pairs(&expert_obs, &noisy, &all), width, &dev)?;
            let s = disc_step(
                &self.disc,
                &mut self.disc_opt,
                self.cfg.variant,
                self.cfg.grad_penalty,
                &expert,
                &policy,
                &mut self.rng,
            )?;
            sum.loss += s.loss;
            sum.penalty += s.penalty;
            sum.wasserstein += s.wasserstein;
            sum.accuracy += s.accuracy;
        }
        let c = steps as f64;
        Ok(DiscStats {
            loss: sum.loss / c,
            penalty: sum.penalty / c,
            wasserstein: sum.wasserstein / c,
            accuracy: sum.accuracy / c,
        })
    }
}

impl<E: RlEnv> Trainer for GailTrainer<E> {
    fn restore(
        &mut self,
        meta: &CheckpointMeta,
        model: &ActorCritic,
        dir: &Path,
        name: &str,
    ) -> Result<()> {
        let narrow = self.columns.narrow_model(model)?;
        let start = meta.progress.completed as u64;
        let cfg = self.learner.cfg.clone();
        let dev = self.learner.model.device.clone();
        let arch = &narrow.arch;
        let mut l = PpoLearner::new(
            &cfg,
            arch.obs_dim,
            arch.act_dim,
            one_group(arch.act_dim),
            self.seed.wrapping_add(start * 7919),
            &dev,
        )?;
        l.model
            .store
            .load_from(&narrow.store.to_map(), "", &dir.join(name))?;
        l.opt = AdamW::new(l.model.store.vars(), meta.progress.lr, cfg.weight_decay)?;
        checkpoint::load_optimizer(dir, name, &mut l.opt, meta.progress.optimizer_steps, &dev)?;
        l.norm = meta.obs_norm.clone();
        self.learner = l;
        self.env_steps = meta.progress.env_steps;
        self.rng = nn::rng(self.seed.wrapping_add(3).wrapping_add(start * 7919));
        let (weights, state) = disc_paths(dir, name);
        let text = std::fs::read_to_string(&state).map_err(io_err(&state))?;
        let st: DiscState = serde_json::from_str(&text).map_err(|e| TrainError::Parse {
            path: state.clone(),
            detail: e.to_string(),
        })?;
        let map =
            candle_core::safetensors::load(&weights, &dev).map_err(|e| TrainError::Checkpoint {
                path: weights.clone(),
                detail: e.to_string(),
            })?;
        self.disc.store.load_from(&map, "disc.", &weights)?;
        let moments: HashMap<String, Tensor> = map
            .iter()
            .filter_map(|(k, v)| k.strip_prefix("opt.").map(|k| (k.to_string(), v.clone())))
            .collect();
        self.disc_opt = AdamW::new(self.disc.store.vars(), self.cfg.disc_lr, 0.0)?;
        self.disc_opt
            .load_state(&moments, st.optimizer_steps, &weights)?;
        st.reward_norm
            .check(1)
            .map_err(|detail| TrainError::Checkpoint {
                path: state.clone(),
                detail,
            })?;
        self.reward_norm = st.reward_norm;
        Ok(())
    }

    /// The untrained policy's success is logged as step 0: the baseline
    /// the imitation raises.
    fn evaluate_at_start(&self) -> bool {
        true
    }

    fn step(&mut self, _it: usize) -> Result<Option<run::Step>> {
        let cfg = self.learner.cfg.clone();
        let nenv = self.env.num_envs();
        let gamma = cfg.gamma as f32;
        let mut obs = match self.obs.take() {
            Some(o) => o,
            None => self.env.reset()?,
        };
        let t0 = std::time::Instant::now();
        let mut r = Rollout::default();
        let mut raw_obs = Vec::new();
        let mut executed = Vec::new();
        let mut bootstrap = Vec::new();
        let mut finished = Vec::new();
        let mut succ = 0usize;
        let sigma = self.learner.model.policy.std()?;
        for _ in 0..cfg.steps_per_env {
            let (o, a, lp, mu, v) = self.learner.act(&obs)?;
            let clamped: Vec<f32> = a.iter().map(|x| x.clamp(-1.0, 1.0)).collect();
            let b: StepBatch = self.env.step(&self.columns.widen(&clamped))?;
            for e in 0..nenv {
                self.ep_ret[e] += f64::from(b.rewards[e]);
                r.dones.push(b.dones[e]);
                bootstrap.push(b.timeouts[e] || b.successes[e]);
                if b.dones[e] {
                    finished.push(self.ep_ret[e]);
                    succ += usize::from(b.successes[e]);
                    self.ep_ret[e] = 0.0;
                }
                r.sigma.extend_from_slice(&sigma);
            }
            raw_obs.extend_from_slice(&obs);
            executed.extend(clamped);
            r.obs.extend(o);
            r.actions.extend(a);
            r.logp.extend(lp);
            r.mu.extend(mu);
            r.values.extend(v);
            obs = b.obs;
        }
        let last_v = self.learner.values(&obs)?;
        self.obs = Some(obs);
        let stats = self.disc_update(&raw_obs, &executed)?;
        let all: Vec<usize> = (0..r.values.len()).collect();
        let imitation = self.disc.values(self.pairs(&raw_obs, &executed, &all))?;
        let mut rewards = imitation.clone();
        if self.cfg.normalize_reward {
            // Each environment's discounted return of the imitation reward,
            // as it accumulates step by step.
            let mut returns = Vec::with_capacity(rewards.len());
            for (k, &rew) in imitation.iter().enumerate() {
                let e = k % nenv;
                self.disc_return[e] = self.disc_return[e] * f64::from(gamma) + f64::from(rew);
                returns.push(self.disc_return[e] as f32);
                if r.dones[k] {
                    self.disc_return[e] = 0.0;
                }
            }
            self.reward_norm.update(&returns);
            let scale = self.reward_norm.var[0].sqrt() + self.reward_norm.std_eps;
            for rew in &mut rewards {
                *rew = (f64::from(*rew) / scale).clamp(-10.0, 10.0) as f32;
            }
        }
        for (k, rew) in rewards.iter_mut().enumerate() {
            if bootstrap[k] {
                *rew += gamma * r.values[k];
            }
        }
        r.rewards = rewards;
        let (ret, adv) = gae(&r.rewards, &r.values, &r.dones, &last_v, cfg.gamma, cfg.lam);
        r.advantages = normalise_advantages(&adv, 1);
        r.returns = ret;
        let st = self.learner.update(&r, 0.0)?;
        let n_steps = (nenv * cfg.steps_per_env) as u64;
        self.env_steps += n_steps;
        self.steps_this_run += n_steps;
        self.last_disc = Some(stats);
        let mean_imitation =
            imitation.iter().map(|&x| f64::from(x)).sum::<f64>() / imitation.len().max(1) as f64;
        let row = LogRow {
            env_steps: Some(self.env_steps),
            train_loss: Some(st.total),
            surrogate_loss: Some(st.surrogate),
            value_loss: Some(st.value),
            entropy: Some(st.entropy),
            kl: Some(st.kl),
            lr: Some(st.lr),
            mean_reward: Some(mean_imitation),
            mean_return: (!finished.is_empty())
                .then(|| finished.iter().sum::<f64>() / finished.len() as f64),
            success: (!finished.is_empty()).then(|| succ as f64 / finished.len() as f64),
            grad_norm: Some(st.grad_norm),
            steps_per_s: Some(n_steps as f64 / t0.elapsed().as_secs_f64().max(1e-9)),
            disc_loss: Some(stats.loss),
            disc_accuracy: Some(stats.accuracy),
            wasserstein: Some(stats.wasserstein),
            grad_penalty: Some(stats.penalty),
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
    }

    fn saved_model(&self) -> Result<ActorCritic> {
        self.columns.widen_model(&self.learner.saved_model()?)
    }

    fn eval_actions(&self, rows: Vec<f32>) -> Result<Vec<f32>> {
        Ok(self.columns.widen(&self.learner.mean_env_actions(rows)?))
    }

    fn optimizer(&self) -> &AdamW {
        &self.learner.opt
    }

    fn save_last(&self, dir: &Path, model: &ActorCritic, meta: &CheckpointMeta) -> Result<PathBuf> {
        let path = checkpoint::save(dir, "last", model, meta, Some(self.optimizer()))?;
        let (weights, state) = disc_paths(dir, "last");
        let mut map = self.disc.store.to_map();
        for (k, v) in self.disc_opt.state_map() {
            map.insert(format!("opt.{k}"), v);
        }
        let tmp = weights.with_extension("safetensors.tmp");
        candle_core::safetensors::save(&map, &tmp)?;
        std::fs::rename(&tmp, &weights).map_err(io_err(&weights))?;
        let st = DiscState {
            optimizer_steps: self.disc_opt.t,
            reward_norm: self.reward_norm.clone(),
        };
        let text = serde_json::to_string_pretty(&st).map_err(|e| TrainError::Parse {
            path: state.clone(),
            detail: e.to_string(),
        })?;
        let tmp = state.with_extension("json.tmp");
        std::fs::write(&tmp, text).map_err(io_err(&tmp))?;
        std::fs::rename(&tmp, &state).map_err(io_err(&state))?;
        Ok(path)
    }
}

/// Runs GAIL (see the module docs).
pub fn train_gail<E: RlEnv>(run: GailRun<E>, progress: Progress<'_>) -> Result<GailSummary> {
    let GailRun {
        cfg,
        env,
        spec,
        action,
        columns,
        demos: (demos, source),
        out,
        seed,
        resume,
        device,
        stop,
    } = run;
    cfg.validate()?;
    let (od, env_ad) = (env.obs_dim(), env.act_dim());
    if columns.fill.len() != env_ad || columns.cols.end > env_ad || columns.cols.is_empty() {
        return Err(TrainError::Dimension(format!(
            "the policy's action entries {:?} of {} do not fit the environment's {env_ad}",
            columns.cols,
            columns.fill.len()
        )));
    }
    if demos.is_empty() {
        return Err(TrainError::Empty(
            "the expert demos have no state-action pairs".into(),
        ));
    }
    if demos.obs_dim != od || demos.act_dim != env_ad {
        return Err(TrainError::Dimension(format!(
            "the demos have {} observation and {} action values per step, the task {od} and {env_ad}",
            demos.obs_dim, demos.act_dim
        )));
    }
    let ad = columns.cols.len();
    let g = &cfg.generator;
    let mut learner = PpoLearner::new(g, od, ad, one_group(ad), seed, &device)?;
    // The running statistics start from the demos', so the expert's states
    // lie inside the range both networks see (fitted to the first rollouts
    // alone, they would clip the expert's far-off states together).
    learner.norm.update(&demos.obs);
    let disc = Discriminator::new(
        od + ad,
        &cfg.disc_hidden,
        cfg.disc_activation,
        seed.wrapping_add(17),
        &device,
    )?;
    let disc_opt = AdamW::new(disc.store.vars(), cfg.disc_lr, 0.0)?;
    let nenv = env.num_envs();
    let mut reward_norm = ObsNorm::new(1, true);
    reward_norm.std_eps = 1e-4;
    let mut trainer = GailTrainer {
        expert_act: columns.narrow(&demos.actions),
        expert_obs: demos.obs,
        learner,
        cfg: cfg.clone(),
        env,
        columns,
        disc,
        disc_opt,
        reward_norm,
        rng: nn::rng(seed.wrapping_add(3)),
        seed,
        obs: None,
        ep_ret: vec![0.0; nenv],
        disc_return: vec![0.0; nenv],
        env_steps: 0,
        last_disc: None,
        steps_this_run: 0,
    };
    let algorithm = match cfg.variant {
        GailVariant::Wasserstein => "wd-gail",
        GailVariant::Js => "gail",
    };
    let mut meta = CheckpointMeta {
        algorithm: algorithm.into(),
        code_version: CODE_VERSION.into(),
        created_unix: 0,
        task: spec
            .as_ref()
            .map(|s| s.kind.name().to_string())
            .unwrap_or_else(|| "toy".into()),
        obs_keys: g.obs_keys.clone(),
        arch: trainer.saved_model()?.arch.clone(),
        obs_norm: trainer.learner.norm.clone(),
        action,
        dataset: Some(source),
        hyper_parameters: serde_json::to_value(&cfg).unwrap_or_default(),
        seed,
        progress: TrainProgress {
            lr: g.lr,
            ..Default::default()
        },
        action_norm: None,
        chunk: 1,
        sim_revision: spec.as_ref().map(|_| crate::sim::SIM_REVISION),
    };
    let settings = RunSettings {
        out,
        steps: g.iterations,
        eval_every: g.eval_every,
        save_every: g.save_every,
        numbered: "iter",
        resume,
        device,
        stop,
        evaluation: spec.map(|spec| Evaluation {
            spec,
            obs_keys: g.obs_keys.clone(),
            episodes: g.eval_episodes,
            seed,
            threads: g.threads,
            chunk: 1,
            act_dim: env_ad,
        }),
    };
    let outcome = run::run(&mut trainer, &mut meta, settings, progress)?;
    Ok(GailSummary {
        variant: cfg.variant,
        iterations: outcome.completed,
        best_success: outcome.best,
        last_disc: trainer.last_disc,
        last_checkpoint: outcome.last_checkpoint,
        interrupted: outcome.interrupted,
        steps_per_s: trainer.steps_this_run as f64 / outcome.seconds.max(1e-9),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn disc(act: Activation, seed: u64) -> Discriminator {
        Discriminator::new(5, &[16, 8], act, seed, &Device::Cpu).unwrap()
    }

    fn d_of(d: &Discriminator, x: &[f32]) -> f64 {
        f64::from(d.values(x.to_vec()).unwrap()[0])
    }

    #[test]
    fn the_input_gradient_equals_central_differences_of_d() {
        for act in [Activation::Tanh, Activation::Elu, Activation::Relu] {
            let d = disc(act, 3);
            let mut r = nn::rng(5);
            let x = nn::randn(&mut r, 5);
            let g: Vec<f32> = d
                .input_grad(&nn::matrix(x.clone(), 5, &Device::Cpu).unwrap())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let h = 1e-3f32;
            for i in 0..5 {
                let (mut up, mut down) = (x.clone(), x.clone());
                up[i] += h;
                down[i] -= h;
                let fd = (d_of(&d, &up) - d_of(&d, &down)) / (2.0 * f64::from(h));
                assert!(
                    (f64::from(g[i]) - fd).abs() < 2e-3 * fd.abs().max(1.0),
                    "{act:?} x{i}: {} vs {fd}",
                    g[i]
                );
            }
        }
    }

    #[test]
    fn the_penalty_gradient_equals_finite_differences_of_the_penalty() {
        // Smooth activations: the penalty's derivative in every weight.
        for act in [Activation::Tanh, Activation::Elu] {
            let d = disc(act, 4);
            let mut r = nn::rng(6);
            let x = nn::matrix(nn::randn(&mut r, 3 * 5), 5, &Device::Cpu).unwrap();
            let penalty = |d: &Discriminator| -> f64 {
                f64::from(d.gradient_penalty(&x).unwrap().to_scalar::<f32>().unwrap())
            };
            let grads = d.gradient_penalty(&x).unwrap().backward().unwrap();
            for (name, var) in d.store.entries() {
                let base: Vec<f32> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
                // The output bias does not enter grad_x D: no gradient.
                let g: Vec<f32> = match grads.get(var.as_tensor()) {
                    Some(g) => g.flatten_all().unwrap().to_vec1().unwrap(),
                    None => vec![0.0; base.len()],
                };
                // A few entries of every tensor, in double-sided differences.
                for j in (0..base.len()).step_by((base.len() / 4).max(1)) {
                    let h = 1e-2f32;
                    let set = |v: f32| {
                        let mut w = base.clone();
                        w[j] = v;
                        var.set(&Tensor::from_vec(w, var.dims(), &Device::Cpu).unwrap())
                            .unwrap();
                    };
                    set(base[j] + h);
                    let up = penalty(&d);
                    set(base[j] - h);
                    let down = penalty(&d);
                    set(base[j]);
                    let fd = (up - down) / (2.0 * f64::from(h));
                    assert!(
                        (f64::from(g[j]) - fd).abs() < 5e-3 + 2e-2 * fd.abs(),
                        "{act:?} {name}[{j}]: {} vs {fd}",
                        g[j]
                    );
                }
            }
        }
    }

    /// Expert pairs on a plane, random pairs (twice its spread) around it: each variant's
    /// discriminator learns to tell them apart.
    #[test]
    fn the_discriminator_separates_expert_from_random_pairs() {
        for variant in [GailVariant::Wasserstein, GailVariant::Js] {
            let dev = Device::Cpu;
            let d = Discriminator::new(4, &[64, 32], Activation::Tanh, 1, &dev).unwrap();
            let mut opt = AdamW::new(d.store.vars(), 2e-3, 0.0).unwrap();
            let mut r = nn::rng(2);
            let batch = |r: &mut ChaCha8Rng, expert: bool| -> Tensor {
                let mut v = Vec::new();
                for _ in 0..128 {
                    let s: Vec<f32> = nn::randn(r, 2);
                    v.extend_from_slice(&s);
                    if expert {
                        // The expert's action is minus its state.
                        v.extend([-s[0], -s[1]]);
                    } else {
                        v.extend(nn::randn(r, 2).iter().map(|x| 2.0 * x));
                    }
                }
                nn::matrix(v, 4, &dev).unwrap()
            };
            let mut last = DiscStats::default();
            for _ in 0..600 {
                let (e, p) = (batch(&mut r, true), batch(&mut r, false));
                last = disc_step(&d, &mut opt, variant, 10.0, &e, &p, &mut r).unwrap();
            }
            assert!(last.accuracy > 0.75, "{variant:?}: {last:?}");
            assert!(last.wasserstein > 0.5, "{variant:?}: {last:?}");
            // Fresh pairs: the expert's score above the random ones'.
            let (e, p) = (batch(&mut r, true), batch(&mut r, false));
            let mean = |t: &Tensor| {
                f64::from(
                    d.forward(t)
                        .unwrap()
                        .mean_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap(),
                )
            };
            assert!(mean(&e) > mean(&p) + 0.5, "{variant:?}");
        }
    }

    #[test]
    fn a_policy_over_some_entries_widens_into_a_full_actor_and_back() {
        let dev = Device::Cpu;
        let arch = Arch {
            obs_dim: 3,
            act_dim: 2,
            actor_hidden: vec![4],
            critic_hidden: vec![4],
            activation: Activation::Elu,
            init_std: 0.5,
            value_heads: 1,
        };
        let model = ActorCritic::new(&arch, 1, &dev).unwrap();
        let cols = ActionColumns {
            cols: 1..3,
            fill: vec![0.25, 0.0, 0.0, -0.5],
        };
        let wide = cols.widen_model(&model).unwrap();
        assert_eq!(wide.arch.act_dim, 4);
        let x = nn::matrix(vec![0.1, -0.2, 0.3], 3, &dev).unwrap();
        let narrow: Vec<f32> = model
            .policy
            .forward_mean(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let full: Vec<f32> = wide
            .policy
            .forward_mean(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let want = cols.widen(&narrow);
        for (a, b) in full.iter().zip(&want) {
            assert!((a - b).abs() < 1e-6, "{full:?} vs {want:?}");
        }
        assert_eq!((want[0], want[3]), (0.25, -0.5));
        assert_eq!(cols.narrow(&want), narrow);
        let back = cols.narrow_model(&wide).unwrap();
        assert_eq!(back.store.to_map().len(), model.store.to_map().len());
        for (name, t) in model.store.to_map() {
            let a: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            let b: Vec<f32> = back.store.to_map()[&name]
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            assert_eq!(a, b, "{name}");
        }
    }
}
