//! The `dexbridge` command line: one binary for teleop, datasets, training
//! and benchmarks. Each subcommand's wiring lives in its own `cli` module.

mod cli;

use clap::Parser;

fn main() -> std::process::ExitCode {
    let args = cli::Cli::parse();
    cli::init_tracing(args.verbose);
    match cli::run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            // One line, with its chain of causes, and a non-zero exit.
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
