//! `dexbridge bench table`: the thesis' Table 4.1 on our simulator. For
//! each UR5 task it records demonstrations with the virtual operator through
//! the teleop bridge, keeps the successes and splits them trajectory-wise,
//! then trains pure BC (MLE), BC-PPO as the thesis ran it, BC-PPO with the
//! fixes (warm start from the BC run, a small fixed rate, a KL anchor to the
//! frozen BC policy), on lift PPO on the dense reward, and Wd-GAIL on lift
//! and on hand-pose (whose demos come from the scripted expert, and which
//! runs Wd-GAIL alone, as the thesis did); the scarce-demo rows repeat BC
//! and the fixes on the first few training demos. The Franka tasks train
//! PPO from the reward; on Franka lift the PPO row's policy then records
//! the demos of BC and BC-PPO, as in the thesis. Each run's best
//! checkpoint (chosen by the trainer's own success evaluations) is scored on
//! fresh seeds; the time to that best evaluation and the run's total time
//! are reported beside the thesis' figures.
//!
//! Every step runs the command a user would type (`teleop`, `dataset
//! filter/split`, `train ...`), and every run's configuration is written
//! into its folder, so each row can be reproduced on its own.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use dexbridge::sim::{TaskKind, TaskSpec};
use dexbridge::train::config::{
    cpu_obs_keys, load_config_over, task_obs_keys, ActionCentre, PpoLrSchedule,
};
use dexbridge::train::eval::{evaluate_policy, EvalOutput, EvalReport};
use dexbridge::train::gail::GailConfig;
use dexbridge::train::log::evaluation_at;
use dexbridge::train::policy::Policy;
use dexbridge::train::{BcConfig, BcLoss, PpoConfig, TrainError};
use dexbridge_datasets::curation;
use serde::{Deserialize, Serialize};

use crate::cli::expert::{run_expert, ExpertArgs, NoiseArgs};
use crate::cli::run_command;
use crate::cli::teleop::record_virtual_operator;

/// `dexbridge bench table` arguments.
#[derive(Debug, clap::Args)]
pub struct TableArgs {
    /// Folder for the demonstrations, the runs and the table (created; it
    /// must not hold an earlier table's datasets unless `--reuse-demos`).
    #[arg(long, default_value = "build/table")]
    pub dir: PathBuf,
    /// Tasks, in order.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [TaskKind::Lift, TaskKind::PickPlace])]
    pub tasks: Vec<TaskKind>,
    /// Settings over the embedded defaults (TOML or JSON; nested tables
    /// `[bc]`, `[bc_ppo_thesis]`, `[bc_ppo_fixes]`, `[ppo]`, `[wd_gail]` set
    /// single fields).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Seed of the demonstrations, the splits and the trainers.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Use the demonstration datasets already in `--dir` instead of
    /// recording them (their recording time is then not in the total).
    #[arg(long)]
    pub reuse_demos: bool,
    /// Print the rows as JSON as well.
    #[arg(long)]
    pub json: bool,
}

