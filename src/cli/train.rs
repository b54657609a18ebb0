//! `dexbridge train bc|ppo|bc-ppo|gail`: reads the config (TOML or JSON, every
//! field optional) and the dataset, applies command-line overrides, runs
//! the trainer with a progress bar, saves a checkpoint on Ctrl-C, and
//! prints a summary (`--json` for scripts).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

use anyhow::Context;
use dexbridge::sim::{TaskKind, TaskSpec};
use dexbridge::train::bc::{train_bc, BcRun};
use dexbridge::train::config::{cpu_obs_keys, load_config, load_config_over, task_obs_keys};
use dexbridge::train::demos::{
    from_expert, load_hdf5, resolve_filter_keys, DemoSet, DemoSource, Demos, FilterKeys,
};
use dexbridge::train::env::SimVecEnv;
use dexbridge::train::gail::{train_gail, ActionColumns, GailConfig, GailRun, GailVariant};
use dexbridge::train::log::LogRow;
use dexbridge::train::ppo::{train_ppo, PpoRun};
use dexbridge::train::{device_from_name, BcConfig, BcLoss, PpoConfig, StopFlag};

/// `dexbridge train` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum TrainCommand {
    /// Behavioural cloning (MSE or MLE) on a curated dataset.
    Bc(BcArgs),
    /// PPO in the simulator (RSL-RL semantics, or the CPU preset).
    Ppo(PpoCmdArgs),
    /// PPO plus lambda_BC x the MLE BC loss on expert pairs.
    BcPpo(BcPpoArgs),
    /// GAIL: PPO on the reward of a discriminator between the policy's and
    /// the demos' state-action pairs (Wasserstein by default: Wd-GAIL).
    Gail(GailArgs),
}

/// Arguments every trainer takes.
#[derive(Debug, clap::Args)]
pub struct CommonArgs {
    /// Task.
    #[arg(long, value_enum)]
    pub task: TaskKind,
    /// Run folder (log.csv, curves.png, checkpoints/).
    #[arg(long)]
    pub out: PathBuf,
    /// Hyper-parameters (TOML if it ends in .toml, else JSON); missing fields take the defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Continue from RUN/checkpoints/last.
    #[arg(long)]
    pub resume: bool,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Device: cpu, or cuda[:N] with the `cuda` feature.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Simulator threads (0 = one per core).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// `dexbridge train bc`.
#[derive(Debug, clap::Args)]
pub struct BcArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// Curated dataset (HDF5).
    #[arg(long, required_unless_present = "expert_episodes")]
    dataset: Option<PathBuf>,
    /// Instead of a dataset: record this many scripted-expert episodes in
    /// memory (the last 20% of them for validation).
    #[arg(long, conflicts_with = "dataset")]
    expert_episodes: Option<usize>,
    /// Epochs.
    #[arg(long)]
    epochs: Option<usize>,
    /// Loss.
    #[arg(long, value_enum)]
    loss: Option<BcLoss>,
    /// Filter key of the training demos.
    #[arg(long)]
    train_key: Option<String>,
    /// Filter key of the validation demos ("" for none).
    #[arg(long)]
    valid_key: Option<String>,
    /// Evaluate success every K epochs (0 = never).
    #[arg(long)]
    eval_every: Option<usize>,
    /// Episodes per success evaluation.
    #[arg(long)]
    eval_episodes: Option<usize>,
    /// Actions predicted per step (action chunking with temporal
    /// ensembling; 1 = one action per step).
    #[arg(long)]
    chunk: Option<usize>,
}

/// `dexbridge train ppo`.
#[derive(Debug, clap::Args)]
pub struct PpoArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// Iterations.
    #[arg(long)]
    iterations: Option<usize>,
    /// Parallel environments.
    #[arg(long)]
    num_envs: Option<usize>,
    /// Evaluate success every K iterations (0 = never).
    #[arg(long)]
    eval_every: Option<usize>,
}

