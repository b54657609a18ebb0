//! `dexbridge demo`: the main job on embedded defaults, end to end: scripted
//! expert episodes on both tasks recorded into HDF5 with success labels,
//! filtered to the successes and split trajectory-wise, with a summary of
//! where everything landed.

use std::path::PathBuf;

use anyhow::Context;
use dexbridge::sim::TaskKind;
use dexbridge_datasets::{curation, Dataset};

use super::expert::{run_expert, ExpertArgs};

/// `dexbridge demo` arguments.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Folder for the datasets (created; existing datasets there are appended to).
    #[arg(long, default_value = "build/demo")]
    pub dir: PathBuf,
    /// Episodes per task.
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Seed of the run.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Runs `dexbridge demo`.
pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    std::fs::create_dir_all(&args.dir)
        .with_context(|| format!("creating {}", args.dir.display()))?;
    println!(
        "dexbridge demo: scripted expert on the UR5 + Adapt Hand, {} episodes per task",
        args.episodes
    );
    for task in [TaskKind::Lift, TaskKind::PickPlace] {
        let out = args.dir.join(format!("{}.h5", task.name()));
        let summary = run_expert(&ExpertArgs {
            task,
            episodes: args.episodes,
            seed: args.seed,
            threads: 0,
            out: Some(out.clone()),
            json: false,
        })?;
        let filter = curation::FilterSpec {
            success_only: true,
            ..Default::default()
        };
        let kept = curation::filter(&out, "success", &filter)
            .with_context(|| format!("filtering {}", out.display()))?;
        let split = curation::split(&out, 0.2, args.seed, Some("success"))
            .with_context(|| format!("splitting {}", out.display()))?;
        let ds = Dataset::open(&out).with_context(|| format!("reading back {}", out.display()))?;
        let info = curation::info(&ds)?;
        println!(
            "  {:<10} success {:>5.1}% ({}/{} episodes, {:.1} s)  dataset {} ({} episodes, {} steps; \
             mask/success {}, train {} / valid {})",
            task.name(),
            100.0 * summary.success_rate,
            summary.successes,
            summary.episodes,
            summary.seconds,
            out.display(),
            info.episodes,
            info.steps,
            kept.len(),
            split.train.len(),
            split.valid.len(),
        );
    }
    println!(
        "inspect with: dexbridge dataset info {}/lift.h5   or   dexbridge dataset tui {}/lift.h5",
        args.dir.display(),
        args.dir.display()
    );
    Ok(())
}
