//! `dexbridge bench`: the measurements behind the `BENCHMARKS*.md` figures.
//!
//! Each benchmark is one subcommand with its own module; `sim` (simulator
//! throughput against MuJoCo) is the first. Others (latency, train, table)
//! slot in as further [`BenchCommand`] variants.

mod sim;

use clap::Subcommand;

/// `dexbridge bench` subcommands.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Simulator throughput: control steps/s of the scripted expert on lift
    /// and pick-and-place, on one thread and on all threads, and the same
    /// episode replayed in MuJoCo for comparison.
    Sim(sim::SimArgs),
}

/// Runs a `dexbridge bench` subcommand.
pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Sim(args) => sim::run(args),
    }
}
