//! Behavioural cloning (section 3.3.5): a Gaussian MLP policy fitted to
//! expert pairs with the MSE or MLE loss and AdamW; one epoch is a full
//! shuffled pass over the training demos; the validation loss is measured
//! on the trajectory-wise validation split. [`BcTrainer`] is one epoch at a
//! time; [`super::run`] evaluates it every `eval_every` epochs in the
//! simulator and keeps the checkpoint with the best success rate as `best`.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor};
use rand::seq::SliceRandom;
use rayon::prelude::*;
use serde::Serialize;

use super::action::{residual_hidden, ActionNorm, ActionSpec, ActionTransform, ResidualBase};
use super::checkpoint::{self, CheckpointMeta, TrainProgress, CODE_VERSION};
use super::config::{BcConfig, BcLoss};
use super::demos::{DemoSet, Demos};
use super::error::{Result, TrainError};
use super::log::{LogRow, Progress};
use super::model::{ActorCritic, Arch};
use super::nn::{self, GaussianPolicy, ObsNorm};
use super::optim::AdamW;
use super::run::{self, Evaluation, RunSettings, StopFlag, Trainer};
use crate::sim::{Env, TaskSpec};

/// Everything a BC run needs.
pub struct BcRun {
    /// Hyper-parameters.
    pub cfg: BcConfig,
    /// Task (evaluation and action limits).
    pub spec: TaskSpec,
    /// Training and validation demos.
    pub demos: Demos,
    /// Run folder (`log.csv`, `curves.png`, `checkpoints/`).
    pub out: PathBuf,
    /// Seed of initialisation, shuffling and evaluation.
    pub seed: u64,
    /// Continue from `out/checkpoints/last`.
    pub resume: bool,
    /// Compute device.
    pub device: Device,
    /// Set to stop early (the last checkpoint is saved).
    pub stop: Option<StopFlag>,
}

/// What a BC run achieved.
#[derive(Debug, Clone, Serialize)]
pub struct BcSummary {
    /// Epochs completed (including resumed ones).
    pub epochs: usize,
    /// Training loss of the model before this invocation's first step.
    pub initial_train_loss: f64,
    /// Training loss of the first epoch of this invocation.
    pub first_train_loss: f64,
    /// Training loss of the last epoch.
    pub final_train_loss: f64,
    /// Validation loss of the last epoch (if there is a validation split).
    pub final_valid_loss: Option<f64>,
    /// Best evaluated success rate and its epoch.
    pub best_success: Option<(f64, usize)>,
    /// The checkpoint chosen as best.
    pub best_checkpoint: PathBuf,
    /// The last checkpoint.
    pub last_checkpoint: PathBuf,
    /// Stopped early by the stop flag.
    pub interrupted: bool,
    /// Training samples per second (this invocation).
    pub samples_per_s: f64,
}

/// The mean `loss` of the policy's means `mu` against the demo `actions`.
pub fn bc_loss(
    policy: &GaussianPolicy,
    loss: BcLoss,
    mu: &Tensor,
    actions: &Tensor,
) -> Result<Tensor> {
    Ok(match loss {
        BcLoss::Mse => (mu - actions)?.sqr()?.mean_all()?,
        BcLoss::Mle => policy.log_prob(mu, actions)?.mean_all()?.neg()?,
    })
}

