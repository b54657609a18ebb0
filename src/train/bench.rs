//! Benchmarks of the trainers: BC training throughput of candle against
//! PyTorch on the same network (24-512-512-21 ReLU, MLE loss, AdamW, batch
//! 512), measured in the same run (`bench/torch_bc.py`), and PPO's rollout
//! and update throughput on the simulator. The results table is
//! `dexbridge bench table`.

use std::path::PathBuf;
use std::process::Command;

use candle_core::Device;
use serde::{Deserialize, Serialize};

use super::bc::loss_and_grads;
use super::config::{BcConfig, BcLoss, PpoConfig};
use super::env::SimVecEnv;
use super::error::{io_err, Result};
use super::model::{ActorCritic, Arch};
use super::nn::{self, Activation};
use super::optim::AdamW;
use super::ppo::{train_ppo, PpoRun};
use crate::sim::{TaskKind, TaskSpec};

/// Arguments of [`bench_train`].
#[derive(Debug, Clone)]
pub struct BenchTrainArgs {
    /// Timed optimiser steps (after `warmup` untimed ones).
    pub steps: usize,
    /// Untimed warm-up steps.
    pub warmup: usize,
    /// Batch size.
    pub batch: usize,
    /// candle is measured once per entry, computing each batch's gradient
    /// in that many blocks side by side ([`loss_and_grads`]).
    pub shards: Vec<usize>,
    /// Threads for both candle (`RAYON_NUM_THREADS` is read by candle at
    /// start-up, so this only labels the candle figure) and PyTorch.
    pub threads: usize,
    /// Python interpreter with torch installed; `None` skips PyTorch.
    pub python: Option<PathBuf>,
    /// The PyTorch script (default `bench/torch_bc.py`).
    pub script: PathBuf,
    /// PPO iterations timed on the simulator (0 skips PPO).
    pub ppo_iterations: usize,
}

impl Default for BenchTrainArgs {
    fn default() -> Self {
        BenchTrainArgs {
            steps: 200,
            warmup: 20,
            batch: 512,
            shards: vec![1, BcConfig::default().grad_shards],
            threads: 2,
            python: None,
            script: PathBuf::from("bench/torch_bc.py"),
            ppo_iterations: 3,
        }
    }
}

/// One measured trainer.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainThroughput {
    /// `candle` or `pytorch`.
    pub framework: String,
    /// Version string.
    pub version: String,
    /// Threads used.
    pub threads: usize,
    /// Training samples per second.
    pub samples_per_s: f64,
    /// Mean milliseconds per optimiser step.
    pub ms_per_step: f64,
    /// candle: blocks each batch's gradient was computed in.
    #[serde(default)]
    pub shards: Option<usize>,
}

/// PPO's throughput on the simulator, from [`ppo_throughput`].
#[derive(Debug, Clone, Serialize)]
pub struct PpoThroughput {
    /// Task, networks and batch, in words.
    pub setup: String,
    /// Iterations timed.
    pub iterations: usize,
    /// Environment steps per second of the rollouts alone.
    pub rollout_steps_per_s: f64,
    /// Samples per second of the updates alone (every epoch counted).
    pub update_samples_per_s: f64,
    /// Environment steps per second, rollouts and updates together.
    pub steps_per_s: f64,
}

/// The result of [`bench_train`].
#[derive(Debug, Clone, Serialize)]
pub struct BenchTrainReport {
    /// Network, loss and batch, in words.
    pub setup: String,
    /// candle, then PyTorch when it ran.
    pub results: Vec<TrainThroughput>,
    /// Why PyTorch did not run, if it did not.
    pub pytorch_error: Option<String>,
    /// PPO on the simulator, when timed.
    pub ppo: Option<PpoThroughput>,
}

/// Times `iterations` of the thesis' PPO (its defaults: lift with the dense
/// reward, 16 environments x 24 steps, 256-128-64 ELU actor and critic,
/// 5 epochs x 4 mini-batches) on `threads` simulator threads (0: all
/// cores), without evaluations; the run folder is temporary.
pub fn ppo_throughput(iterations: usize, threads: usize) -> Result<PpoThroughput> {
    let cfg = PpoConfig {
        iterations: iterations.max(1),
        eval_every: 0,
        threads,
        ..PpoConfig::default()
    };
    let spec = TaskSpec::new(TaskKind::Lift);
    let env = SimVecEnv::new(&spec, cfg.num_envs, &cfg.obs_keys, 0, cfg.threads)?;
    let action = env.action_spec();
    let out = tempfile::tempdir().map_err(io_err(std::env::temp_dir()))?;
    let setup = format!(
        "PPO, lift, {} envs x {} steps, actor and critic {:?} {:?}, {} epochs x {} mini-batches",
        cfg.num_envs,
        cfg.steps_per_env,
        cfg.actor_hidden,
        cfg.activation,
        cfg.epochs,
        cfg.mini_batches
    );
    let s = train_ppo(
        PpoRun {
            cfg,
            env,
            spec: None,
            action,
            demos: None,
            out: out.path().to_path_buf(),
            seed: 0,
            resume: false,
            device: Device::Cpu,
            stop: None,
        },
        &mut |_, _| {},
    )?;
    Ok(PpoThroughput {
        setup,
        iterations: s.iterations,
        rollout_steps_per_s: s.rollout_steps_per_s,
        update_samples_per_s: s.update_samples_per_s,
        steps_per_s: s.steps_per_s,
    })
}

