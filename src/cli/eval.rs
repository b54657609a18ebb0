//! `dexbridge eval CHECKPOINT --task T --episodes N --seed S [--json]
//! [--out ROLLOUTS.h5] [--view [HOST:]PORT]`: success rate with its 95% Wilson interval, mean
//! episode length and the failure modes of a trained policy in the
//! simulator; optionally its rollouts recorded for `dataset info/tui`.

use std::path::PathBuf;

use anyhow::Context;
use dexbridge::sim::watch::EpisodeWatch;
use dexbridge::sim::{TaskKind, TaskSpec};
use dexbridge::teleop::stages::view::{EpisodeView, ViewAddr, DEFAULT_VIEW};
use dexbridge::train::eval::{evaluate_policy, EvalOutput};
use dexbridge::train::policy::Policy;

/// `dexbridge eval` arguments.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Checkpoint: NAME.safetensors, NAME.json, or a run folder (its best, else last).
    pub checkpoint: PathBuf,
    /// Task.
    #[arg(long, value_enum)]
    pub task: TaskKind,
    /// Episodes.
    #[arg(long, default_value_t = 30)]
    pub episodes: usize,
    /// Seed; episode i uses a seed derived from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Simulator threads (0 = one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Record the rollouts into this new dataset (source `policy`, failed
    /// episodes tagged `failure:MODE`); an existing file is refused.
    #[arg(long, value_name = "ROLLOUTS.h5")]
    pub out: Option<PathBuf>,
    /// Show the episodes in the live 3D view at [HOST:]PORT (127.0.0.1:8765
    /// when no address is given; Foxglove app: Open connection → Foxglove
    /// WebSocket). The view follows one episode at a time, at real time.
    #[arg(long, value_name = "[HOST:]PORT", num_args = 0..=1, default_missing_value = DEFAULT_VIEW)]
    pub view: Option<String>,
}

/// Runs `dexbridge eval`.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.episodes > 0, "--episodes must be at least 1");
    let policy = Policy::load(&args.checkpoint)
        .with_context(|| format!("loading checkpoint {}", args.checkpoint.display()))?;
    if policy.meta.task != args.task.name() {
        tracing::warn!(
            "{} was trained on {}, evaluating it on {}",
            args.checkpoint.display(),
            policy.meta.task,
            args.task
        );
    }
    let spec = TaskSpec::new(args.task);
    let mut view = match ViewAddr::optional(args.view.as_deref()).map_err(anyhow::Error::msg)? {
        Some(addr) => Some(EpisodeView::start(&addr, &spec)?),
        None => None,
    };
    let spinner = super::progress_bar(0, "episodes", args.json);
    spinner.set_message(format!("evaluating {} episodes", args.episodes));
    let rep = evaluate_policy(
        &policy,
        &spec,
        args.episodes,
        args.seed,
        args.threads,
        EvalOutput {
            record: args.out.as_deref(),
            watch: view.as_mut().map(|v| v as &mut dyn EpisodeWatch),
        },
    )
    .with_context(|| format!("evaluating on {}", args.task))?;
    spinner.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        let f = &rep.failures;
        println!(
            "{} ({}) on {}: success {}, mean length {:.0} steps, {:.1} s",
            args.checkpoint.display(),
            policy.meta.algorithm,
            args.task,
            rep.success,
            rep.mean_length,
            rep.seconds
        );
        println!(
            "failures: never grasped {} (never touched {}), dropped in transport {}, not released {}, timed out {}, diverged {}",
            f.never_grasped, f.never_touched, f.dropped_in_transport, f.not_released, f.timed_out, f.diverged
        );
        if let Some([pos, rot, pinch]) = rep.mean_reach_error() {
            println!(
                "at the end (mean): flange {:.1} cm and {:.2} rad from the target, thumb-index tips {:.1} mm apart",
                pos * 100.0,
                rot,
                pinch * 1000.0
            );
        }
        if let Some(out) = &args.out {
            println!(
                "rollouts in {} (inspect with: dexbridge dataset tui {})",
                out.display(),
                out.display()
            );
        }
    }
    Ok(())
}