/// The mean `loss` of a batch and its gradients, computed in `shards`
/// blocks of rows side by side on the thread pool: each block's loss is
/// weighted by its share of the rows, so the summed gradients are the
/// batch's (up to the order of the float sums, which depends on `shards`
/// alone, not on the machine's threads). Within a block, autograd
/// differentiates the loss with respect to the network's output and
/// [`nn::Mlp::backward`] takes it through the layers.
pub fn loss_and_grads(
    model: &ActorCritic,
    loss: BcLoss,
    obs: &Tensor,
    actions: &Tensor,
    shards: usize,
) -> Result<(f64, GradStore)> {
    let n = obs.dim(0)?;
    let rows = n.div_ceil(shards.clamp(1, n.max(1)));
    let blocks: Vec<(usize, usize)> = (0..n)
        .step_by(rows.max(1))
        .map(|lo| (lo, rows.min(n - lo)))
        .collect();
    let policy = &model.policy;
    let parts = blocks
        .par_iter()
        .map(|&(lo, len)| -> Result<(f64, GradStore)> {
            let tape = policy.mean.forward_tape(&obs.narrow(0, lo, len)?)?;
            let a = actions.narrow(0, lo, len)?;
            let l = bc_loss(policy, loss, tape.output(), &a)?.affine(len as f64 / n as f64, 0.0)?;
            let mut grads = l.backward()?;
            if !policy.mean.backward(&tape, &mut grads)? {
                return Err(TrainError::Config(
                    "the BC loss does not depend on the policy".into(),
                ));
            }
            Ok((f64::from(l.to_scalar::<f32>()?), grads))
        })
        .collect::<Vec<_>>();
    let mut total = 0.0;
    let mut sum: Option<GradStore> = None;
    for part in parts {
        let (l, mut g) = part?;
        total += l;
        match sum.as_mut() {
            None => sum = Some(g),
            Some(acc) => {
                for var in model.store.vars() {
                    if let Some(b) = g.remove(var.as_tensor()) {
                        nn::accumulate(acc, &var, b)?;
                    }
                }
            }
        }
    }
    let grads = sum.ok_or_else(|| TrainError::Empty("an empty batch has no gradient".into()))?;
    Ok((total, grads))
}

/// A batch of demo rows as tensors, observations normalised.
pub fn batch(
    set: &DemoSet,
    idx: &[usize],
    norm: &ObsNorm,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let (mut o, a) = set.gather(idx);
    norm.apply(&mut o);
    Ok((
        nn::matrix(o, set.obs_dim, device)?,
        nn::matrix(a, set.act_dim, device)?,
    ))
}

/// Normalised mean actions of raw observation rows.
pub fn mean_actions(model: &ActorCritic, norm: &ObsNorm, mut rows: Vec<f32>) -> Result<Vec<f32>> {
    norm.apply(&mut rows);
    let x = nn::matrix(rows, model.arch.obs_dim, &model.device)?;
    Ok(model.policy.forward_mean(&x)?.flatten_all()?.to_vec1()?)
}

/// Mean environment actions of raw observation rows for a `model` that
/// acts in the space of `transform` (BC's standardised residuals).
pub fn env_actions(
    model: &ActorCritic,
    norm: &ObsNorm,
    transform: &ActionTransform,
    rows: Vec<f32>,
) -> Result<Vec<f32>> {
    let mut a = mean_actions(model, norm, rows.clone())?;
    transform.to_env(norm, &rows, &mut a);
    Ok(a)
}

/// The observation width a task gives for `keys` and its action width.
pub fn task_dims(spec: &TaskSpec, keys: &[String]) -> Result<(usize, Vec<[f32; 2]>)> {
    let mut env = Env::new(spec.clone())?;
    let o = env.reset(0)?;
    Ok((o.flat(keys)?.len(), env.action_limits().to_vec()))
}

fn valid_loss(
    model: &ActorCritic,
    cfg: &BcConfig,
    set: &DemoSet,
    norm: &ObsNorm,
) -> Result<Option<f64>> {
    if set.is_empty() {
        return Ok(None);
    }
    let idx: Vec<usize> = (0..set.len()).collect();
    let mut total = 0.0;
    for chunk in idx.chunks(cfg.valid_batch_size) {
        let (o, a) = batch(set, chunk, norm, &model.device)?;
        let mu = model.policy.forward_mean(&o)?;
        let l = f64::from(bc_loss(&model.policy, cfg.loss, &mu, &a)?.to_scalar::<f32>()?);
        total += l * chunk.len() as f64;
    }
    Ok(Some(total / set.len() as f64))
}