/// `dexbridge train ppo`.
#[derive(Debug, clap::Args)]
pub struct PpoCmdArgs {
    #[command(flatten)]
    ppo: PpoArgs,
    /// Hyper-parameter preset under the config file and flags: `rsl-rl`
    /// (the thesis' GPU settings) or `cpu` (fewer environments, more
    /// samples per update, actions that step from the previous target; see
    /// `PpoConfig::cpu`; on the UR5 tasks it observes BC's keys).
    #[arg(long, value_enum, default_value_t = PpoPreset::RslRl)]
    preset: PpoPreset,
}

/// The presets of `train ppo`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PpoPreset {
    /// RSL-RL's defaults (section 3.2.4).
    RslRl,
    /// `PpoConfig::cpu`.
    Cpu,
}

/// `dexbridge train bc-ppo`.
#[derive(Debug, clap::Args)]
pub struct BcPpoArgs {
    #[command(flatten)]
    ppo: PpoArgs,
    /// Curated dataset (HDF5) of expert demos.
    #[arg(long, required_unless_present = "expert_episodes")]
    dataset: Option<PathBuf>,
    /// Instead of a dataset: record this many scripted-expert episodes in memory.
    #[arg(long, conflicts_with = "dataset")]
    expert_episodes: Option<usize>,
    /// lambda_BC.
    #[arg(long)]
    bc_coef: Option<f64>,
    /// Warm start the actor from a BC checkpoint.
    #[arg(long)]
    warm_start: Option<PathBuf>,
    /// Filter key of the expert demos.
    #[arg(long)]
    train_key: Option<String>,
}

/// `dexbridge train gail`.
#[derive(Debug, clap::Args)]
pub struct GailArgs {
    #[command(flatten)]
    ppo: PpoArgs,
    /// Curated dataset (HDF5) of expert demos of the task.
    #[arg(long)]
    dataset: PathBuf,
    /// Adversarial objective (default wasserstein).
    #[arg(long, value_enum)]
    variant: Option<GailVariant>,
    /// Filter key of the expert demos.
    #[arg(long)]
    train_key: Option<String>,
}

/// The process's Ctrl-C flag, its handler installed on first use: every
/// training run of the process (one, or several under `demo` and `bench
/// table`) watches the same flag, so one Ctrl-C saves the run in progress
/// and the chain stops after it.
pub fn stop_flag() -> StopFlag {
    static FLAG: OnceLock<StopFlag> = OnceLock::new();
    FLAG.get_or_init(|| {
        let flag: StopFlag = Arc::new(AtomicBool::new(false));
        let f = flag.clone();
        if let Err(e) = ctrlc::set_handler(move || {
            if f.swap(true, Ordering::Relaxed) {
                // A second Ctrl-C: give up at once.
                std::process::exit(130);
            }
            eprintln!("\ninterrupted: saving a checkpoint (Ctrl-C again to quit now)");
        }) {
            tracing::warn!("no Ctrl-C handler: {e}");
        }
        flag
    })
    .clone()
}

/// Whether Ctrl-C was pressed during a training run of this process.
pub fn interrupted() -> bool {
    stop_flag().load(Ordering::Relaxed)
}

fn write_config<T: serde::Serialize>(out: &std::path::Path, cfg: &T) -> anyhow::Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let p = out.join("config.json");
    std::fs::write(&p, serde_json::to_string_pretty(cfg)?)
        .with_context(|| format!("writing {}", p.display()))
}

fn bar_callback(bar: &indicatif::ProgressBar) -> impl FnMut(&LogRow, usize) + '_ {
    move |row: &LogRow, total: usize| {
        bar.set_length(total as u64);
        bar.set_position(row.iteration as u64);
        let mut msg = Vec::new();
        if let Some(l) = row.train_loss {
            msg.push(format!("loss {l:.4}"));
        }
        if let Some(l) = row.valid_loss {
            msg.push(format!("valid {l:.4}"));
        }
        if let Some(r) = row.mean_return {
            msg.push(format!("return {r:.2}"));
        }
        if let Some(s) = row.eval_success.or(row.success) {
            msg.push(format!("success {:.0}%", 100.0 * s));
        }
        bar.set_message(msg.join(", "));
    }
}

