//! `dexbridge bench train`: the BC training step in candle and, in the same
//! run, the same MLP, loss, batch and optimiser in PyTorch on the CPU.

use std::path::PathBuf;

use anyhow::Context;
use dexbridge::train::bench::{bench_train, BenchTrainArgs};

/// The PyTorch peer, shipped in the binary so the command runs from anywhere.
const TORCH_SCRIPT: &str = include_str!("../../../bench/torch_bc.py");

/// `dexbridge bench train` arguments.
#[derive(Debug, clap::Args)]
pub struct TrainBenchArgs {
    /// Timed optimiser steps.
    #[arg(long, default_value_t = 200)]
    pub steps: usize,
    /// Untimed warm-up steps.
    #[arg(long, default_value_t = 20)]
    pub warmup: usize,
    /// Batch size.
    #[arg(long, default_value_t = 512)]
    pub batch: usize,
    /// candle is measured once per value: each batch's gradient computed
    /// in that many blocks side by side (BcConfig grad_shards).
    #[arg(long, value_delimiter = ',', default_values_t = [1, 2])]
    pub shards: Vec<usize>,
    /// Threads for PyTorch (candle uses its rayon pool: set RAYON_NUM_THREADS).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Python with torch installed (default: build/venv-bench/bin/python, else python3).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Measure candle only.
    #[arg(long)]
    pub skip_pytorch: bool,
    /// PPO iterations timed on the simulator (the thesis' lift PPO; 0 skips it).
    #[arg(long, default_value_t = 3)]
    pub ppo_iterations: usize,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `dexbridge bench train`.
pub fn run(args: TrainBenchArgs) -> anyhow::Result<()> {
    let dir = tempfile::tempdir().context("creating a temporary folder")?;
    let script = dir.path().join("torch_bc.py");
    std::fs::write(&script, TORCH_SCRIPT).context("writing the PyTorch script")?;
    let python = (!args.skip_pytorch).then(|| super::bench_python(args.python.as_deref()));
    let report = bench_train(&BenchTrainArgs {
        steps: args.steps,
        warmup: args.warmup,
        batch: args.batch,
        threads: args.threads,
        python,
        script,
        shards: args.shards,
        ppo_iterations: args.ppo_iterations,
    })?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!("dexbridge bench train: {}", report.setup);
    for r in &report.results {
        let shards = r
            .shards
            .map(|k| format!(", {k} shards"))
            .unwrap_or_default();
        println!(
            "  {:<8} {:<15} {} threads{shards}: {:>8.0} samples/s ({:.2} ms/step)",
            r.framework, r.version, r.threads, r.samples_per_s, r.ms_per_step
        );
    }
    if let Some(torch) = report.results.iter().find(|r| r.framework == "pytorch") {
        for c in report.results.iter().filter(|r| r.framework == "candle") {
            println!(
                "  candle ({} shards) / PyTorch = {:.2}",
                c.shards.unwrap_or(1),
                c.samples_per_s / torch.samples_per_s
            );
        }
    }
    if let Some(e) = &report.pytorch_error {
        println!("  PyTorch did not run: {e}");
    }
    if let Some(p) = &report.ppo {
        println!("{} ({} iterations):", p.setup, p.iterations);
        println!(
            "  rollouts {:.0} env steps/s, updates {:.0} samples/s, together {:.0} env steps/s",
            p.rollout_steps_per_s, p.update_samples_per_s, p.steps_per_s
        );
    }
    Ok(())
}
