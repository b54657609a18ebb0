//! `dexbridge expert`: runs the scripted expert for N seeded episodes, in
//! parallel, and prints the success rate the simulator measured.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use anyhow::Context;
use dexbridge::expert::{episode_seed, run_episode_with, ActionNoise, EpisodeOutcome};
use dexbridge::metrics::SuccessRate;
use dexbridge::record::{env_args, EpisodeCollector};
use dexbridge::sim::watch::EpisodeWatch;
use dexbridge::sim::{par_episodes, Env, FailureMode, TaskKind, TaskSpec};
use dexbridge::teleop::stages::view::{EpisodeView, ViewAddr, DEFAULT_VIEW};
use dexbridge_datasets::{Recorder, Source};
use serde::Serialize;

/// `dexbridge expert` arguments.
#[derive(Debug, clap::Args)]
pub struct ExpertArgs {
    /// Task to run.
    #[arg(long, value_enum)]
    pub task: TaskKind,
    /// Number of episodes.
    #[arg(long, default_value_t = 30)]
    pub episodes: usize,
    /// Seed of the run; episode i uses a seed derived from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Worker threads (0 = one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Record every episode (with its success label) into this HDF5 dataset;
    /// an existing dataset of the same task is appended to.
    #[arg(long, value_name = "DATA.h5")]
    pub out: Option<PathBuf>,
    /// DART noise injection into the executed actions.
    #[command(flatten)]
    pub noise: NoiseArgs,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// Show the episodes in the live 3D view at [HOST:]PORT (127.0.0.1:8765
    /// when no address is given; Foxglove app: Open connection → Foxglove
    /// WebSocket). The episodes then run one at a time, at real time.
    #[arg(long, value_name = "[HOST:]PORT", num_args = 0..=1, default_missing_value = DEFAULT_VIEW)]
    pub view: Option<String>,
}

/// DART noise injection flags, shared by `expert` and `teleop`: the
/// simulator executes the commanded joint targets plus noise while the
/// clean command is recorded as the label.
#[derive(Debug, Clone, clap::Args)]
pub struct NoiseArgs {
    /// Standard deviation (rad) of the noise added to the executed arm joint
    /// targets; recorded episodes are tagged with it. 0 = none.
    #[arg(long, value_name = "SIGMA", default_value_t = 0.0)]
    pub action_noise: f32,
    /// Standard deviation of the hand joint noise (rad; default half of
    /// `--action-noise`).
    #[arg(long, value_name = "SIGMA")]
    pub hand_noise: Option<f32>,
    /// Correlation time of the injected noise in control steps (1 = white).
    #[arg(long, value_name = "STEPS", default_value_t = DEFAULT_NOISE_STEPS)]
    pub noise_steps: f32,
}

/// Default correlation time of the injected noise (control steps).
const DEFAULT_NOISE_STEPS: f32 = 20.0;

impl NoiseArgs {
    /// The injected noise these arguments ask for, checked.
    pub fn noise(&self) -> anyhow::Result<ActionNoise> {
        let noise = ActionNoise {
            arm_sigma: self.action_noise,
            hand_sigma: self.hand_noise.unwrap_or(self.action_noise / 2.0),
            correlation_steps: self.noise_steps,
        };
        noise.validate().map_err(anyhow::Error::msg)?;
        Ok(noise)
    }
}

impl Default for NoiseArgs {
    fn default() -> Self {
        NoiseArgs {
            action_noise: 0.0,
            hand_noise: None,
            noise_steps: DEFAULT_NOISE_STEPS,
        }
    }
}

/// What `dexbridge expert --json` prints.
#[derive(Debug, Serialize)]
pub struct Summary {
    /// Task run.
    pub task: TaskKind,
    /// Episodes run.
    pub episodes: usize,
    /// Successful episodes (the simulator's verdict).
    pub successes: usize,
    /// `successes / episodes`.
    pub success_rate: f64,
    /// 95% Wilson interval of the success rate, `[low, high]` (the name
    /// `teleop --json` and `eval --json` use).
    pub success_ci95: [f64; 2],
    /// Deprecated: the same interval as `success_ci95`; still written in
    /// this release, removed in the next.
    pub ci95: [f64; 2],
    /// Noise injected into the executed actions (all zero: none).
    pub action_noise: ActionNoise,
    /// Mean episode length in steps.
    pub mean_steps: f64,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// Per-episode outcomes.
    pub outcomes: Vec<EpisodeOutcome>,
}