/// The command-line flags that select filter keys `train` and `valid`
/// (empty = none asked for).
fn key_flags(train: &str, valid: &str) -> String {
    if valid.is_empty() {
        format!("--train-key {train}")
    } else {
        format!("--train-key {train} --valid-key {valid}")
    }
}

/// Checks the filter keys `train_key` / `valid_key` (empty = none) against
/// those of `dataset` before loading it: when the defaults are missing and
/// the dataset has exactly one `KEY_train`/`KEY_valid` pair, they become
/// that pair (with a warning saying so); when a key is missing and the
/// dataset has pairs, the error names the flags that select each.
fn resolve_keys(
    dataset: &std::path::Path,
    train_key: &mut String,
    valid_key: &mut String,
) -> anyhow::Result<()> {
    let ds = dexbridge_datasets::Dataset::open(dataset)
        .with_context(|| format!("opening {}", dataset.display()))?;
    let have: Vec<String> = ds.masks().keys().cloned().collect();
    match resolve_filter_keys(&have, train_key, valid_key) {
        FilterKeys::AsAsked => {}
        FilterKeys::Only { train, valid } => {
            tracing::warn!(
                "{}: no filter key mask/{train_key}; using its only split ({})",
                dataset.display(),
                key_flags(&train, &valid)
            );
            *train_key = train;
            *valid_key = valid;
        }
        FilterKeys::Choose { missing, pairs } => {
            let ask_valid = !valid_key.is_empty();
            let choices: Vec<String> = pairs
                .iter()
                .map(|(t, v)| key_flags(t, if ask_valid { v } else { "" }))
                .collect();
            anyhow::bail!(
                "{}: no filter key mask/{missing} (have: {}); pass {}",
                dataset.display(),
                have.join(", "),
                choices.join(", or ")
            );
        }
    }
    Ok(())
}

/// Scripted-expert demos in memory: episodes 0..n, the last 20% for validation.
fn expert_demos(task: TaskKind, keys: &[String], n: usize, seed: u64) -> anyhow::Result<Demos> {
    anyhow::ensure!(n >= 1, "--expert-episodes must be at least 1");
    let spec = TaskSpec::new(task);
    let all = from_expert(&spec, keys, n, seed).context("recording expert demos")?;
    let n_valid = if n >= 5 { n / 5 } else { 0 };
    let mut train = DemoSet::new(all.obs_dim, all.act_dim);
    let mut valid = DemoSet::new(all.obs_dim, all.act_dim);
    let mut off = 0;
    for (i, (name, len)) in all.episodes.iter().zip(&all.episode_len).enumerate() {
        let set = if i < n - n_valid {
            &mut train
        } else {
            &mut valid
        };
        set.push_episode(
            name,
            &all.obs[off * all.obs_dim..(off + len) * all.obs_dim],
            &all.actions[off * all.act_dim..(off + len) * all.act_dim],
        )?;
        off += len;
    }
    let source = DemoSource {
        dataset: format!("scripted expert, {n} episodes, seed {seed}"),
        train_key: "train".into(),
        valid_key: if n_valid > 0 {
            "valid".into()
        } else {
            String::new()
        },
        task: task.name().into(),
        train_episodes: n - n_valid,
        valid_episodes: n_valid,
    };
    Ok(Demos {
        train,
        valid,
        source,
        action_limits: None,
    })
}