/// Everything the table runs, with the defaults that fit the whole table
/// in under an hour on a 2-core machine.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TableConfig {
    /// Successful virtual-operator demonstrations per task (the thesis'
    /// 100): episodes are recorded in rounds, each as many as are still
    /// missing, until this many have succeeded.
    pub demos: usize,
    /// The most episodes recorded per task in reaching `demos`; fewer
    /// successes than `demos` by then is an error.
    pub max_episodes: usize,
    /// Fraction of the successful episodes held out for validation.
    pub val_ratio: f64,
    /// DART noise levels of the demos: the episodes are recorded in equal
    /// parts, one session per level, with this arm-joint sigma (rad; the
    /// hand joints get half, correlated over 20 steps). The simulator
    /// executes the perturbed targets and the clean commands are the labels.
    pub noise_levels: Vec<f32>,
    /// Episodes of the final evaluation of each run's best checkpoint.
    pub eval_episodes: usize,
    /// Seed of the final evaluation (the trainers evaluate on others).
    pub eval_seed: u64,
    /// Pure BC.
    pub bc: BcConfig,
    /// BC-PPO as the thesis ran it (appendix B), for a budget of iterations.
    pub bc_ppo_thesis: PpoConfig,
    /// BC-PPO with the fixes: its actor starts from BC's best checkpoint
    /// (taking its shape and activation) on BC's observation.
    pub bc_ppo_fixes: PpoConfig,
    /// PPO on the dense reward (UR5 lift: the thesis did not run it).
    pub ppo: PpoConfig,
    /// PPO on Franka lift (section 4.2.1), on the task's every observation key.
    pub franka_lift_ppo: PpoConfig,
    /// PPO on Franka reach with hand pose (section 4.2.2), on the task's
    /// every observation key.
    pub franka_reach_ppo: PpoConfig,
    /// BC on Franka lift's demos, which are rollouts of the Franka lift PPO
    /// row's best policy (section 4.3.1: MLE, the 256-128-64 network).
    pub franka_lift_bc: BcConfig,
    /// BC-PPO on the same demos as the thesis ran it: PPO (here the CPU
    /// preset of the PPO row) with lambda_BC x the MLE loss on expert pairs.
    pub franka_lift_bc_ppo: PpoConfig,
    /// BC-PPO (fixes) on Franka lift: the same, started from the BC row's
    /// best checkpoint (in BC's action space) with the rate taken down
    /// linearly.
    pub franka_lift_bc_ppo_fixes: PpoConfig,
    /// The scarce-demo rows: pure BC and BC-PPO (fixes) on the first
    /// `demos` training demos of a task (its validation demos unchanged).
    pub scarce: Vec<Scarce>,
    /// Wd-GAIL (lift and hand-pose; on hand-pose the generator observes
    /// the task's own keys, see `GailConfig::for_task`).
    pub wd_gail: GailConfig,
}

impl Default for TableConfig {
    fn default() -> Self {
        // MLE as in the thesis, on BC's other defaults; its best epoch came
        // early (epoch 2 of 30 on 80 lift demos), hence 20 epochs each
        // evaluated.
        let bc = BcConfig {
            loss: BcLoss::Mle,
            epochs: 20,
            eval_every: 1,
            eval_episodes: 30,
            train_key: "success_train".into(),
            valid_key: "success_valid".into(),
            ..BcConfig::default()
        };
        let bc_ppo_thesis = PpoConfig {
            iterations: 200,
            eval_every: 20,
            eval_episodes: 30,
            save_every: 0,
            train_key: "success_train".into(),
            ..PpoConfig::bc_ppo()
        };
        // The fixes: BC's network as the start (trained on in BC's action
        // space), a small fixed rate, and a KL anchor to the frozen BC policy
        // on the rollout's states instead of the MLE term on the demos. On
        // 54 pick-place demos the MLE term (lambda_BC 1 decaying 1% per
        // iteration, a pass over the demos per iteration) took the policy
        // from 33% to 10-20% within 30 iterations, with or without the
        // anchor; the anchor alone (weight 1) held 26-46% over 60. At 1e-5 a
        // few iterations of 384 noisy transitions already cost half of BC's
        // success on lift; 3e-6 held.
        let bc_ppo_fixes = PpoConfig {
            iterations: 60,
            eval_every: 5,
            lr: 3e-6,
            schedule: PpoLrSchedule::Fixed,
            bc_coef: 0.0,
            anchor_coef: 1.0,
            ..bc_ppo_thesis.clone()
        };
        // PPO on the UR5: the CPU preset.
        let ppo = PpoConfig {
            iterations: 1500,
            eval_every: 50,
            eval_episodes: 10,
            save_every: 0,
            obs_keys: cpu_obs_keys(TaskKind::Lift),
            ..PpoConfig::cpu()
        };
        // The Franka rows: PPO's CPU preset on every key of the task,
        // evaluated every 25 iterations on 10 episodes.
        let franka = |task: TaskKind, iterations: usize| PpoConfig {
            iterations,
            eval_every: 25,
            eval_episodes: 10,
            save_every: 0,
            obs_keys: cpu_obs_keys(task),
            ..PpoConfig::cpu()
        };
        let franka_lift_ppo = franka(TaskKind::FrankaLift, 3000);
        let franka_reach_ppo = franka(TaskKind::FrankaReachPose, 2000);
        // One action per step, as the thesis' BC: on the policy's clean
        // rollouts, chunks of 20 reached 80% in 200 epochs, single steps
        // 90-100% (20 epochs: 10%). Noise of 0.1 on the normalised
        // observations shows it states a little off the policy's own (seeds
        // 0-2: 28-29/30 in 400 epochs, 26-29/30 without the noise).
        let franka_lift_bc = BcConfig {
            hidden: vec![256, 128, 64],
            obs_keys: task_obs_keys(TaskKind::FrankaLift),
            chunk: 1,
            epochs: 400,
            obs_noise: 0.1,
            eval_every: 10,
            eval_episodes: 10,
            ..bc.clone()
        };
        let franka_lift_bc_ppo = PpoConfig {
            bc_coef: 0.1,
            train_key: "success_train".into(),
            ..franka_lift_ppo.clone()
        };
        // From scratch the adaptive rate swings between 1e-5 and 1e-2 and
        // the policy collapses late; from BC with a falling rate it held
        // 90-100% over 1,000 iterations and ended at 29/30 (BC 28/30).
        let franka_lift_bc_ppo_fixes = PpoConfig {
            iterations: 1000,
            lr: 1e-4,
            schedule: PpoLrSchedule::Linear,
            action_centre: ActionCentre::Limits,
            ..franka_lift_bc_ppo.clone()
        };
        let mut wd_gail = GailConfig {
            train_key: "success_train".into(),
            ..GailConfig::default()
        };
        // Evaluated every 20 iterations on 10 episodes (the final score is
        // the table's 30): Wd-GAIL's success swings between evaluations.
        wd_gail.generator.eval_every = 20;
        wd_gail.generator.save_every = 0;
        TableConfig {
            demos: 100,
            // 100 lift demos took 132 episodes of the noise mix below.
            max_episodes: 300,
            val_ratio: 0.2,
            // A third clean, a third at 0.005 rad and a third at 0.01 rad: BC
            // (MSE) on 80 clean lift demos peaked at 30-57% in one epoch; on
            // this mix (64 demos kept) it reached 73% on the final
            // evaluation, MLE 97% at its best epoch.
            noise_levels: vec![0.0, 0.005, 0.01],
            eval_episodes: 30,
            eval_seed: 123,
            bc,
            bc_ppo_thesis,
            bc_ppo_fixes,
            ppo,
            franka_lift_ppo,
            franka_reach_ppo,
            franka_lift_bc,
            franka_lift_bc_ppo,
            franka_lift_bc_ppo_fixes,
            scarce: vec![
                Scarce {
                    task: TaskKind::Lift,
                    demos: 10,
                },
                Scarce {
                    task: TaskKind::PickPlace,
                    demos: 20,
                },
            ],
            wd_gail,
        }
    }
}

