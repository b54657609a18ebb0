//! `dexbridge bench`: the measurements behind the figures in BENCHMARKS.md.
//!
//! Each benchmark is one subcommand with its own module: `latency` (the
//! teleop pipeline against a Unix socket), `sim` (simulator throughput
//! against MuJoCo), `table` (the thesis' results table on our simulator)
//! and `train` (BC training throughput against PyTorch).

mod latency;
mod sim;
mod table;
mod train;

use std::path::{Path, PathBuf};

use clap::Subcommand;

/// `dexbridge bench` subcommands.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Teleop latency: a real-time session across separate processes, idle
    /// and with the other core loaded, against a Unix socket copy.
    Latency(latency::LatencyArgs),
    /// Simulator throughput: control steps/s of the scripted expert on lift
    /// and pick-and-place, on one thread and on all threads, and the same
    /// episode replayed in MuJoCo for comparison.
    Sim(sim::SimArgs),
    /// The thesis' Table 4.1 on our simulator: virtual-operator demos
    /// through the bridge, then BC, BC-PPO (thesis and fixes) and PPO,
    /// each scored by success rate, with time to converge and total time.
    Table(table::TableArgs),
    /// BC training throughput (24-512-512-21 MLE, AdamW, batch 512) in
    /// candle against PyTorch on the CPU, measured in the same run.
    Train(train::TrainBenchArgs),
}

/// Runs a `dexbridge bench` subcommand.
pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Latency(args) => latency::run(args),
        BenchCommand::Sim(args) => sim::run(args),
        BenchCommand::Table(args) => table::run(args),
        BenchCommand::Train(args) => train::run(args),
    }
}

/// The Python interpreter of the peer scripts: `explicit`, else the bench
/// venv (`build/venv-bench`, from the working directory or the source tree),
/// else `python3`.
fn bench_python(explicit: Option<&Path>) -> PathBuf {
    if let Some(p) = explicit {
        return p.to_path_buf();
    }
    let local = Path::new("build/venv-bench/bin/python");
    if local.exists() {
        return local.to_path_buf();
    }
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("build/venv-bench/bin/python");
    if repo.exists() {
        return repo;
    }
    PathBuf::from("python3")
}