fn run_bc(a: BcArgs) -> anyhow::Result<()> {
    let c = &a.common;
    let mut cfg: BcConfig = match &c.config {
        Some(p) => load_config(p).with_context(|| format!("reading config {}", p.display()))?,
        None => BcConfig::default(),
    };
    if let Some(v) = a.epochs {
        cfg.epochs = v;
    }
    if let Some(v) = a.loss {
        cfg.loss = v;
    }
    if let Some(v) = &a.train_key {
        cfg.train_key = v.clone();
    }
    if let Some(v) = &a.valid_key {
        cfg.valid_key = v.clone();
    }
    if let Some(v) = a.eval_every {
        cfg.eval_every = v;
    }
    if let Some(v) = a.eval_episodes {
        cfg.eval_episodes = v;
    }
    if let Some(v) = a.chunk {
        cfg.chunk = v;
    }
    if let Some(v) = c.threads {
        cfg.threads = v;
    }
    cfg.validate()?;
    if let Some(d) = &a.dataset {
        resolve_keys(d, &mut cfg.train_key, &mut cfg.valid_key)?;
    }
    let demos = match (&a.dataset, a.expert_episodes) {
        (Some(d), _) => load_hdf5(
            d,
            &cfg.obs_keys,
            &cfg.train_key,
            &cfg.valid_key,
            cfg.idle_below,
        )
        .with_context(|| format!("loading demos from {}", d.display()))?,
        (None, Some(n)) => expert_demos(c.task, &cfg.obs_keys, n, c.seed)?,
        (None, None) => anyhow::bail!("give --dataset or --expert-episodes"),
    };
    if demos.source.task != c.task.name() && !demos.source.task.is_empty() {
        tracing::warn!(
            "dataset task {:?} differs from --task {}",
            demos.source.task,
            c.task
        );
    }
    write_config(&c.out, &cfg)?;
    let bar = super::progress_bar(cfg.epochs as u64, "epochs", c.json);
    let mut cb = bar_callback(&bar);
    let summary = train_bc(
        BcRun {
            cfg,
            spec: TaskSpec::new(c.task),
            demos,
            out: c.out.clone(),
            seed: c.seed,
            resume: c.resume,
            device: device_from_name(&c.device)?,
            stop: Some(stop_flag()),
        },
        &mut cb,
    )
    .context("BC training")?;
    bar.finish_and_clear();
    if c.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "BC: {} epochs, train loss {:.4} -> {:.4}{}{}; best {}, last {}{}",
            summary.epochs,
            summary.first_train_loss,
            summary.final_train_loss,
            summary
                .final_valid_loss
                .map(|v| format!(", valid {v:.4}"))
                .unwrap_or_default(),
            summary
                .best_success
                .map(|(s, e)| format!(", best success {:.0}% at epoch {e}", 100.0 * s))
                .unwrap_or_default(),
            summary.best_checkpoint.display(),
            summary.last_checkpoint.display(),
            if summary.interrupted {
                " (interrupted)"
            } else {
                ""
            }
        );
    }
    Ok(())
}

fn ppo_config(a: &PpoArgs, base: PpoConfig) -> anyhow::Result<PpoConfig> {
    let c = &a.common;
    let mut cfg = match &c.config {
        Some(p) => {
            load_config_over(p, base).with_context(|| format!("reading config {}", p.display()))?
        }
        None => base,
    };
    if let Some(v) = a.iterations {
        cfg.iterations = v;
    }
    if let Some(v) = a.num_envs {
        cfg.num_envs = v;
    }
    if let Some(v) = a.eval_every {
        cfg.eval_every = v;
    }
    if let Some(v) = c.threads {
        cfg.threads = v;
    }
    Ok(cfg)
}