/// One scarce-demo experiment: BC and BC-PPO (fixes) on fewer demos.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scarce {
    /// Task (one of the table's UR5 tasks with operator demos).
    pub task: TaskKind,
    /// Training demos kept: the first this many of `success_train`.
    pub demos: usize,
}

/// The methods of the table, in row order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Behavioural cloning alone.
    Bc,
    /// BC-PPO with the thesis' settings.
    BcPpoThesis,
    /// BC-PPO with the fixes.
    BcPpoFixes,
    /// PPO on the dense reward.
    Ppo,
    /// Wasserstein GAIL.
    WdGail,
}

impl Method {
    /// The rows of a task: PPO on the dense reward and Wd-GAIL only on
    /// lift, hand-pose Wd-GAIL alone, as in the thesis.
    fn of(task: TaskKind) -> Vec<Method> {
        match task {
            TaskKind::Lift => vec![
                Method::Bc,
                Method::BcPpoThesis,
                Method::BcPpoFixes,
                Method::Ppo,
                Method::WdGail,
            ],
            TaskKind::PickPlace => vec![Method::Bc, Method::BcPpoThesis, Method::BcPpoFixes],
            TaskKind::HandPose => vec![Method::WdGail],
            // PPO first: its best policy records the demos of the others.
            TaskKind::FrankaLift => vec![
                Method::Ppo,
                Method::Bc,
                Method::BcPpoThesis,
                Method::BcPpoFixes,
            ],
            TaskKind::FrankaReachPose => vec![Method::Ppo],
        }
    }

