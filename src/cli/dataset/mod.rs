//! `dexbridge dataset`: inspect, curate and browse HDF5 episode datasets.
//! The format, the recorder's crash safety and the curation semantics live
//! in the `dexbridge-datasets` crate; this module is the command-line surface.
mod tui;

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use clap::Subcommand;
use dexbridge_datasets::curation::{self, FilterSpec};
use dexbridge_datasets::{lerobot, synthetic, Dataset, Recorder, Source};

/// `dexbridge dataset` subcommands.
#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Summary: episodes, steps, success rate, lengths, action ranges, filter keys, observations.
    Info {
        /// The dataset.
        data: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Write the filter key mask/NAME with the episodes passing all given conditions.
    Filter {
        /// The dataset.
        data: PathBuf,
        /// Filter key name.
        #[arg(long)]
        name: String,
        /// Only successful episodes.
        #[arg(long)]
        success: bool,
        /// At least N steps.
        #[arg(long, value_name = "N")]
        min_len: Option<u64>,
        /// At most N steps.
        #[arg(long, value_name = "N")]
        max_len: Option<u64>,
        /// Only this source (teleop, synthetic, policy).
        #[arg(long, value_name = "S")]
        source: Option<String>,
        /// Only episodes with this tag.
        #[arg(long, value_name = "T")]
        tag: Option<String>,
        /// No episodes with this tag.
        #[arg(long, value_name = "T")]
        exclude_tag: Option<String>,
    },
    /// Trajectory-wise train/validation split into mask/train and mask/valid (or KEY_train/KEY_valid).
    Split {
        /// The dataset.
        data: PathBuf,
        /// Fraction of episodes for validation, in (0, 1).
        #[arg(long, default_value_t = 0.2, allow_negative_numbers = true)]
        val_ratio: f64,
        /// Shuffle seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Split only the episodes of this filter key.
        #[arg(long, value_name = "KEY")]
        filter_key: Option<String>,
    },
    /// Merge datasets into a new one, renumbering episodes; refuses incompatible env_args.
    Merge {
        /// Input datasets, in order.
        #[arg(required = true, num_args = 1..)]
        inputs: Vec<PathBuf>,
        /// The new dataset (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
    /// Add or remove tags of one episode (e.g. mark bad episodes).
    Tag {
        /// The dataset.
        data: PathBuf,
        /// Episode number N of demo_N.
        #[arg(long, value_name = "N")]
        demo: u64,
        /// Tag to add (repeatable).
        #[arg(long, value_name = "T", required_unless_present = "remove")]
        add: Vec<String>,
        /// Tag to remove (repeatable).
        #[arg(long, value_name = "T")]
        remove: Vec<String>,
    },
    /// Copy a dataset into one self-contained HDF5 file (no sidecar folder).
    Pack {
        /// The dataset.
        data: PathBuf,
        /// The packed file (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
    /// Export as a LeRobotDataset v3.0 directory (state and action only, no videos).
    Export {
        /// The dataset.
        data: PathBuf,
        /// Output format (only `lerobot`).
        #[arg(long, value_enum)]
        format: ExportFormat,
        /// The new directory (must not exist, or be empty).
        #[arg(long)]
        out: PathBuf,
        /// Export only the episodes of this filter key.
        #[arg(long, value_name = "KEY")]
        filter_key: Option<String>,
        /// Frames per second (default: the dataset's control rate).
        #[arg(long)]
        fps: Option<u32>,
        /// Task text of every episode (default: the dataset's task name).
        #[arg(long, value_name = "TEXT")]
        task_text: Option<String>,
    },
    /// Import a LeRobotDataset v3.0 directory of states and actions as a new dataset.
    Import {
        /// The LeRobotDataset directory.
        dir: PathBuf,
        /// Input format (only `lerobot`).
        #[arg(long, value_enum)]
        format: ExportFormat,
        /// The new dataset (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
    /// Browse episodes in the terminal: sort, filter, chart signals, mark, split.
    Tui {
        /// The dataset.
        data: PathBuf,
    },
    /// Record deterministic synthetic episodes (tests and benchmarks).
    #[command(hide = true)]
    RecordSynthetic {
        /// The dataset (created, or appended to).
        data: PathBuf,
        /// Episodes to append.
        #[arg(long, default_value_t = 10)]
        episodes: u64,
        /// Base episode length in steps (demo N gets steps + 7N mod 50).
        #[arg(long, default_value_t = 100)]
        steps: usize,
        /// Seed offset: demo N uses seed + N.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

/// Foreign dataset formats of `dataset export` and `dataset import`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportFormat {
    /// LeRobotDataset v3.0 (Hugging Face LeRobot).
    Lerobot,
}

/// Runs a `dexbridge dataset` subcommand.
pub fn run(cmd: DatasetCommand) -> anyhow::Result<()> {
    match cmd {
        DatasetCommand::Info { data, json } => match info(&data, json) {
            // `dataset info | head` is fine.
            Err(e)
                if e.downcast_ref::<std::io::Error>()
                    .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe) =>
            {
                Ok(())
            }
            r => r,
        },
        DatasetCommand::Filter {
            data,
            name,
            success,
            min_len,
            max_len,
            source,
            tag,
            exclude_tag,
        } => {
            let source = source.map(|s| s.parse::<Source>()).transpose()?;
            let spec = FilterSpec {
                success_only: success,
                min_len,
                max_len,
                source,
                tag,
                exclude_tag,
            };
            let sel = curation::filter(&data, &name, &spec).context("dataset filter")?;
            println!("mask/{name}: {} episodes", sel.len());
            Ok(())
        }
        DatasetCommand::Split {
            data,
            val_ratio,
            seed,
            filter_key,
        } => {
            let s = curation::split(&data, val_ratio, seed, filter_key.as_deref())
                .context("dataset split")?;
            println!(
                "mask/{}: {} episodes, mask/{}: {} episodes",
                s.train_key,
                s.train.len(),
                s.valid_key,
                s.valid.len()
            );
            Ok(())
        }
        DatasetCommand::Merge { inputs, out } => {
            let r = curation::merge(&inputs, &out).context("dataset merge")?;
            println!(
                "{}: {} episodes, {} steps from {} inputs",
                out.display(),
                r.episodes,
                r.steps,
                r.inputs.len()
            );
            Ok(())
        }
        DatasetCommand::Tag {
            data,
            demo,
            add,
            remove,
        } => {
            let tags = curation::tag(&data, demo, &add, &remove).context("dataset tag")?;
            println!("demo_{demo}: tags [{}]", tags.join(", "));
            Ok(())
        }
        DatasetCommand::Pack { data, out } => {
            curation::pack(&data, &out).context("dataset pack")?;
            println!("{}: packed", out.display());
            Ok(())
        }
        DatasetCommand::Export {
            data,
            format: ExportFormat::Lerobot,
            out,
            filter_key,
            fps,
            task_text,
        } => {
            let opts = lerobot::ExportOptions {
                filter_key,
                fps,
                task_text,
            };
            let r = lerobot::export(&data, &out, &opts).context("dataset export")?;
            let splits: Vec<String> = r.splits.iter().map(|(k, v)| format!("{k} {v}")).collect();
            println!(
                "{}: {} episodes, {} frames in {} data files (splits: {})",
                out.display(),
                r.episodes,
                r.frames,
                r.data_files,
                splits.join(", ")
            );
            if !r.not_exported.is_empty() {
                println!(
                    "not exported (no LeRobot feature): {}",
                    r.not_exported.join(", ")
                );
            }
            Ok(())
        }
        DatasetCommand::Import {
            dir,
            format: ExportFormat::Lerobot,
            out,
        } => {
            let r = lerobot::import(&dir, &out).context("dataset import")?;
            let keys: Vec<String> = r
                .filter_keys
                .iter()
                .map(|(k, n)| format!("{k} ({n})"))
                .collect();
            println!(
                "{}: {} episodes, {} steps (filter keys: {})",
                out.display(),
                r.episodes,
                r.steps,
                if keys.is_empty() {
                    "none".into()
                } else {
                    keys.join(", ")
                }
            );
            Ok(())
        }
        DatasetCommand::Tui { data } => tui::run(&data),
        DatasetCommand::RecordSynthetic {
            data,
            episodes,
            steps,
            seed,
        } => record_synthetic(&data, episodes, steps, seed),
    }
}

/// Prints the summary of a dataset.
fn info(path: &std::path::Path, json: bool) -> anyhow::Result<()> {
    let ds = Dataset::open(path).context("dataset info")?;
    let i = curation::info(&ds).context("dataset info")?;
    let mut out = std::io::stdout().lock();
    if json {
        writeln!(out, "{}", serde_json::to_string_pretty(&i)?)?;
        return Ok(());
    }
    writeln!(
        out,
        "{} ({} layout, format v{})",
        i.path, i.layout, i.format_version
    )?;
    writeln!(
        out,
        "env: {} task {} robot {} at {} Hz",
        i.env_name, i.task, i.robot, i.control_rate_hz
    )?;
    writeln!(
        out,
        "episodes: {}  steps: {}  success rate: {:.1}%  duration: {:.1} s simulated ({:.1} s wall)",
        i.episodes,
        i.steps,
        100.0 * i.success_rate,
        tui::sim_seconds(i.steps, i.control_rate_hz),
        i.duration_s
    )?;
    writeln!(
        out,
        "length: min {} max {} mean {:.1} median {:.1}",
        i.length.min, i.length.max, i.length.mean, i.length.median
    )?;
    let join = |m: &std::collections::BTreeMap<String, usize>| {
        if m.is_empty() {
            "none".to_string()
        } else {
            m.iter()
                .map(|(k, v)| format!("{k} ({v})"))
                .collect::<Vec<_>>()
                .join(", ")
        }
    };
    writeln!(out, "sources: {}", join(&i.sources))?;
    writeln!(out, "tags: {}", join(&i.tags))?;
    writeln!(out, "filter keys: {}", join(&i.filter_keys))?;
    writeln!(out, "observations:")?;
    for k in &i.obs_keys {
        writeln!(out, "  obs/{} (T,{})", k.name, k.dim)?;
    }
    writeln!(out, "actions (normalised to [-1, 1] by joint limits):")?;
    for (j, n) in i.action_names.iter().enumerate() {
        writeln!(
            out,
            "  {n:<16} [{:+.3}, {:+.3}]",
            i.action_min[j], i.action_max[j]
        )?;
    }
    Ok(())
}

/// Appends deterministic synthetic episodes, printing `committed N` after each.
fn record_synthetic(
    path: &std::path::Path,
    episodes: u64,
    steps: usize,
    seed: u64,
) -> anyhow::Result<()> {
    let mut rec = Recorder::open_or_create(path, synthetic::env_args())?;
    let mut out = std::io::stdout().lock();
    for _ in 0..episodes {
        let ep = synthetic::numbered_episode(seed, rec.next_demo(), steps);
        let got = rec.append(&ep)?;
        writeln!(out, "committed {got}")?;
        out.flush()?;
    }
    Ok(())
}