fn run_ppo_common(
    a: &PpoArgs,
    cfg: PpoConfig,
    demos: Option<(
        dexbridge::train::demos::DemoSet,
        dexbridge::train::demos::DemoSource,
    )>,
) -> anyhow::Result<()> {
    let c = &a.common;
    cfg.validate()?;
    write_config(&c.out, &cfg)?;
    let mut spec = TaskSpec::new(c.task);
    if let Some(steps) = cfg.penalty_ramp_steps {
        spec.penalty_ramp_steps = steps;
    }
    let env = SimVecEnv::new(&spec, cfg.num_envs, &cfg.obs_keys, c.seed, cfg.threads)
        .context("starting the simulator")?
        .centred(cfg.action_centre)
        .with_arm(cfg.arm_action)
        .context("choosing the arm's actions")?
        .with_split_rewards(cfg.split_advantages)
        .context("splitting the reward")?;
    let action = env.action_spec();
    let bar = super::progress_bar(cfg.iterations as u64, "iterations", c.json);
    let mut cb = bar_callback(&bar);
    let summary = train_ppo(
        PpoRun {
            cfg,
            env,
            spec: Some(spec),
            action,
            demos,
            out: c.out.clone(),
            seed: c.seed,
            resume: c.resume,
            device: device_from_name(&c.device)?,
            stop: Some(stop_flag()),
        },
        &mut cb,
    )
    .context("PPO training")?;
    bar.finish_and_clear();
    if c.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        let last_ret = summary.mean_returns.iter().rev().find_map(|r| *r);
        println!(
            "PPO: {} iterations, {:.0} env steps/s (rollouts {:.0}, updates {:.0} samples/s){}{}{}; \
             last checkpoint {}{}",
            summary.iterations,
            summary.steps_per_s,
            summary.rollout_steps_per_s,
            summary.update_samples_per_s,
            last_ret
                .map(|r| format!(", last mean return {r:.2}"))
                .unwrap_or_default(),
            match summary.diverged_episodes {
                0 => String::new(),
                n => format!(", {n} episodes ended with the physics diverged"),
            },
            summary
                .best_success
                .map(|(s, i)| format!(", best success {:.0}% at iteration {i}", 100.0 * s))
                .unwrap_or_default(),
            summary.last_checkpoint.display(),
            if summary.interrupted {
                " (interrupted)"
            } else {
                ""
            }
        );
    }
    Ok(())
}

fn run_bc_ppo(a: BcPpoArgs) -> anyhow::Result<()> {
    let mut cfg = ppo_config(&a.ppo, PpoConfig::bc_ppo())?;
    if let Some(v) = a.bc_coef {
        cfg.bc_coef = v;
    }
    if let Some(v) = &a.warm_start {
        cfg.warm_start = Some(v.display().to_string());
    }
    if let Some(v) = &a.train_key {
        cfg.train_key = v.clone();
    }
    if let Some(d) = &a.dataset {
        resolve_keys(d, &mut cfg.train_key, &mut String::new())?;
    }
    let task = a.ppo.common.task;
    let mut demos = match (&a.dataset, a.expert_episodes) {
        (Some(d), _) => load_hdf5(d, &cfg.obs_keys, &cfg.train_key, "", 0.0)
            .with_context(|| format!("loading demos from {}", d.display()))?,
        (None, Some(n)) => expert_demos(task, &cfg.obs_keys, n, a.ppo.common.seed)?,
        (None, None) => anyhow::bail!("give --dataset or --expert-episodes"),
    };
    let (_, limits) =
        dexbridge::train::bc::task_dims(&TaskSpec::new(a.ppo.common.task), &cfg.obs_keys)?;
    demos.renormalise(&limits)?;
    run_ppo_common(&a.ppo, cfg, Some((demos.train, demos.source)))
}

