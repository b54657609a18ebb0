//! The training harness every trainer plugs into. A trainer (BC, PPO, GAIL and
//! BC-PPO today) implements [`Trainer`]: one epoch or iteration at a time,
//! its policy in checkpoint form and as evaluation actions, its optimiser.
//! [`run`] owns the rest, the same for all of them:
//!
//! - the run folder: `log.csv`, `curves.png`, `checkpoints/`;
//! - `--resume` from `checkpoints/last` (shapes and algorithm checked);
//! - the CSV log, one row per step, appended on resume, and its plots;
//! - the simulator evaluation every `eval_every` steps and on the last,
//!   keeping the checkpoint with the best success rate as `best`;
//! - `last` (with optimiser state) after every step, numbered checkpoints
//!   every `save_every` steps;
//! - the [`StopFlag`] (Ctrl-C), checked before every step; `last` is
//!   saved either way.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use candle_core::Device;

use super::action::ActionSpec;
use super::checkpoint::{self, CheckpointMeta};
use super::error::{io_err, Result, TrainError};
use super::eval;
use super::log::{self, CsvLog, LogRow, Progress};
use super::model::ActorCritic;
use super::optim::AdamW;
use super::policy::ChunkEnsemble;
use crate::sim::TaskSpec;

/// A flag set from outside (Ctrl-C) that asks a training loop to save a
/// checkpoint and stop.
pub type StopFlag = Arc<AtomicBool>;

/// Mixed into the run seed for the evaluation episodes, so a trainer never
/// evaluates on the seeds it trains on.
const EVAL_SEED_MIX: u64 = 0x5eed;

/// Where a run folder keeps its checkpoints: `out/checkpoints`.
pub fn checkpoint_dir(out: &Path) -> PathBuf {
    out.join("checkpoints")
}

/// The sidecar of the checkpoint a run in `out` continues from
/// (`checkpoints/last`), when `resume` is set and there is one; trainers
/// whose setup depends on it (BC's normalisation statistics) read it first.
pub fn resume_meta(out: &Path, resume: bool) -> Result<Option<CheckpointMeta>> {
    let dir = checkpoint_dir(out);
    if resume && dir.join("last.json").is_file() {
        Ok(Some(checkpoint::load_meta(&dir, "last")?))
    } else {
        Ok(None)
    }
}

/// What one epoch or iteration produced.
#[derive(Debug, Clone, Default)]
pub struct Step {
    /// Its log row; [`run`] fills `iteration`, `seconds` and the evaluation.
    pub row: LogRow,
    /// A held-out loss (lower is better) that ranks checkpoints of equal
    /// success and, in a run without evaluation, ranks them alone; `None`
    /// keeps `best` to evaluated successes.
    pub loss: Option<f64>,
    /// The stop flag cut the step short: it is logged and saved, not
    /// evaluated, and the run ends after it.
    pub interrupted: bool,
}

/// A trainer as [`run`] drives it.
pub trait Trainer {
    /// Continues from checkpoint `dir/name`: `meta` is its sidecar and
    /// `model` its model in checkpoint form; the trainer restores its
    /// weights, normalisation and optimiser (moments from the same files).
    fn restore(
        &mut self,
        meta: &CheckpointMeta,
        model: &ActorCritic,
        dir: &Path,
        name: &str,
    ) -> Result<()>;

    /// Called once after any resume, before the first step.
    fn start(&mut self) -> Result<()> {
        Ok(())
    }

    /// Whether the starting policy (a warm start) is evaluated before any
    /// step and logged as step 0, so `best` is never worse than it.
    fn evaluate_at_start(&self) -> bool {
        false
    }

    /// Runs epoch or iteration `it` (from 1); `None` when the stop flag
    /// ended it before it did anything.
    fn step(&mut self, it: usize) -> Result<Option<Step>>;

    /// Writes the trainer's own progress into the sidecar after a step
    /// ([`run`] sets `completed`, `optimizer_steps`, `lr` and `success`).
    fn record(&self, _meta: &mut CheckpointMeta) {}

    /// The policy as checkpoints hold it.
    fn saved_model(&self) -> Result<ActorCritic>;

    /// The deterministic policy's environment actions (normalised, whole
    /// chunks) for raw flattened observation rows, as evaluated.
    fn eval_actions(&self, rows: Vec<f32>) -> Result<Vec<f32>>;