    fn label(self) -> &'static str {
        match self {
            Method::Bc => "Pure BC",
            Method::BcPpoThesis => "BC-PPO (thesis)",
            Method::BcPpoFixes => "BC-PPO (fixes)",
            Method::Ppo => "Pure PPO (dense)",
            Method::WdGail => "Wd-GAIL",
        }
    }

    fn folder(self) -> &'static str {
        match self {
            Method::Bc => "bc",
            Method::BcPpoThesis => "bc-ppo-thesis",
            Method::BcPpoFixes => "bc-ppo-fixes",
            Method::Ppo => "ppo",
            Method::WdGail => "wd-gail",
        }
    }

    /// The thesis' Table 4.1 figures: success, convergence and total
    /// seconds (PPO on the UR5: the Franka lift's, the only robot it was
    /// run on; the Franka rows: section 4.2; Wd-GAIL: section 4.4.1).
    fn thesis(self, task: TaskKind) -> &'static str {
        match (task, self) {
            (TaskKind::HandPose, Method::WdGail) => "100%, 147 s (it. 300), 736 s",
            (_, Method::WdGail) => "failed (no success reported)",
            (TaskKind::HandPose, _) => "not run",
            (TaskKind::FrankaLift, Method::Ppo) => "100%, 286 s (it. 800), 537 s",
            (TaskKind::FrankaLift, Method::Bc) => "93.3% (100 PPO-policy demos)",
            (TaskKind::FrankaLift, Method::BcPpoThesis) => "100% (it. 1400 of 4000)",
            (TaskKind::FrankaReachPose, Method::Ppo) => "100%, 493 s (it. 600), 1232 s",
            (TaskKind::FrankaLift | TaskKind::FrankaReachPose, _) => "not run",
            (TaskKind::Lift, Method::Bc) => "86.7%, 101 s, 380 s",
            (TaskKind::Lift, Method::BcPpoThesis) => "83.3%, 1449 s, 2898 s",
            (TaskKind::PickPlace, Method::Bc) => "70.0%, 169 s, 508 s",
            (TaskKind::PickPlace, Method::BcPpoThesis) => "63.3%, 1598 s, 3994 s",
            (_, Method::Ppo) => "Franka lift only: 100%, 286 s, 537 s",
            (_, Method::BcPpoFixes) => "proposed, not run",
        }
    }
}

/// One row of the table.
#[derive(Debug, Clone, Serialize)]
pub struct TableRow {
    /// Task.
    pub task: TaskKind,
    /// Method.
    pub method: Method,
    /// Training demos of a scarce-demo row (unset: all of them).
    pub demos: Option<usize>,
    /// Final evaluation of the run's best checkpoint.
    pub eval: EvalReport,
    /// Iteration (BC: epoch) of the checkpoint scored, the best of the
    /// trainer's evaluations.
    pub best_iteration: Option<usize>,
    /// Seconds from the start of training to that evaluation.
    pub converge_s: Option<f64>,
    /// Seconds the whole training run took.
    pub total_s: f64,
    /// The checkpoint scored.
    pub checkpoint: PathBuf,
    /// Why the run ended early, when it diverged (its best checkpoint
    /// before that is the one scored).
    pub stopped: Option<String>,
}

impl TableRow {
    /// The row's method, with the demo count of a scarce-demo row.
    fn label(&self) -> String {
        match self.demos {
            Some(n) => format!("{} ({n} demos)", self.method.label()),
            None => self.method.label().to_string(),
        }
    }
}

/// What the demonstrations of one task were.
#[derive(Debug, Clone, Serialize)]
pub struct DemoSummary {
    /// Task.
    pub task: TaskKind,
    /// The dataset.
    pub dataset: PathBuf,
    /// Episodes recorded.
    pub episodes: usize,
    /// Of those, successful (the demos).
    pub successes: usize,
    /// Training and validation episodes of the split.
    pub train: usize,
    /// Validation episodes.
    pub valid: usize,
    /// Seconds of recording (0 when reused).
    pub seconds: f64,
}