fn run_gail(a: GailArgs) -> anyhow::Result<()> {
    let c = &a.ppo.common;
    let spec = TaskSpec::new(c.task);
    let base = GailConfig::for_task(&spec);
    let mut cfg = match &c.config {
        Some(p) => {
            load_config_over(p, base).with_context(|| format!("reading config {}", p.display()))?
        }
        None => base,
    };
    let g = &mut cfg.generator;
    if let Some(v) = a.ppo.iterations {
        g.iterations = v;
    }
    if let Some(v) = a.ppo.num_envs {
        g.num_envs = v;
    }
    if let Some(v) = a.ppo.eval_every {
        g.eval_every = v;
    }
    if let Some(v) = c.threads {
        g.threads = v;
    }
    if let Some(v) = a.variant {
        cfg.variant = v;
    }
    if let Some(v) = &a.train_key {
        cfg.train_key = v.clone();
    }
    cfg.validate()?;
    resolve_keys(&a.dataset, &mut cfg.train_key, &mut String::new())?;
    let keys = cfg.generator.obs_keys.clone();
    let mut demos = load_hdf5(&a.dataset, &keys, &cfg.train_key, "", 0.0)
        .with_context(|| format!("loading demos from {}", a.dataset.display()))?;
    anyhow::ensure!(
        demos.source.task == c.task.name(),
        "{}: its demos are of task {:?}, not {} (record them with `dexbridge expert --task {} --out DATA.h5`)",
        a.dataset.display(),
        demos.source.task,
        c.task,
        c.task
    );
    let (_, limits) = dexbridge::train::bc::task_dims(&spec, &keys)?;
    demos
        .renormalise(&limits)
        .with_context(|| format!("loading demos from {}", a.dataset.display()))?;
    write_config(&c.out, &cfg)?;
    let g = &cfg.generator;
    let env = SimVecEnv::new(&spec, g.num_envs, &keys, c.seed, g.threads)
        .context("starting the simulator")?;
    let action = env.action_spec();
    let columns = ActionColumns::for_task(&spec, env.limits());
    let bar = super::progress_bar(g.iterations as u64, "iterations", c.json);
    let mut cb = bar_callback(&bar);
    let summary = train_gail(
        GailRun {
            cfg,
            env,
            spec: Some(spec),
            action,
            columns,
            demos: (demos.train, demos.source),
            out: c.out.clone(),
            seed: c.seed,
            resume: c.resume,
            device: device_from_name(&c.device)?,
            stop: Some(stop_flag()),
        },
        &mut cb,
    )
    .context("GAIL training")?;
    bar.finish_and_clear();
    if c.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "GAIL ({:?}): {} iterations, {:.0} env steps/s{}{}; last checkpoint {}{}",
            summary.variant,
            summary.iterations,
            summary.steps_per_s,
            summary
                .last_disc
                .map(|d| format!(
                    ", last discriminator accuracy {:.0}%, E_E[D] - E_pi[D] {:.3}",
                    100.0 * d.accuracy,
                    d.wasserstein
                ))
                .unwrap_or_default(),
            summary
                .best_success
                .map(|(s, i)| format!(", best success {:.0}% at iteration {i}", 100.0 * s))
                .unwrap_or_default(),
            summary.last_checkpoint.display(),
            if summary.interrupted {
                " (interrupted)"
            } else {
                ""
            }
        );
    }
    Ok(())
}

/// Runs a `dexbridge train` subcommand.
pub fn run(cmd: TrainCommand) -> anyhow::Result<()> {
    match cmd {
        TrainCommand::Bc(a) => run_bc(a),
        TrainCommand::Ppo(a) => {
            let task = a.ppo.common.task;
            let base = match a.preset {
                PpoPreset::RslRl => PpoConfig {
                    obs_keys: task_obs_keys(task),
                    ..PpoConfig::default()
                },
                PpoPreset::Cpu => PpoConfig {
                    obs_keys: cpu_obs_keys(task),
                    ..PpoConfig::cpu()
                },
            };
            let cfg = ppo_config(&a.ppo, base)?;
            run_ppo_common(&a.ppo, cfg, None)
        }
        TrainCommand::BcPpo(a) => run_bc_ppo(a),
        TrainCommand::Gail(a) => run_gail(a),
    }
}