/// Times the candle BC step (MLE, AdamW) on random data.
pub fn candle_bc_throughput(
    steps: usize,
    warmup: usize,
    batch: usize,
    shards: usize,
) -> Result<TrainThroughput> {
    let dev = Device::Cpu;
    let arch = Arch {
        obs_dim: 24,
        act_dim: 21,
        actor_hidden: vec![512, 512],
        critic_hidden: vec![],
        activation: Activation::Relu,
        init_std: 1.0,
        value_heads: 1,
    };
    let model = ActorCritic::new(&arch, 0, &dev)?;
    let mut opt = AdamW::new(model.store.vars(), 1e-4, 1e-4)?;
    let mut rng = nn::rng(7);
    let obs = nn::matrix(nn::randn(&mut rng, batch * 24), 24, &dev)?;
    let act = nn::matrix(nn::randn(&mut rng, batch * 21), 21, &dev)?.clamp(-1.0, 1.0)?;
    let one = |opt: &mut AdamW| -> Result<()> {
        let (_, g) = loss_and_grads(&model, BcLoss::Mle, &obs, &act, shards)?;
        opt.step(&g, 0.0)?;
        Ok(())
    };
    for _ in 0..warmup {
        one(&mut opt)?;
    }
    let t = std::time::Instant::now();
    for _ in 0..steps.max(1) {
        one(&mut opt)?;
    }
    let s = t.elapsed().as_secs_f64();
    Ok(TrainThroughput {
        framework: "candle".into(),
        version: "candle-nn 0.11".into(),
        threads: candle_core::utils::get_num_threads(),
        samples_per_s: (steps.max(1) * batch) as f64 / s,
        ms_per_step: 1e3 * s / steps.max(1) as f64,
        shards: Some(shards),
    })
}

/// Measures candle, then (if a Python is given) PyTorch via the script,
/// which prints one JSON object like [`TrainThroughput`].
pub fn bench_train(args: &BenchTrainArgs) -> Result<BenchTrainReport> {
    let mut shards = args.shards.clone();
    shards.dedup();
    let mut results = shards
        .iter()
        .map(|&k| candle_bc_throughput(args.steps, args.warmup, args.batch, k))
        .collect::<Result<Vec<_>>>()?;
    let mut pytorch_error = None;
    if let Some(py) = &args.python {
        let out = Command::new(py)
            .arg(&args.script)
            .args(["--steps", &args.steps.to_string()])
            .args(["--warmup", &args.warmup.to_string()])
            .args(["--batch", &args.batch.to_string()])
            .args(["--threads", &args.threads.to_string()])
            .output()
            .map_err(io_err(py))?;
        if out.status.success() {
            let text = String::from_utf8_lossy(&out.stdout);
            match text
                .lines()
                .rev()
                .find_map(|l| serde_json::from_str::<TrainThroughput>(l).ok())
            {
                Some(t) => results.push(t),
                None => {
                    pytorch_error = Some(format!("no JSON result in the script's output: {text}"))
                }
            }
        } else {
            pytorch_error = Some(
                String::from_utf8_lossy(&out.stderr)
                    .lines()
                    .last()
                    .unwrap_or("failed")
                    .to_string(),
            );
        }
    }
    let ppo = (args.ppo_iterations > 0)
        .then(|| ppo_throughput(args.ppo_iterations, 0))
        .transpose()?;
    Ok(BenchTrainReport {
        setup: format!(
            "BC step, MLE loss, 24-512-512-21 ReLU, AdamW, batch {}",
            args.batch
        ),
        results,
        pytorch_error,
        ppo,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candle_throughput_is_measured() {
        let t = candle_bc_throughput(2, 1, 64, 2).unwrap();
        assert_eq!((t.framework.as_str(), t.shards), ("candle", Some(2)));
        assert!(t.samples_per_s > 0.0 && t.ms_per_step > 0.0);
    }

    #[test]
    fn ppo_throughput_is_measured_on_the_simulator() {
        let t = ppo_throughput(1, 2).unwrap();
        assert_eq!(t.iterations, 1);
        assert!(t.rollout_steps_per_s > 0.0 && t.update_samples_per_s > 0.0);
        // Rollouts and updates each take part of the iteration.
        assert!(t.steps_per_s < t.rollout_steps_per_s, "{t:?}");
    }

    /// `DEXBRIDGE_BENCH_PYTHON=build/venv-bench/bin/python cargo test --lib
    /// train::bench -- --ignored --nocapture` prints the comparison.
    #[test]
    #[ignore = "benchmark: a minute of CPU; run with --ignored"]
    fn bench_train_against_pytorch() {
        let steps = std::env::var("DEXBRIDGE_BENCH_STEPS")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(100);
        let args = BenchTrainArgs {
            steps,
            python: std::env::var_os("DEXBRIDGE_BENCH_PYTHON").map(Into::into),
            script: concat!(env!("CARGO_MANIFEST_DIR"), "/bench/torch_bc.py").into(),
            ..BenchTrainArgs::default()
        };
        let r = bench_train(&args).unwrap();
        println!("{}", serde_json::to_string_pretty(&r).unwrap());
        assert!(r.pytorch_error.is_none(), "{:?}", r.pytorch_error);
    }
}