/// Runs `dexbridge bench table`.
pub fn run(args: TableArgs) -> Result<()> {
    let cfg = match &args.config {
        Some(p) => load_config_over(p, TableConfig::default())
            .with_context(|| format!("reading {}", p.display()))?,
        None => TableConfig::default(),
    };
    anyhow::ensure!(cfg.demos > 0, "demos must be at least 1");
    anyhow::ensure!(
        cfg.max_episodes >= cfg.demos,
        "max_episodes ({}) must be at least demos ({})",
        cfg.max_episodes,
        cfg.demos
    );
    anyhow::ensure!(cfg.eval_episodes > 0, "eval_episodes must be at least 1");
    refuse_to_overwrite(&args, &cfg)?;
    std::fs::create_dir_all(&args.dir)
        .with_context(|| format!("creating {}", args.dir.display()))?;
    write_json(&args.dir.join("table-config.json"), &cfg)?;
    let started = Instant::now();
    let mut demos = Vec::new();
    let mut rows = Vec::new();
    let report = |row: &TableRow| {
        println!(
            "{} {}: {} (best at {}), {:.0} s",
            row.task,
            row.label(),
            row.eval.success,
            row.converge_s.map_or("-".into(), |s| format!("{s:.0} s")),
            row.total_s
        )
    };
    for &task in &args.tasks {
        // PPO learns from the reward alone; the first method that needs
        // demos records them (on Franka lift from the PPO row's policy).
        let mut dataset: Option<PathBuf> = None;
        for method in Method::of(task) {
            if method != Method::Ppo && dataset.is_none() {
                let d = record_demos(&args, &cfg, task)?;
                println!(
                    "{task}: {}/{} demos successful ({} train / {} valid) in {:.0} s -> {}",
                    d.successes,
                    d.episodes,
                    d.train,
                    d.valid,
                    d.seconds,
                    d.dataset.display()
                );
                dataset = Some(d.dataset.clone());
                demos.push(d);
            }
            let row = train_and_score(&args, &cfg, task, method, dataset.as_deref(), None)?;
            report(&row);
            rows.push(row);
        }
        for sc in cfg.scarce.iter().filter(|sc| sc.task == task) {
            let Some(data) = dataset.as_deref() else {
                bail!("scarce-demo rows on {task}: the task has no demos");
            };
            keep_first_train_demos(data, sc.demos)?;
            for method in [Method::Bc, Method::BcPpoFixes] {
                let row = train_and_score(&args, &cfg, task, method, Some(data), Some(sc.demos))?;
                report(&row);
                rows.push(row);
            }
        }
    }
    let total = started.elapsed().as_secs_f64();
    let md = markdown(&demos, &rows, &cfg, total);
    let md_path = args.dir.join("table.md");
    std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
    write_json(
        &args.dir.join("table.json"),
        &serde_json::json!({ "demos": demos, "rows": rows, "total_s": total }),
    )?;
    println!("\n{md}\n(written to {})", md_path.display());
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    }
    Ok(())
}

/// Refuses, before anything is written, a `--dir` that holds an earlier
/// table's datasets (unless `--reuse-demos`) or runs.
fn refuse_to_overwrite(args: &TableArgs, cfg: &TableConfig) -> Result<()> {
    for &task in &args.tasks {
        let data = args.dir.join(format!("{}.h5", task.name()));
        if data.exists() && !args.reuse_demos {
            bail!(
                "{} exists: pass --reuse-demos to train on it, or choose another --dir",
                data.display()
            );
        }
        let scarce = cfg
            .scarce
            .iter()
            .filter(|sc| sc.task == task)
            .flat_map(|sc| {
                [
                    (Method::Bc, Some(sc.demos)),
                    (Method::BcPpoFixes, Some(sc.demos)),
                ]
            });
        for (method, n) in Method::of(task)
            .into_iter()
            .map(|m| (m, None))
            .chain(scarce)
        {
            let out = args.dir.join(task.name()).join(run_folder(method, n));
            if out.exists() {
                bail!(
                    "{} exists from an earlier table: remove it or choose another --dir",
                    out.display()
                );
            }
        }
    }
    Ok(())
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    std::fs::write(path, serde_json::to_string_pretty(value)?)
        .with_context(|| format!("writing {}", path.display()))
}