/// BC as a [`Trainer`]: the policy in BC's action space (standardised,
/// relative to the residual base), its optimiser and the demos with their
/// targets transformed the same way.
pub struct BcTrainer {
    cfg: BcConfig,
    demos: Demos,
    model: ActorCritic,
    opt: AdamW,
    /// The weights' moving average (`ema_decay > 0`), evaluated and saved
    /// in place of the weights.
    ema: Option<ActorCritic>,
    norm: ObsNorm,
    transform: ActionTransform,
    /// Observation columns the noise spares (the residual base's).
    clean_columns: Vec<bool>,
    obs_dim: usize,
    seed: u64,
    device: Device,
    stop: Option<StopFlag>,
    initial_train_loss: f64,
    first_loss: Option<f64>,
    last_loss: f64,
    last_valid: Option<f64>,
    samples: usize,
}

impl BcTrainer {
    /// The model the sidecar's evaluations and checkpoints describe.
    fn policy(&self) -> &ActorCritic {
        self.ema.as_ref().unwrap_or(&self.model)
    }
}

impl Trainer for BcTrainer {
    fn restore(
        &mut self,
        meta: &CheckpointMeta,
        model: &ActorCritic,
        dir: &Path,
        name: &str,
    ) -> Result<()> {
        self.model = self.transform.unfold(model, &meta.obs_norm)?;
        self.opt = AdamW::new(self.model.store.vars(), self.cfg.lr, self.cfg.weight_decay)?;
        checkpoint::load_optimizer(
            dir,
            name,
            &mut self.opt,
            meta.progress.optimizer_steps,
            &self.device,
        )?;
        self.norm = meta.obs_norm.clone();
        Ok(())
    }

    fn start(&mut self) -> Result<()> {
        // The average starts from the weights the run starts from.
        if self.cfg.ema_decay > 0.0 {
            self.ema = Some(self.model.duplicate()?);
        }
        self.initial_train_loss =
            valid_loss(&self.model, &self.cfg, &self.demos.train, &self.norm)?.unwrap_or(f64::NAN);
        Ok(())
    }

    fn step(&mut self, epoch: usize) -> Result<Option<run::Step>> {
        let cfg = &self.cfg;
        self.opt.lr = cfg.lr_schedule.at(cfg.lr, cfg.lr_final, epoch, cfg.epochs);
        let te = std::time::Instant::now();
        let mut idx: Vec<usize> = (0..self.demos.train.len()).collect();
        idx.shuffle(&mut nn::rng(
            self.seed.wrapping_mul(1_000_003).wrapping_add(epoch as u64),
        ));
        let mut noise_rng = nn::rng(self.seed.wrapping_mul(7_919).wrapping_add(epoch as u64));
        let obs_dim = self.obs_dim;
        let mut interrupted = false;
        let (mut sum, mut n, mut gsum, mut nb) = (0.0, 0usize, 0.0, 0usize);
        for chunk in idx.chunks(cfg.batch_size) {
            if self
                .stop
                .as_ref()
                .is_some_and(|s| s.load(Ordering::Relaxed))
            {
                interrupted = true;
                break;
            }
            let (mut o, a) = batch(&self.demos.train, chunk, &self.norm, &self.device)?;
            if cfg.obs_noise > 0.0 {
                let noise: Vec<f32> = nn::randn(&mut noise_rng, chunk.len() * obs_dim)
                    .into_iter()
                    .zip(self.clean_columns.iter().cycle())
                    .map(|(e, &clean)| if clean { 0.0 } else { cfg.obs_noise as f32 * e })
                    .collect();
                o = (o + nn::matrix(noise, obs_dim, &self.device)?)?;
            }
            let (l, grads) = loss_and_grads(&self.model, cfg.loss, &o, &a, cfg.grad_shards)?;
            if !l.is_finite() {
                return Err(TrainError::Diverged(format!(
                    "BC loss is {l} at epoch {epoch}"
                )));
            }
            gsum += self.opt.step(&grads, cfg.max_grad_norm)?;
            if let Some(e) = &self.ema {
                e.average_towards(&self.model, cfg.ema_decay)?;
            }
            nb += 1;
            sum += l * chunk.len() as f64;
            n += chunk.len();
        }
        self.samples += n;
        if interrupted && n == 0 {
            return Ok(None);
        }
        let train_loss = sum / n.max(1) as f64;
        self.first_loss.get_or_insert(train_loss);
        self.last_loss = train_loss;
        let policy = self.policy();
        let valid = valid_loss(policy, cfg, &self.demos.valid, &self.norm)?;
        let row = LogRow {
            train_loss: Some(train_loss),
            valid_loss: valid,
            entropy: Some(f64::from(policy.policy.entropy()?.to_scalar::<f32>()?)),
            lr: Some(self.opt.lr),
            grad_norm: Some(gsum / nb.max(1) as f64),
            steps_per_s: Some(n as f64 / te.elapsed().as_secs_f64().max(1e-9)),
            ..Default::default()
        };
        self.last_valid = valid;
        Ok(Some(run::Step {
            row,
            loss: Some(valid.unwrap_or(train_loss)),
            interrupted,
        }))
    }

