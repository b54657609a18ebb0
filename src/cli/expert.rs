//! `dexbridge expert`: runs the scripted expert for N seeded episodes, in
//! parallel, and prints the success rate the simulator measured.

use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::Context;
use dexbridge::expert::{episode_seed, run_episode, EpisodeOutcome};
use dexbridge::metrics::SuccessRate;
use dexbridge::sim::{Env, TaskKind, TaskSpec, URDF};
use rayon::prelude::*;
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
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// What `dexbridge expert --json` prints.
#[derive(Debug, Serialize)]
struct Summary {
    task: TaskKind,
    episodes: usize,
    successes: usize,
    success_rate: f64,
    ci95: [f64; 2],
    mean_steps: f64,
    seconds: f64,
    outcomes: Vec<EpisodeOutcome>,
}

/// Runs `dexbridge expert`.
pub fn run(args: ExpertArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.episodes > 0, "--episodes must be at least 1");
    let spec = TaskSpec::new(args.task);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads)
        .build()
        .context("starting worker threads")?;
    let bar = super::progress_bar(args.episodes as u64, "episodes", args.json);
    let done = AtomicUsize::new(0);
    let start = std::time::Instant::now();
    let outcomes: Vec<EpisodeOutcome> = pool.install(|| {
        (0..args.episodes)
            .into_par_iter()
            .map_init(
                || Env::new(spec.clone(), URDF),
                |env, i| {
                    let env = env.as_mut().map_err(|e| anyhow::anyhow!("{e}"))?;
                    let out = run_episode(env, episode_seed(args.seed, i), |_, _| {})
                        .with_context(|| format!("episode {i}"))?;
                    let ok = done.fetch_add(usize::from(out.success), Ordering::Relaxed)
                        + usize::from(out.success);
                    bar.inc(1);
                    bar.set_message(format!("{ok} successes"));
                    Ok(out)
                },
            )
            .collect::<anyhow::Result<Vec<_>>>()
    })?;
    bar.finish_and_clear();
    let rate = SuccessRate::new(outcomes.iter().filter(|o| o.success).count(), outcomes.len());
    let summary = Summary {
        task: args.task,
        episodes: rate.episodes,
        successes: rate.successes,
        success_rate: rate.rate,
        ci95: [rate.ci_low, rate.ci_high],
        mean_steps: outcomes.iter().map(|o| o.steps as f64).sum::<f64>() / outcomes.len() as f64,
        seconds: start.elapsed().as_secs_f64(),
        outcomes,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "expert on {}: success {} in {:.1} s (mean {:.0} steps)",
            args.task, rate, summary.seconds, summary.mean_steps
        );
    }
    Ok(())
}