/// Records (or reuses) the task's virtual-operator demos, filters the
/// successes into `mask/success` and splits them into
/// `success_train` / `success_valid`.
fn record_demos(args: &TableArgs, cfg: &TableConfig, task: TaskKind) -> Result<DemoSummary> {
    let path = args.dir.join(format!("{}.h5", task.name()));
    let mut seconds = 0.0;
    let episodes;
    if path.exists() {
        let ds = dexbridge_datasets::Dataset::open(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        episodes = curation::info(&ds)?.episodes;
    } else {
        let t = Instant::now();
        episodes = if task == TaskKind::FrankaLift {
            let run = args.dir.join(task.name()).join(Method::Ppo.folder());
            record_policy_rollouts(cfg, task, &scored_checkpoint(&run)?, &path)?
        } else {
            record_until_successes(args.seed, cfg, task, &path)?
        };
        seconds = t.elapsed().as_secs_f64();
    }
    let mut kept = curation::filter(
        &path,
        "success",
        &curation::FilterSpec {
            success_only: true,
            ..Default::default()
        },
    )
    .with_context(|| format!("filtering {}", path.display()))?;
    anyhow::ensure!(
        kept.len() >= 2,
        "{}: {} successful episodes, too few to split",
        path.display(),
        kept.len()
    );
    if kept.len() > cfg.demos {
        // A policy's rollouts: the first `demos` successes are the demos.
        kept.truncate(cfg.demos);
        curation::write_mask(&path, "success", &kept)
            .with_context(|| format!("writing the success mask of {}", path.display()))?;
    }
    let split = curation::split(&path, cfg.val_ratio, args.seed, Some("success"))
        .with_context(|| format!("splitting {}", path.display()))?;
    Ok(DemoSummary {
        task,
        dataset: path,
        episodes,
        successes: kept.len(),
        train: split.train.len(),
        valid: split.valid.len(),
        seconds,
    })
}

/// Records rollouts of the policy at `checkpoint` into the new dataset
/// `path` (as `eval --out` does): a quarter more episodes than `cfg.demos`,
/// at most `cfg.max_episodes`; returns the episodes recorded.
fn record_policy_rollouts(
    cfg: &TableConfig,
    task: TaskKind,
    checkpoint: &Path,
    path: &Path,
) -> Result<usize> {
    let policy = Policy::load(checkpoint)?;
    let episodes = (cfg.demos + cfg.demos.div_ceil(4)).min(cfg.max_episodes);
    println!(
        "{task}: recording {episodes} rollouts of {} as demos",
        checkpoint.display()
    );
    let rep = evaluate_policy(
        &policy,
        &TaskSpec::new(task),
        episodes,
        cfg.eval_seed.wrapping_add(1),
        0,
        EvalOutput::record(path),
    )
    .with_context(|| format!("recording {}", path.display()))?;
    Ok(rep.success.episodes)
}

/// Writes the filter key [`scarce_key`]`(n)`: the first `n` demos of
/// `success_train` (an error when it has fewer).
fn keep_first_train_demos(path: &Path, n: usize) -> Result<()> {
    let ds = dexbridge_datasets::Dataset::open(path)
        .with_context(|| format!("reading {}", path.display()))?;
    let train = ds
        .mask("success_train")
        .with_context(|| format!("reading success_train of {}", path.display()))?
        .to_vec();
    anyhow::ensure!(
        train.len() >= n,
        "{}: a scarce-demo row wants {n} training demos, success_train has {}",
        path.display(),
        train.len()
    );
    drop(ds);
    curation::write_mask(path, &scarce_key(n), &train[..n])
        .with_context(|| format!("writing {} of {}", scarce_key(n), path.display()))
}

/// The filter key of a scarce-demo row's `n` training demos.
fn scarce_key(n: usize) -> String {
    format!("success_train_{n}")
}

/// The run folder of `method`, with the demo count of a scarce-demo row.
fn run_folder(method: Method, demos: Option<usize>) -> String {
    match demos {
        Some(n) => format!("{}-{n}", method.folder()),
        None => method.folder().to_string(),
    }
}

/// A run's best checkpoint, else its last.
fn scored_checkpoint(run: &Path) -> Result<PathBuf> {
    let checkpoints = run.join("checkpoints");
    [checkpoints.join("best.json"), checkpoints.join("last.json")]
        .into_iter()
        .find(|p| p.is_file())
        .with_context(|| format!("{} holds no checkpoint", checkpoints.display()))
}

/// Records rounds of virtual-operator episodes into `path`, each round as
/// many episodes (split over the noise levels) as successes are still
/// missing, so the dataset ends with exactly `cfg.demos` successes; returns
/// the episodes recorded.
fn record_until_successes(
    seed: u64,
    cfg: &TableConfig,
    task: TaskKind,
    path: &Path,
) -> Result<usize> {
    let (mut episodes, mut successes) = (0, 0);
    for round in 0u64.. {
        if successes >= cfg.demos {
            break;
        }
        let n = (cfg.demos - successes).min(cfg.max_episodes - episodes);
        anyhow::ensure!(
            n > 0,
            "{task}: {successes} of {} demos successful after {episodes} episodes (max_episodes)",
            cfg.demos
        );
        // A seed per round far from the others' (each session adds its part).
        let round_seed = seed.wrapping_add(round.wrapping_mul(1_000_003));
        if task.has_object() {
            let reports =
                record_virtual_operator(task, n, round_seed, &cfg.noise_levels, path, "table")?;
            episodes += reports.iter().map(|(_, r)| r.episodes).sum::<usize>();
            successes += reports.iter().map(|(_, r)| r.successes).sum::<usize>();
        } else {
            // No cube for the operator to reach: the scripted expert, clean.
            let summary = run_expert(&ExpertArgs {
                task,
                episodes: n,
                seed: round_seed,
                threads: 0,
                out: Some(path.to_path_buf()),
                noise: NoiseArgs::default(),
                json: true,
                view: None,
            })?;
            episodes += summary.episodes;
            successes += summary.successes;
        }
        tracing::info!(%task, round, episodes, successes, "recorded demos");
    }
    Ok(episodes)
}

/// Trains one method on the task's demos and scores its best checkpoint.
fn train_and_score(
    args: &TableArgs,
    cfg: &TableConfig,
    task: TaskKind,
    method: Method,
    dataset: Option<&Path>,
    demos: Option<usize>,
) -> Result<TableRow> {
    let task_dir = args.dir.join(task.name());
    let folder = run_folder(method, demos);
    let out = task_dir.join(&folder);
    std::fs::create_dir_all(&task_dir)
        .with_context(|| format!("creating {}", task_dir.display()))?;
    let config_path = task_dir.join(format!("{folder}.json"));
    let train_key = |default: &str| demos.map_or(default.to_string(), scarce_key);
    let franka = task == TaskKind::FrankaLift;
    let (command, config) = match method {
        Method::Bc => {
            let bc = if franka { &cfg.franka_lift_bc } else { &cfg.bc };
            let bc = BcConfig {
                train_key: train_key(&bc.train_key),
                ..bc.clone()
            };
            ("bc", serde_json::to_value(&bc)?)
        }
        Method::BcPpoThesis => {
            let ppo = if franka {
                &cfg.franka_lift_bc_ppo
            } else {
                &cfg.bc_ppo_thesis
            };
            ("bc-ppo", serde_json::to_value(ppo)?)
        }
        Method::BcPpoFixes => {
            let warm = task_dir
                .join(run_folder(Method::Bc, demos))
                .join("checkpoints/best.json");
            anyhow::ensure!(
                warm.is_file(),
                "{}: the fixes start from BC's best checkpoint, which the BC run did not write \
                 (give bc.eval_every > 0)",
                warm.display()
            );
            let (bc, fixes) = if franka {
                (&cfg.franka_lift_bc, &cfg.franka_lift_bc_ppo_fixes)
            } else {
                (&cfg.bc, &cfg.bc_ppo_fixes)
            };
            let fixes = PpoConfig {
                obs_keys: bc.obs_keys.clone(),
                normalize_obs: bc.normalize_obs,
                warm_start: Some(warm.display().to_string()),
                train_key: train_key(&fixes.train_key),
                ..fixes.clone()
            };
            ("bc-ppo", serde_json::to_value(&fixes)?)
        }
        Method::Ppo => {
            let ppo = match task {
                TaskKind::FrankaLift => &cfg.franka_lift_ppo,
                TaskKind::FrankaReachPose => &cfg.franka_reach_ppo,
                _ => &cfg.ppo,
            };
            ("ppo", serde_json::to_value(ppo)?)
        }
        Method::WdGail => {
            let mut gail = cfg.wd_gail.clone();
            gail.generator.obs_keys = GailConfig::for_task(&TaskSpec::new(task))
                .generator
                .obs_keys;
            ("gail", serde_json::to_value(&gail)?)
        }
    };
    write_json(&config_path, &config)?;
    let (out_s, config_s) = (out.display().to_string(), config_path.display().to_string());
    let data_s = dataset.map(|d| d.display().to_string());
    let seed = args.seed.to_string();
    let mut line = vec![
        "train",
        command,
        "--task",
        task.name(),
        "--config",
        &config_s,
        "--out",
        &out_s,
        "--seed",
        &seed,
    ];
    if let (true, Some(d)) = (method != Method::Ppo, &data_s) {
        line.extend(["--dataset", d]);
    }
    println!("{task} {folder}: dexbridge {}", line.join(" "));
    let t = Instant::now();
    // A method that diverges is a result, not a reason to lose the table:
    // its best checkpoint so far is scored and the row says it stopped.
    let stopped = match run_command(&line) {
        Ok(()) => None,
        Err(e) if diverged(&e) => {
            tracing::warn!("{task} {folder}: {e:#}");
            Some(format!("{e:#}"))
        }
        Err(e) => return Err(e),
    };
    let total_s = t.elapsed().as_secs_f64();
    if crate::cli::train::interrupted() {
        bail!(
            "interrupted: {} holds the checkpoint of the run in progress; the table is incomplete",
            out.display()
        );
    }
    let checkpoint = scored_checkpoint(&out)?;
    let policy = Policy::load(&checkpoint)?;
    // The iteration the scored checkpoint was saved at, and when the log
    // evaluated it: ties in success go to the lower held-out loss, so this
    // need not be the first evaluation at the best success.
    let best_iteration = policy.meta.progress.completed;
    let best = evaluation_at(&out.join("log.csv"), best_iteration)?;
    let eval = evaluate_policy(
        &policy,
        &TaskSpec::new(task),
        cfg.eval_episodes,
        cfg.eval_seed,
        0,
        EvalOutput::default(),
    )
    .with_context(|| format!("evaluating {}", checkpoint.display()))?;
    Ok(TableRow {
        task,
        method,
        demos,
        eval,
        best_iteration: best.map(|_| best_iteration),
        converge_s: best.map(|b| b.1),
        total_s,
        checkpoint,
        stopped,
    })
}

/// Whether a training run failed because its losses went non-finite.
fn diverged(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        matches!(
            c.downcast_ref::<TrainError>(),
            Some(TrainError::Diverged(_))
        )
    })
}

