//! `dexbridge demo`: the main job on embedded defaults, end to end: teleop
//! sessions on both tasks, the virtual operator's tracking frames going
//! through the whole bridge (JSON decoding, validation, retargeting, the
//! iceoryx2 pipeline, the simulator), episodes recorded into HDF5 with
//! success labels (a third of them with DART noise of 0.005 rad and a third
//! with 0.01 rad injected into the executed targets), filtered to the
//! successes and split trajectory-wise, then a brief BC run
//! on the lift demos (the `train bc` defaults: MSE on chunks of 20
//! `prev_action` residuals executed as their temporal ensemble,
//! cosine-decayed lr, the best of the epochs' 10-episode success
//! evaluations kept) evaluated by success rate in the simulator,
//! with a summary of where everything landed.
//!
//! The training and evaluation steps run the very `train bc` and `eval`
//! commands a user would type.

use std::path::PathBuf;

use anyhow::Context;
use dexbridge::sim::TaskKind;
use dexbridge_datasets::{curation, Dataset};

use super::teleop::record_virtual_operator;

/// DART noise levels of the demo's episodes, a third each (arm sigma, rad):
/// BC on clean virtual-operator demos alone reaches about half the lift
/// success it reaches on this mix.
const NOISE_LEVELS: [f32; 3] = [0.0, 0.005, 0.01];

/// BC epochs of the demo: the default schedule's lr has decayed by then and
/// each epoch on the demo's few lift episodes takes seconds.
const BC_EPOCHS: usize = 10;

/// Episodes of each of the demo's per-epoch success evaluations (about 3 s
/// each on two cores).
const BC_EVAL_EPISODES: &str = "20";

/// Episodes of the final evaluation of the demo's BC checkpoint.
const FINAL_EVAL_EPISODES: &str = "30";

/// `dexbridge demo` arguments.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Folder for the datasets (created; a dataset already there is reused
    /// as it is, not recorded again: the same seed would only duplicate it).
    #[arg(long, default_value = "build/demo")]
    pub dir: PathBuf,
    /// Episodes per task. Default 90 (about 65 lift demos kept of the
    /// noise mix): on 36 demos the brief BC run reached 20%; the whole demo
    /// takes about two minutes on two cores.
    #[arg(long, default_value_t = 90)]
    pub episodes: usize,
    /// Seed of the run.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// BC epochs on the lift demos (0 skips training and evaluation); the
    /// default keeps the BC step near a minute on two cores.
    #[arg(long, default_value_t = BC_EPOCHS)]
    pub bc_epochs: usize,
}

/// Runs `dexbridge demo`.
pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    std::fs::create_dir_all(&args.dir)
        .with_context(|| format!("creating {}", args.dir.display()))?;
    println!(
        "dexbridge demo: virtual operator through the teleop bridge onto the UR5 + Adapt Hand, \
         {} episodes per task",
        args.episodes
    );
    for task in [TaskKind::Lift, TaskKind::PickPlace] {
        let out = args.dir.join(format!("{}.h5", task.name()));
        let started = std::time::Instant::now();
        let recorded = if out.exists() {
            format!("reused (remove {} to record afresh)", out.display())
        } else {
            let parts = record_virtual_operator(
                task,
                args.episodes,
                args.seed,
                &NOISE_LEVELS,
                &out,
                "demo",
            )?;
            let by_level: Vec<String> = parts
                .iter()
                .map(|(sigma, r)| format!("{}/{} at noise {sigma}", r.successes, r.episodes))
                .collect();
            format!("success {}", by_level.join(", "))
        };
        let seconds = started.elapsed().as_secs_f64();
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
            "  {:<10} {} ({:.1} s)  dataset {} ({} episodes, {} steps; \
             mask/success {}, train {} / valid {})",
            task.name(),
            recorded,
            seconds,
            out.display(),
            info.episodes,
            info.steps,
            kept.len(),
            split.train.len(),
            split.valid.len(),
        );
    }
    if args.bc_epochs > 0 {
        let data = args.dir.join("lift.h5");
        let run_dir = args.dir.join("bc-lift");
        let (data_s, run_s) = (data.display().to_string(), run_dir.display().to_string());
        let epochs = args.bc_epochs.to_string();
        let seed = args.seed.to_string();
        println!(
            "training BC (MSE, chunks of 20 prev_action residuals, cosine lr) on {data_s} for {epochs} epochs \
             into {run_s}"
        );
        super::run_command(&[
            "train",
            "bc",
            "--task",
            "lift",
            "--dataset",
            &data_s,
            "--train-key",
            "success_train",
            "--valid-key",
            "success_valid",
            "--epochs",
            &epochs,
            "--eval-every",
            "1",
            "--eval-episodes",
            BC_EVAL_EPISODES,
            "--seed",
            &seed,
            "--out",
            &run_s,
        ])?;
        let ckpt = run_dir
            .join("checkpoints")
            .join("best.json")
            .display()
            .to_string();
        println!("evaluating {ckpt} on {FINAL_EVAL_EPISODES} seeded lift episodes");
        super::run_command(&[
            "eval",
            &ckpt,
            "--task",
            "lift",
            "--episodes",
            FINAL_EVAL_EPISODES,
            "--seed",
            &seed,
        ])?;
        println!(
            "training log {run_s}/log.csv, curves {run_s}/curves.png (a brief CPU run: \
             see BENCHMARKS.md for what longer runs reach)"
        );
    }
    println!(
        "inspect with: dexbridge dataset info {}/lift.h5   or   dexbridge dataset tui {}/lift.h5",
        args.dir.display(),
        args.dir.display()
    );
    Ok(())
}
