//! Command-line surface: the clap definitions of every subcommand and the
//! dispatch to their modules.

mod bench;
mod dataset;
mod demo;
mod eval;
mod expert;
mod robot;
mod teleop;
mod train;

use anyhow::Context;
use clap::{Parser, Subcommand};

/// Teleoperation bridge, simulator and dataset tool for a UR5 + Adapt Hand.
#[derive(Debug, Parser)]
#[command(name = "dexbridge", version, about, long_about = None)]
pub struct Cli {
    /// More log output (-v info, -vv debug); `RUST_LOG` overrides it.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// The main job on embedded defaults: expert episodes recorded, filtered and split.
    Demo(demo::DemoArgs),
    /// Kinematics of the UR5 + Adapt Hand at the command line.
    #[command(subcommand)]
    Robot(robot::RobotCommand),
    /// Inspect, filter, split, merge and tag HDF5 datasets.
    #[command(subcommand)]
    Dataset(dataset::DatasetCommand),
    /// A live teleop session: tracking in, the simulated robot following at
    /// 100 Hz, episodes recorded with success labels.
    Teleop(teleop::TeleopArgs),
    /// One stage of a teleop session as its own process.
    Node(teleop::NodeArgs),
    /// Run the scripted expert and report its success rate.
    Expert(expert::ExpertArgs),
    /// Train a BC, PPO or BC-PPO policy.
    #[command(subcommand)]
    Train(train::TrainCommand),
    /// Evaluate a checkpoint by success rate in the simulator.
    Eval(eval::EvalArgs),
    /// Measure the figures of BENCHMARKS.md.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

impl Command {
    /// Whether the command talks to other processes (iceoryx2, zenoh, a
    /// Unix-socket peer), where a peer that goes away must be an error to
    /// handle, not a signal that kills the process.
    pub fn talks_to_peers(&self) -> bool {
        matches!(
            self,
            Command::Demo(_) | Command::Teleop(_) | Command::Node(_) | Command::Bench(_)
        )
    }
}

/// Sets up `tracing` on stderr at the level asked for.
pub fn init_tracing(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(dexbridge::teleop::console::LogWriter)
        .init();
}

/// A progress bar on stderr, hidden when `quiet` (JSON output) or when stderr is no terminal.
pub fn progress_bar(len: u64, unit: &str, quiet: bool) -> indicatif::ProgressBar {
    if quiet {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(len);
    let style = indicatif::ProgressStyle::with_template(&format!(
        "{{bar:30}} {{pos}}/{{len}} {unit} [{{elapsed_precise}} < {{eta_precise}}] {{msg}}"
    ))
    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    bar.set_style(style);
    bar
}

/// Runs the chosen subcommand.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Demo(args) => demo::run(args),
        Command::Robot(cmd) => robot::run(cmd),
        Command::Dataset(cmd) => dataset::run(cmd),
        Command::Expert(args) => expert::run(args),
        Command::Teleop(args) => teleop::run_teleop(args),
        Command::Node(args) => teleop::run_node(args),
        Command::Train(cmd) => train::run(cmd),
        Command::Eval(args) => eval::run(args),
        Command::Bench(cmd) => bench::run(cmd),
    }
}

/// Runs `dexbridge ARGS` in this process, exactly as typed on the command
/// line (`demo` and `bench table` chain the commands a user would type).
fn run_command(args: &[&str]) -> anyhow::Result<()> {
    let line = format!("dexbridge {}", args.join(" "));
    let cli = Cli::try_parse_from(std::iter::once("dexbridge").chain(args.iter().copied()))
        .with_context(|| line.clone())?;
    run(cli).with_context(|| line)
}