    /// The policy's optimiser, whose step count and learning rate the
    /// sidecar records and whose moments `last` holds.
    fn optimizer(&self) -> &AdamW;

    /// Saves `last` in `dir`: `model` (from [`Trainer::saved_model`]) with
    /// the optimiser state, and whatever else the trainer needs to resume.
    fn save_last(&self, dir: &Path, model: &ActorCritic, meta: &CheckpointMeta) -> Result<PathBuf> {
        checkpoint::save(dir, "last", model, meta, Some(self.optimizer()))
    }

    /// Whether an evaluation's success rate also fills the row's `success`
    /// column (BC, which has no rollouts of its own to count).
    fn eval_is_success(&self) -> bool {
        false
    }
}

/// The simulator evaluation of a run: the deterministic policy on
/// `episodes` seeded episodes.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// The task.
    pub spec: TaskSpec,
    /// Observation keys the policy reads, in order.
    pub obs_keys: Vec<String>,
    /// Episodes per evaluation.
    pub episodes: usize,
    /// The run's seed; the episodes' seeds derive from it mixed with a
    /// constant, other seeds than the run trains on.
    pub seed: u64,
    /// Simulator threads (0 = one per core).
    pub threads: usize,
    /// Actions per prediction (executed through their temporal ensemble).
    pub chunk: usize,
    /// The task's action width (one action, not a chunk).
    pub act_dim: usize,
}

/// How [`run`] drives a trainer.
pub struct RunSettings {
    /// Run folder (`log.csv`, `curves.png`, `checkpoints/`).
    pub out: PathBuf,
    /// Epochs or iterations in all, resumed ones included.
    pub steps: usize,
    /// Evaluate every this many steps and on the last (0 = never).
    pub eval_every: usize,
    /// Save a numbered checkpoint every this many steps (0 = never).
    pub save_every: usize,
    /// Name of the numbered checkpoints before `_NNNNN`: `epoch`, `iter`.
    pub numbered: &'static str,
    /// Continue from `checkpoints/last` when it exists.
    pub resume: bool,
    /// Device the resumed checkpoint is loaded onto.
    pub device: Device,
    /// Set to stop before the next step (the last checkpoint is saved).
    pub stop: Option<StopFlag>,
    /// The evaluation; `None` (no simulator task) never evaluates.
    pub evaluation: Option<Evaluation>,
}

/// What [`run`] did.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    /// Steps completed, resumed ones included.
    pub completed: usize,
    /// Best evaluated success rate and its step.
    pub best: Option<(f64, usize)>,
    /// The `last` checkpoint's weights file.
    pub last_checkpoint: PathBuf,
    /// Stopped early by the stop flag.
    pub interrupted: bool,
    /// Seconds from opening the log to the end of the last step.
    pub seconds: f64,
}

/// The success rate of `trainer`'s deterministic policy under `ev`, its
/// actions mapped by `action` (the checkpoint's).
fn success_rate<T: Trainer + ?Sized>(
    trainer: &T,
    ev: &Evaluation,
    action: &ActionSpec,
) -> Result<f64> {
    let mut ensemble = ChunkEnsemble::new(ev.chunk, ev.act_dim, ev.episodes);
    let report = eval::evaluate(
        &ev.spec,
        &ev.obs_keys,
        action,
        ev.episodes,
        ev.seed ^ EVAL_SEED_MIX,
        ev.threads,
        eval::EvalOutput::default(),
        |active, rows| ensemble.step(active, &trainer.eval_actions(rows)?),
    )?;
    Ok(report.success.rate)
}