/// The table in Markdown, with the thesis' figures beside ours.
fn markdown(demos: &[DemoSummary], rows: &[TableRow], cfg: &TableConfig, total_s: f64) -> String {
    let mut md = String::from(
        "| task | method | success (95% CI) | time to best | total time | failures (never grasped / dropped / not released / timed out / diverged) | thesis (success, conv., total) |\n\
         |---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let s = &r.eval.success;
        let f = &r.eval.failures;
        md.push_str(&format!(
            "| {} | {}{} | {}/{} ({:.1}%, {:.0}-{:.0}%) | {} | {:.0} s | {} / {} / {} / {} / {} | {} |\n",
            r.task,
            r.label(),
            if r.stopped.is_some() { " (diverged)" } else { "" },
            s.successes,
            s.episodes,
            100.0 * s.rate,
            100.0 * s.ci_low,
            100.0 * s.ci_high,
            match (r.converge_s, r.best_iteration) {
                (Some(t), Some(i)) => format!("{t:.0} s (it. {i})"),
                _ => "-".into(),
            },
            r.total_s,
            f.never_grasped,
            f.dropped_in_transport,
            f.not_released,
            f.timed_out,
            f.diverged,
            match r.demos {
                Some(_) => "not run",
                None => r.method.thesis(r.task),
            },
        ));
    }
    md.push('\n');
    for r in rows {
        if let Some(why) = &r.stopped {
            md.push_str(&format!(
                "- {} {} stopped early ({why}); its best checkpoint before that was scored\n",
                r.task,
                r.label()
            ));
        }
    }
    for d in demos {
        let source = if d.task == TaskKind::FrankaLift {
            "rollouts of the PPO row's best policy (`eval --out`)".to_string()
        } else if d.task.has_object() {
            format!(
                "virtual-operator episodes through the bridge (DART noise {:?} rad, in equal parts per round)",
                cfg.noise_levels
            )
        } else {
            "scripted-expert episodes".to_string()
        };
        md.push_str(&format!(
            "- {}: {} successful demos ({} train / {} valid) from {} {source}, recorded in {:.0} s\n",
            d.task, d.successes, d.train, d.valid, d.episodes, d.seconds
        ));
    }
    md.push_str(&format!(
        "- final evaluation: {} episodes at seed {} of each run's best checkpoint; whole table {:.0} s ({:.1} min)\n",
        cfg.eval_episodes,
        cfg.eval_seed,
        total_s,
        total_s / 60.0
    ));
    md
}