    fn saved_model(&self) -> Result<ActorCritic> {
        self.transform.fold(self.policy(), &self.norm)
    }

    fn eval_actions(&self, rows: Vec<f32>) -> Result<Vec<f32>> {
        env_actions(self.policy(), &self.norm, &self.transform, rows)
    }

    fn optimizer(&self) -> &AdamW {
        &self.opt
    }

    fn eval_is_success(&self) -> bool {
        true
    }
}

/// Runs behavioural cloning; see the module docs.
pub fn train_bc(run: BcRun, progress: Progress<'_>) -> Result<BcSummary> {
    let BcRun {
        cfg,
        spec,
        mut demos,
        out,
        seed,
        resume,
        device,
        stop,
    } = run;
    cfg.validate()?;
    if demos.train.is_empty() {
        return Err(TrainError::Empty(
            "the training split has no state-action pairs".into(),
        ));
    }
    let (obs_dim, limits) = task_dims(&spec, &cfg.obs_keys)?;
    demos.renormalise(&limits)?;
    if demos.train.obs_dim != obs_dim {
        return Err(TrainError::Dimension(format!(
            "the demos have {} observation values per step, the task's keys {} give {obs_dim}",
            demos.train.obs_dim,
            cfg.obs_keys.join(" + ")
        )));
    }
    if demos.train.act_dim != limits.len() {
        return Err(TrainError::Dimension(format!(
            "the demos have {} action values per step, the task takes {}",
            demos.train.act_dim,
            limits.len()
        )));
    }
    // Action chunking: each step's target is its own action and the next
    // `chunk - 1` of its demo.
    let chunk = cfg.chunk;
    if chunk > 1 {
        demos.train = demos.train.chunked(chunk);
        demos.valid = demos.valid.chunked(chunk);
    }
    // On resume the standardisation of the run being continued is reused.
    let resume_meta = run::resume_meta(&out, resume)?;
    let norm = match &resume_meta {
        Some(m) => m.obs_norm.clone(),
        None => {
            let mut n = ObsNorm::new(obs_dim, cfg.normalize_obs);
            n.std_eps = cfg.obs_std_eps;
            n.update(&demos.train.obs);
            n
        }
    };
    // Residual targets: the normalised action minus its base, from the
    // observation the policy sees at that step.
    let base = ResidualBase::new(cfg.residual, spec.kind.obs_keys(), &cfg.obs_keys, &limits)?
        .map(|b| b.repeat(chunk));
    if let Some(b) = &base {
        for set in [&mut demos.train, &mut demos.valid] {
            if !set.is_empty() && set.obs_dim == obs_dim && set.act_dim == b.obs_index.len() {
                b.apply(&norm, &set.obs, &mut set.actions, -1.0);
            }
        }
    }
    let act_norm = match &resume_meta {
        Some(m) => m.action_norm.clone(),
        None => cfg
            .standardize_actions
            .then(|| ActionNorm::from_actions(&demos.train.actions, demos.train.act_dim, 1e-3)),
    };
    if let Some(an) = &act_norm {
        an.apply(&mut demos.train.actions);
        if !demos.valid.is_empty() && demos.valid.act_dim == demos.train.act_dim {
            an.apply(&mut demos.valid.actions);
        }
    }
    let arch = Arch {
        obs_dim,
        act_dim: limits.len() * chunk,
        actor_hidden: cfg.hidden.clone(),
        critic_hidden: vec![],
        activation: cfg.activation,
        init_std: 1.0,
        value_heads: 1,
    };
    // The checkpoints' shapes: the residual's carrier units are folded in.
    let saved_arch = match &base {
        Some(b) => Arch {
            actor_hidden: residual_hidden(&arch.actor_hidden, b),
            ..arch.clone()
        },
        None => arch.clone(),
    };
    let model = ActorCritic::new(&arch, seed, &device)?;
    let opt = AdamW::new(model.store.vars(), cfg.lr, cfg.weight_decay)?;
    let algorithm = match cfg.loss {
        BcLoss::Mse => "bc-mse",
        BcLoss::Mle => "bc-mle",
    };
    let mut meta = CheckpointMeta {
        algorithm: algorithm.into(),
        code_version: CODE_VERSION.into(),
        created_unix: 0,
        task: spec.kind.name().into(),
        obs_keys: cfg.obs_keys.clone(),
        arch: saved_arch,
        obs_norm: norm.clone(),
        action: ActionSpec::from_limits(spec.kind.robot(), &limits),
        dataset: Some(demos.source.clone()),
        hyper_parameters: serde_json::to_value(&cfg).unwrap_or_default(),
        seed,
        progress: TrainProgress {
            lr: cfg.lr,
            ..Default::default()
        },
        action_norm: act_norm.clone(),
        chunk,
        sim_revision: Some(crate::sim::SIM_REVISION),
    };
    // Observation noise spares the residual base's columns.
    let mut clean_columns = vec![false; obs_dim];
    if let Some(b) = &base {
        for &j in &b.obs_index {
            clean_columns[j] = true;
        }
    }
    let settings = RunSettings {
        out: out.clone(),
        steps: cfg.epochs,
        eval_every: cfg.eval_every,
        save_every: cfg.save_every,
        numbered: "epoch",
        resume,
        device: device.clone(),
        stop: stop.clone(),
        evaluation: Some(Evaluation {
            spec,
            obs_keys: cfg.obs_keys.clone(),
            episodes: cfg.eval_episodes,
            seed,
            threads: cfg.threads,
            chunk,
            act_dim: limits.len(),
        }),
    };
    // Checkpoints hold the policy in absolute [-1, 1] action units
    // (standardisation and residual base folded in).
    let mut trainer = BcTrainer {
        cfg,
        demos,
        model,
        opt,
        ema: None,
        norm,
        transform: ActionTransform {
            action_norm: act_norm,
            base,
        },
        clean_columns,
        obs_dim,
        seed,
        device,
        stop,
        initial_train_loss: f64::NAN,
        first_loss: None,
        last_loss: f64::NAN,
        last_valid: None,
        samples: 0,
    };
    let outcome = run::run(&mut trainer, &mut meta, settings, progress)?;
    // A run that never saved a `best` (stopped before its first
    // evaluation) keeps its final weights as `best`.
    let ck_dir = run::checkpoint_dir(&out);
    if !ck_dir.join("best.json").is_file() {
        let folded = trainer.transform.fold(&trainer.model, &meta.obs_norm)?;
        checkpoint::save(&ck_dir, "best", &folded, &meta, None)?;
    }
    Ok(BcSummary {
        epochs: outcome.completed,
        initial_train_loss: trainer.initial_train_loss,
        first_train_loss: trainer.first_loss.unwrap_or(f64::NAN),
        final_train_loss: trainer.last_loss,
        final_valid_loss: trainer.last_valid,
        best_success: outcome.best,
        best_checkpoint: ck_dir.join("best.safetensors"),
        last_checkpoint: outcome.last_checkpoint,
        interrupted: outcome.interrupted,
        samples_per_s: trainer.samples as f64 / outcome.seconds.max(1e-9),
    })
}