/// Runs `dexbridge expert`.
pub fn run(args: ExpertArgs) -> anyhow::Result<()> {
    let summary = run_expert(&args)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        let rate = SuccessRate::new(summary.successes, summary.episodes);
        let diverged = summary.outcomes.iter().filter(|o| o.diverged).count();
        println!(
            "expert on {}: success {} in {:.1} s (mean {:.0} steps){}",
            args.task,
            rate,
            summary.seconds,
            summary.mean_steps,
            match diverged {
                0 => String::new(),
                n => format!(
                    "; the physics diverged in {n} episodes (failures, tagged failure:diverged)"
                ),
            }
        );
        if let Some(path) = &args.out {
            println!("recorded into {}", path.display());
        }
    }
    Ok(())
}

/// Runs the expert episodes of `args` (recording them with `--out`).
pub fn run_expert(args: &ExpertArgs) -> anyhow::Result<Summary> {
    anyhow::ensure!(args.episodes > 0, "--episodes must be at least 1");
    let noise = args.noise.noise()?;
    anyhow::ensure!(
        args.task.on_ur5(),
        "the scripted expert drives the UR5 + Adapt Hand; {} runs on the {} (its demos come \
         from a trained policy: `dexbridge eval CHECKPOINT --task {} --out DATA.h5`)",
        args.task,
        args.task.robot().name,
        args.task
    );
    let spec = TaskSpec::new(args.task);
    let view = match ViewAddr::optional(args.view.as_deref()).map_err(anyhow::Error::msg)? {
        Some(addr) => Some(Mutex::new(EpisodeView::start(&addr, &spec)?)),
        None => None,
    };
    // One thread while viewing: the view shows the episodes in turn.
    let threads = if view.is_some() { 1 } else { args.threads };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("starting worker threads")?;
    let bar = super::progress_bar(args.episodes as u64, "episodes", args.json);
    let done = AtomicUsize::new(0);
    let start = std::time::Instant::now();
    let mut recorder = match &args.out {
        Some(path) => {
            let probe = Env::new(spec.clone())?;
            Some(
                Recorder::open_or_create(path, env_args(&probe))
                    .with_context(|| format!("opening {} for recording", path.display()))?,
            )
        }
        None => None,
    };
    let record = recorder.is_some();
    // Episodes run in parallel in chunks and are written in episode order, so
    // a dataset is the same whatever the thread count.
    let chunk = 4 * pool.current_num_threads().max(1);
    let mut outcomes: Vec<EpisodeOutcome> = Vec::with_capacity(args.episodes);
    for first in (0..args.episodes).step_by(chunk) {
        let last = (first + chunk).min(args.episodes);
        let results: Vec<(EpisodeOutcome, Option<dexbridge_datasets::Episode>)> =
            par_episodes(&pool, &spec, first..last, |env, i| {
                let seed = episode_seed(args.seed, i);
                let mut collector = EpisodeCollector::new();
                let mut watch = view.as_ref().and_then(|v| v.lock().ok());
                let out = run_episode_with(env, seed, &noise, |obs, state, step, label| {
                    if record {
                        collector.push_labelled(obs, state, step, label);
                    }
                    if let Some(w) = watch.as_deref_mut() {
                        if step.info.step == 1 {
                            w.reset(i, seed, obs, state);
                        }
                        w.step(i, seed, obs, state, step);
                    }
                })
                .with_context(|| format!("episode {i}"))?;
                if !noise.is_zero() {
                    collector.tag(noise.tag());
                }
                if out.diverged {
                    collector.tag(FailureMode::Diverged.tag());
                }
                let ok = done.fetch_add(usize::from(out.success), Ordering::Relaxed)
                    + usize::from(out.success);
                bar.inc(1);
                bar.set_message(format!("{ok} successes"));
                let ep = record
                    .then(|| collector.finish(out.success, Source::Synthetic, seed, ""))
                    .flatten();
                Ok::<_, anyhow::Error>((out, ep))
            })?;
        for (out, ep) in results {
            if let (Some(rec), Some(ep)) = (recorder.as_mut(), ep) {
                rec.append(&ep).context("recording an episode")?;
            }
            outcomes.push(out);
        }
    }
    bar.finish_and_clear();
    let rate = SuccessRate::new(
        outcomes.iter().filter(|o| o.success).count(),
        outcomes.len(),
    );
    let summary = Summary {
        task: args.task,
        episodes: rate.episodes,
        successes: rate.successes,
        success_rate: rate.rate,
        success_ci95: [rate.ci_low, rate.ci_high],
        ci95: [rate.ci_low, rate.ci_high],
        action_noise: noise,
        mean_steps: outcomes.iter().map(|o| o.steps as f64).sum::<f64>() / outcomes.len() as f64,
        seconds: start.elapsed().as_secs_f64(),
        outcomes,
    };
    if let Some(path) = &args.out {
        tracing::info!(
            "recorded {} episodes into {}",
            summary.episodes,
            path.display()
        );
    }
    Ok(summary)
}