/// Trains `trainer` for `settings.steps` steps in `settings.out` (see the
/// module docs); `meta` is the sidecar every checkpoint is written with,
/// updated as the run goes. `progress` hears of every step's row.
pub fn run<T: Trainer + ?Sized>(
    trainer: &mut T,
    meta: &mut CheckpointMeta,
    settings: RunSettings,
    progress: Progress<'_>,
) -> Result<RunOutcome> {
    let s = settings;
    let ck_dir = checkpoint_dir(&s.out);
    std::fs::create_dir_all(&ck_dir).map_err(io_err(&ck_dir))?;
    let mut start = 0usize;
    // (success, -loss, step): ties on success go to the lower loss.
    let mut best: Option<(f64, f64, usize)> = None;
    let last_json = ck_dir.join("last.json");
    if s.resume && last_json.is_file() {
        let (m, loaded) = checkpoint::load(&last_json, &s.device)?;
        if m.arch != meta.arch || m.algorithm != meta.algorithm {
            return Err(TrainError::Checkpoint {
                path: last_json,
                detail: format!(
                    "cannot resume: it is a {} run with other shapes, this one {}",
                    m.algorithm, meta.algorithm
                ),
            });
        }
        trainer.restore(&m, &loaded, &ck_dir, "last")?;
        // The sidecar carries the restored state (PPO's running observation
        // statistics) even when no step runs before `last` is saved again.
        trainer.record(meta);
        start = m.progress.completed;
        best = m
            .progress
            .best_success
            .map(|rate| (rate, f64::NEG_INFINITY, start));
        meta.progress = m.progress;
        tracing::info!(completed = start, algorithm = %meta.algorithm, "resuming");
    }
    trainer.start()?;
    let log_path = s.out.join("log.csv");
    let mut log = CsvLog::open(&log_path, s.resume && start > 0)?;
    let t0 = std::time::Instant::now();
    let evaluation = s.evaluation.as_ref().filter(|_| s.eval_every > 0);
    if let Some(ev) = evaluation.filter(|_| start == 0 && trainer.evaluate_at_start()) {
        let rate = success_rate(trainer, ev, &meta.action)?;
        best = Some((rate, f64::NEG_INFINITY, 0));
        meta.progress.best_success = Some(rate);
        checkpoint::save(&ck_dir, "best", &trainer.saved_model()?, meta, None)?;
        log.write(&LogRow {
            iteration: 0,
            eval_success: Some(rate),
            seconds: t0.elapsed().as_secs_f64(),
            ..Default::default()
        })?;
    }
    // Without evaluation, `best` is the lowest loss of this invocation.
    let mut best_loss = f64::INFINITY;
    let mut completed = start;
    let mut last_checkpoint = None;
    let mut interrupted = false;
    for it in start + 1..=s.steps {
        if s.stop.as_ref().is_some_and(|f| f.load(Ordering::Relaxed)) {
            interrupted = true;
            break;
        }
        let Some(step) = trainer.step(it)? else {
            interrupted = true;
            break;
        };
        let mut row = step.row;
        row.iteration = it;
        row.seconds = t0.elapsed().as_secs_f64();
        meta.progress.completed = it;
        meta.progress.optimizer_steps = trainer.optimizer().t;
        meta.progress.lr = trainer.optimizer().lr;
        meta.progress.success = None;
        trainer.record(meta);
        // The step's policy in checkpoint form, once for every file it is
        // saved to.
        let saved = trainer.saved_model()?;
        if let Some(ev) = evaluation {
            if !step.interrupted && (it % s.eval_every == 0 || it == s.steps) {
                let rate = success_rate(trainer, ev, &meta.action)?;
                row.eval_success = Some(rate);
                if trainer.eval_is_success() {
                    row.success = Some(rate);
                }
                meta.progress.success = Some(rate);
                let key = (rate, step.loss.map_or(f64::NEG_INFINITY, |l| -l), it);
                if best.is_none_or(|b| key.0 > b.0 || (key.0 == b.0 && key.1 > b.1)) {
                    best = Some(key);
                    meta.progress.best_success = Some(rate);
                    checkpoint::save(&ck_dir, "best", &saved, meta, None)?;
                    tracing::info!(step = it, success = rate, "new best checkpoint");
                }
            }
        } else if let Some(l) = step.loss.filter(|l| *l < best_loss) {
            best_loss = l;
            checkpoint::save(&ck_dir, "best", &saved, meta, None)?;
        }
        if s.save_every > 0 && it % s.save_every == 0 {
            let name = format!("{}_{it:05}", s.numbered);
            checkpoint::save(&ck_dir, &name, &saved, meta, None)?;
        }
        last_checkpoint = Some(trainer.save_last(&ck_dir, &saved, meta)?);
        completed = it;
        log.write(&row)?;
        progress(&row, s.steps);
        if step.interrupted {
            interrupted = true;
            break;
        }
    }
    // Every step saved `last`; a run that did none (already complete, or
    // stopped before its first) saves the state it holds.
    let last_checkpoint = match last_checkpoint {
        Some(p) => p,
        None => trainer.save_last(&ck_dir, &trainer.saved_model()?, meta)?,
    };
    let seconds = t0.elapsed().as_secs_f64();
    // BC's steps are epochs (its numbered checkpoints `epoch_NNNNN`), PPO's iterations.
    let x_label = if s.numbered == "epoch" {
        "epoch"
    } else {
        "iteration"
    };
    if let Err(e) = log::plot_csv(&log_path, &s.out.join("curves.png"), x_label) {
        tracing::warn!("could not draw curves: {e}");
    }
    Ok(RunOutcome {
        completed,
        best: best.map(|b| (b.0, b.2)),
        last_checkpoint,
        interrupted,
        seconds,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::action::ActionSpec;
    use crate::train::model::Arch;
    use crate::train::nn::{Activation, ObsNorm};

    /// A trainer whose steps report scripted losses.
    struct Scripted {
        model: ActorCritic,
        opt: AdamW,
        losses: Vec<f64>,
        /// Steps run by this invocation.
        steps: Vec<usize>,
        /// The `completed` of the checkpoint it was restored from.
        restored: Option<usize>,
        /// Raised after this step.
        stop_after: Option<(usize, StopFlag)>,
        /// Samples its running statistics have seen (one per step), as
        /// PPO's observation normaliser: restored and recorded.
        seen: f64,
    }

    fn arch() -> Arch {
        Arch {
            obs_dim: 2,
            act_dim: 1,
            actor_hidden: vec![3],
            critic_hidden: vec![],
            activation: Activation::Relu,
            init_std: 0.5,
            value_heads: 1,
        }
    }

    fn scripted(losses: &[f64]) -> Scripted {
        let model = ActorCritic::new(&arch(), 1, &Device::Cpu).unwrap();
        let opt = AdamW::new(model.store.vars(), 1e-3, 0.0).unwrap();
        Scripted {
            model,
            opt,
            losses: losses.to_vec(),
            steps: vec![],
            restored: None,
            stop_after: None,
            seen: 0.0,
        }
    }

    impl Trainer for Scripted {
        fn restore(
            &mut self,
            meta: &CheckpointMeta,
            _: &ActorCritic,
            _: &Path,
            _: &str,
        ) -> Result<()> {
            self.restored = Some(meta.progress.completed);
            self.seen = meta.obs_norm.count;
            Ok(())
        }

        fn record(&self, meta: &mut CheckpointMeta) {
            meta.obs_norm.count = self.seen;
        }

        fn step(&mut self, it: usize) -> Result<Option<Step>> {
            self.steps.push(it);
            self.seen += 1.0;
            if let Some((at, flag)) = &self.stop_after {
                flag.store(it >= *at, Ordering::Relaxed);
            }
            let loss = self.losses[it - 1];
            Ok(Some(Step {
                row: LogRow {
                    train_loss: Some(loss),
                    ..Default::default()
                },
                loss: Some(loss),
                interrupted: false,
            }))
        }

        fn saved_model(&self) -> Result<ActorCritic> {
            Ok(self.model.clone())
        }

        fn eval_actions(&self, rows: Vec<f32>) -> Result<Vec<f32>> {
            Ok(vec![0.0; rows.len() / 2])
        }

        fn optimizer(&self) -> &AdamW {
            &self.opt
        }
    }

    fn meta() -> CheckpointMeta {
        CheckpointMeta {
            algorithm: "scripted".into(),
            code_version: String::new(),
            created_unix: 0,
            task: "toy".into(),
            obs_keys: vec![],
            arch: arch(),
            obs_norm: ObsNorm::new(2, false),
            action: ActionSpec {
                names: vec!["j".into()],
                lower: vec![-1.0],
                upper: vec![1.0],
                arm: Default::default(),
            },
            dataset: None,
            hyper_parameters: serde_json::Value::Null,
            seed: 0,
            progress: Default::default(),
            action_norm: None,
            chunk: 1,
            sim_revision: None,
        }
    }

    fn settings(out: &Path, steps: usize, resume: bool, stop: Option<StopFlag>) -> RunSettings {
        RunSettings {
            out: out.to_path_buf(),
            steps,
            eval_every: 0,
            save_every: 2,
            numbered: "step",
            resume,
            device: Device::Cpu,
            stop,
            evaluation: None,
        }
    }

    fn completed_of(out: &Path, name: &str) -> usize {
        checkpoint::load_meta(&checkpoint_dir(out), name)
            .unwrap()
            .progress
            .completed
    }

    #[test]
    fn without_evaluation_best_is_the_lowest_loss_and_resume_appends() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        let losses = [3.0, 1.0, 2.0, 0.5, 4.0];
        let mut t = scripted(&losses);
        let mut rows = vec![];
        let o = run(
            &mut t,
            &mut meta(),
            settings(out, 3, false, None),
            &mut |r, n| rows.push((r.iteration, n)),
        )
        .unwrap();
        assert_eq!((o.completed, o.interrupted, o.best), (3, false, None));
        assert_eq!(rows, vec![(1, 3), (2, 3), (3, 3)]);
        assert_eq!(completed_of(out, "best"), 2);
        assert_eq!(completed_of(out, "last"), 3);
        assert_eq!(completed_of(out, "step_00002"), 2);
        assert!(o.last_checkpoint.ends_with("checkpoints/last.safetensors"));

        let mut t = scripted(&losses);
        let o = run(
            &mut t,
            &mut meta(),
            settings(out, 5, true, None),
            &mut |_, _| {},
        )
        .unwrap();
        assert_eq!(
            (t.restored, t.steps.clone(), o.completed),
            (Some(3), vec![4, 5], 5)
        );
        // This invocation's lowest loss (step 4) replaced `best`.
        assert_eq!(completed_of(out, "best"), 4);
        assert_eq!(completed_of(out, "step_00004"), 4);
        let log = std::fs::read_to_string(out.join("log.csv")).unwrap();
        let first: Vec<&str> = log.lines().filter_map(|l| l.split(',').next()).collect();
        assert_eq!(first, vec!["iteration", "1", "2", "3", "4", "5"]);

        let mut other = meta();
        other.algorithm = "other".into();
        let e = run(
            &mut scripted(&losses),
            &mut other,
            settings(out, 6, true, None),
            &mut |_, _| {},
        )
        .unwrap_err();
        assert!(e.to_string().contains("cannot resume"), "{e}");
    }

    #[test]
    fn resuming_a_finished_run_keeps_the_trainers_recorded_state_in_last() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        let mut t = scripted(&[1.0; 3]);
        run(
            &mut t,
            &mut meta(),
            settings(out, 3, false, None),
            &mut |_, _| {},
        )
        .unwrap();
        let count = |name| {
            checkpoint::load_meta(&checkpoint_dir(out), name)
                .unwrap()
                .obs_norm
                .count
        };
        assert_eq!(count("last"), 3.0);
        let mut t = scripted(&[1.0; 3]);
        let o = run(
            &mut t,
            &mut meta(),
            settings(out, 3, true, None),
            &mut |_, _| {},
        )
        .unwrap();
        assert_eq!((t.steps.len(), o.completed), (0, 3));
        assert_eq!(count("last"), 3.0);
    }

    #[test]
    fn the_stop_flag_ends_the_run_before_the_next_step_and_last_is_saved() {
        let dir = tempfile::tempdir().unwrap();
        let flag: StopFlag = Arc::new(AtomicBool::new(false));
        let mut t = scripted(&[1.0; 5]);
        t.stop_after = Some((2, flag.clone()));
        let s = settings(dir.path(), 5, false, Some(flag.clone()));
        let o = run(&mut t, &mut meta(), s, &mut |_, _| {}).unwrap();
        assert_eq!(
            (t.steps.clone(), o.completed, o.interrupted),
            (vec![1, 2], 2, true)
        );
        assert_eq!(completed_of(dir.path(), "last"), 2);

        // Stopped before its first step: `last` holds the starting state.
        let dir = tempfile::tempdir().unwrap();
        let mut t = scripted(&[1.0; 5]);
        let s = settings(dir.path(), 5, false, Some(flag));
        let o = run(&mut t, &mut meta(), s, &mut |_, _| {}).unwrap();
        assert_eq!((t.steps.len(), o.completed, o.interrupted), (0, 0, true));
        assert_eq!(completed_of(dir.path(), "last"), 0);
    }
}
