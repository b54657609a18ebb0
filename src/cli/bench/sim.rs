//! `dexbridge bench sim`: how fast the simulator runs the scripted expert.
//!
//! For each task it runs seeded expert episodes on one thread, then on every
//! thread of a rayon pool (each worker owns its own [`Env`]), and reports
//! control steps per second (wall clock, everything an episode costs: reset,
//! expert IK and `Env::step`), steps per second per core, and the time of
//! each `Env::step` call (mean, p50, p99). One `Env::step` is one
//! `PhysicsWorld::step()` plus clamping, reward and observation. Steps per
//! CPU-second (each worker's own CPU time, from Linux `schedstat`) are
//! reported too: on a shared machine they are the figure to compare. Last,
//! a [`VecEnv`] of 1, 2 and 16 environments steps on the same threads, as
//! PPO's rollouts do (`--vec-envs`), replaying the first episode's targets.
//!
//! The peer is MuJoCo: the joint targets the expert applied in the first
//! episode of each task are written to a temporary file with the scene, and
//! `bench/mujoco_sim.py` (embedded in the binary) loads our URDF with
//! MuJoCo's importer, adds the same boxes and cube, and replays those
//! targets through position actuators, timing `mj_step` per control step.
//! The headline ratio is like for like: both simulators replay that
//! episode's targets (ours through `Env::step`, from a reset that is not
//! timed), in alternated rounds of MuJoCo's replays then ours, and the
//! ratio is the median over rounds of ours / MuJoCo in steps per CPU-second
//! of the replaying thread. A machine whose speed swings between rounds
//! then moves both sides of a round alike. The ratios from the mean and
//! median step times of the expert episodes are reported beside it.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::Context;
use dexbridge::expert::{episode_seed, ScriptedExpert};
use dexbridge::sim::{
    par_episodes, task, Env, TaskKind, TaskSpec, VecEnv, SOLVER_ITERATIONS, URDF,
};
use dexbridge_robot::joints::{self, COUPLINGS};
use serde::{Deserialize, Serialize};

/// The MuJoCo side of the benchmark, shipped inside the binary.
const MUJOCO_SCRIPT: &str = include_str!("../../../bench/mujoco_sim.py");

/// Friction of the cube, boxes and robot links (`FRICTION` in src/sim/env.rs,
/// which the simulator does not export).
const FRICTION: f32 = 1.0;

/// The throughput goal of the issue: control steps/s per core on pick-and-place.
pub const GOAL_STEPS_PER_S_PER_CORE: f64 = 2000.0;

/// `dexbridge bench sim` arguments.
#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// Episodes per task on one thread; the all-threads run does this many per thread.
    #[arg(long, default_value_t = 4)]
    pub episodes: usize,
    /// Seed of the run; episode i uses a seed derived from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Threads of the parallel run (0 = one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Tasks to measure (repeatable; default: lift and pick-place).
    #[arg(long = "task", value_enum)]
    pub tasks: Vec<TaskKind>,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
    /// Do not run the MuJoCo peer.
    #[arg(long)]
    pub skip_mujoco: bool,
    /// Python interpreter with the `mujoco` package (default:
    /// build/venv-bench/bin/python when it exists, else python3).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// How many times each simulator replays the episode per round.
    #[arg(long, default_value_t = 5)]
    pub mujoco_repeats: usize,
    /// Alternated rounds of the replay comparison with MuJoCo.
    #[arg(long, default_value_t = 5)]
    pub rounds: usize,
    /// Batch sizes of the `VecEnv` measurement (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "1,2,16")]
    pub vec_envs: Vec<usize>,
    /// Do not run the `VecEnv` measurement.
    #[arg(long)]
    pub skip_vec_env: bool,
    /// Environment steps per batch size in the `VecEnv` measurement (all
    /// environments together).
    #[arg(long, default_value_t = 8000)]
    pub vec_steps: usize,
}

/// Mean and percentiles of a set of durations, in microseconds.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct Micros {
    /// Arithmetic mean.
    pub mean: f64,
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

impl Micros {
    /// Statistics of durations given in nanoseconds (all zero when empty).
    fn from_nanos(ns: &mut [u64]) -> Self {
        if ns.is_empty() {
            return Micros::default();
        }
        ns.sort_unstable();
        let at = |q: f64| ns[((ns.len() - 1) as f64 * q).round() as usize] as f64 / 1e3;
        Micros {
            mean: ns.iter().sum::<u64>() as f64 / ns.len() as f64 / 1e3,
            p50: at(0.5),
            p99: at(0.99),
            max: at(1.0),
        }
    }
}

/// Figures of one run (one task, one thread count).
#[derive(Debug, Clone, Serialize)]
pub struct RunStats {
    /// Worker threads.
    pub threads: usize,
    /// Episodes run.
    pub episodes: usize,
    /// Episodes the simulator judged successful.
    pub successes: usize,
    /// Control steps taken, all episodes together.
    pub steps: usize,
    /// Wall-clock seconds of the run.
    pub wall_s: f64,
    /// Control steps per wall-clock second (reset, expert and step included).
    pub steps_per_s: f64,
    /// `steps_per_s / threads`.
    pub steps_per_s_per_core: f64,
    /// CPU seconds the workers ran the episodes (Linux only).
    pub cpu_s: Option<f64>,
    /// Control steps per CPU-second: the per-core rate with the time other
    /// processes took from the cores left out.
    pub steps_per_cpu_s: Option<f64>,
    /// Time of one `Env::step` call.
    pub step_us: Micros,
    /// `Env::step` alone, as steps per second of one core: `1e6 / step_us.mean`.
    pub env_step_only_steps_per_s: f64,
    /// Share of the workers' time spent inside `Env::step`.
    pub step_share: f64,
    /// Mean time of one `Env::reset` (it rebuilds the world from the URDF), ms.
    pub reset_ms_mean: f64,
    /// Mean time of one expert action (Cartesian plan + analytic IK), µs.
    pub expert_us_mean: f64,
}

/// What the MuJoCo script reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MujocoStats {
    /// The `mujoco` package version.
    pub mujoco_version: String,
    /// Control steps replayed per repeat.
    pub steps: usize,
    /// Replays of the episode.
    pub repeats: usize,
    /// Time of one control step (set `ctrl`, one `mj_step`).
    pub step_us: Micros,
    /// `1e6 / step_us.mean`.
    pub steps_per_s: f64,
    /// Control steps per CPU-second of the replay loop (Python loop included).
    #[serde(default)]
    pub steps_per_cpu_s: Option<f64>,
    /// Seconds to load the URDF, add the scene and compile the model.
    pub build_s: f64,
    /// Highest cube height above its rest height (m).
    pub max_cube_height: f64,
    /// The cube rose more than the task's lift height.
    pub lifted: bool,
    /// Pick-and-place only: the cube ended resting inside the target area.
    pub in_target: Option<bool>,
    /// Cube centre at the end (m).
    pub final_cube: [f64; 3],
    /// The solver settings used.
    pub solver: serde_json::Value,
    /// The same replay under other solver settings, for context.
    #[serde(default)]
    pub variants: Vec<serde_json::Value>,
}

/// All figures of one task.
#[derive(Debug, Clone, Serialize)]
pub struct TaskReport {
    /// The task.
    pub task: TaskKind,
    /// One thread.
    pub single_thread: RunStats,
    /// All threads of the pool.
    pub all_threads: RunStats,
    /// The MuJoCo replay of the first single-thread episode (the first
    /// round's, with the solver variants), unless skipped.
    pub mujoco: Option<MujocoStats>,
    /// Both simulators replaying that episode, alternated, unless MuJoCo is skipped.
    pub replay: Option<ReplayComparison>,
    /// Ours / MuJoCo in control steps/s on one thread, each timing the step
    /// alone (from the mean step times).
    pub ratio_vs_mujoco: Option<f64>,
    /// The same ratio from the median step times (less sensitive to a busy machine).
    pub ratio_vs_mujoco_p50: Option<f64>,
    /// Ours / MuJoCo per CPU-second, both replaying the same episode: the
    /// median over the alternated rounds ([`ReplayComparison::ratio_cpu`]).
    pub ratio_vs_mujoco_cpu: Option<f64>,
    /// Steps of the replayed episode, and whether rapier lifted the cube in it.
    pub replayed_episode: ReplayedEpisode,
    /// `VecEnv` throughput per batch size.
    pub vec_env: Vec<VecEnvStats>,
}

/// A [`VecEnv`] of `envs` environments stepping together on the worker
/// threads, as PPO's rollouts step them: each replays the applied targets of
/// the first single-thread episode and is reset when its episode ends.
#[derive(Debug, Clone, Serialize)]
pub struct VecEnvStats {
    /// Environments in the batch.
    pub envs: usize,
    /// Worker threads.
    pub threads: usize,
    /// Environment steps taken, all environments together.
    pub env_steps: usize,
    /// Wall-clock seconds, resets included.
    pub wall_s: f64,
    /// Environment steps per wall-clock second.
    pub steps_per_s: f64,
    /// Environment steps per CPU-second of the whole process (Linux only).
    pub steps_per_cpu_s: Option<f64>,
    /// Time of one `VecEnv::step` over the whole batch.
    pub batch_step_us: Micros,
}

/// Ours and MuJoCo replaying the same episode's targets, in alternated rounds.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayComparison {
    /// Replays of the episode per simulator and round.
    pub replays_per_round: usize,
    /// Each round: MuJoCo's replays, then ours, back to back.
    pub rounds: Vec<ReplayRound>,
    /// Our `Env::step` over every replayed step of every round.
    pub ours_step_us: Micros,
    /// Median over the rounds of our steps per CPU-second.
    pub ours_steps_per_cpu_s: f64,
    /// Median over the rounds of MuJoCo's steps per CPU-second.
    pub mujoco_steps_per_cpu_s: f64,
    /// Median over the rounds of each round's ours / MuJoCo.
    pub ratio_cpu: f64,
}

/// One round of [`ReplayComparison`].
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ReplayRound {
    /// Our replays, control steps per CPU-second of this thread.
    pub ours_steps_per_cpu_s: f64,
    /// MuJoCo's replays (its Python loop included), per CPU-second of its thread.
    pub mujoco_steps_per_cpu_s: f64,
    /// `ours / mujoco`.
    pub ratio: f64,
}

/// The episode handed to MuJoCo, as rapier ran it.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayedEpisode {
    /// Seed of the episode.
    pub seed: u64,
    /// Control steps.
    pub steps: usize,
    /// The simulator's verdict.
    pub success: bool,
    /// Highest cube height above its rest height (m).
    pub max_cube_height: f32,
}

/// The machine the figures come from.
#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    /// CPU model from /proc/cpuinfo.
    pub cpu: String,
    /// Cores the process may use.
    pub nproc: usize,
    /// 1-minute load average when the run started (other work on the machine).
    pub loadavg_1m: Option<f64>,
}

/// How far pick-and-place is from the goal.
#[derive(Debug, Clone, Serialize)]
pub struct Goal {
    /// Control steps/s per core asked for.
    pub target_steps_per_s_per_core: f64,
    /// Measured on all threads, per core, wall clock.
    pub measured_steps_per_s_per_core: f64,
    /// Per CPU-second on all threads (robust to other load on the machine).
    pub measured_steps_per_cpu_s: Option<f64>,
    /// `Env::step` alone on one thread.
    pub env_step_only_steps_per_s: f64,
    /// Measured / target, from the per-CPU-second rate where known (else wall clock per core).
    pub fraction_of_goal: f64,
    /// How many times faster the step must get to reach the goal (1 = there).
    pub speedup_needed: f64,
}

/// What `dexbridge bench sim --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// The machine.
    pub machine: Machine,
    /// Seed of the run.
    pub seed: u64,
    /// Episodes per task per thread.
    pub episodes: usize,
    /// Physics solver iterations (substeps) per control step.
    pub solver_iterations: usize,
    /// Control period (s).
    pub control_dt: f32,
    /// Per-task figures.
    pub tasks: Vec<TaskReport>,
    /// Pick-and-place against the 2,000 steps/s/core goal, when measured.
    pub goal: Option<Goal>,
}

/// One timed expert episode.
struct Episode {
    steps: usize,
    success: bool,
    max_cube_height: f32,
    step_ns: Vec<u64>,
    reset_ns: u64,
    expert_ns: u64,
    /// CPU time of the thread over the episode, when the OS tells it.
    cpu_ns: Option<u64>,
    /// The applied joint targets, when asked for.
    targets: Option<Vec<Vec<f32>>>,
}

/// Runs one scripted-expert episode (what `expert::run_episode` does), timing
/// the reset, every expert action and every `Env::step` separately.
fn timed_episode(env: &mut Env, seed: u64, record: bool) -> anyhow::Result<Episode> {
    let cpu0 = thread_cpu_ns();
    let t = Instant::now();
    let obs = env.reset(seed)?;
    let reset_ns = t.elapsed().as_nanos() as u64;
    let mut expert = ScriptedExpert::new(env.spec(), &obs, seed);
    let mut step_ns = Vec::with_capacity(env.spec().max_steps);
    let mut targets = record.then(Vec::new);
    let mut expert_ns = 0;
    let mut max_h = f32::MIN;
    loop {
        let t0 = Instant::now();
        let a = expert.act();
        let t1 = Instant::now();
        let step = env.step(&a)?;
        let t2 = Instant::now();
        expert_ns += (t1 - t0).as_nanos() as u64;
        step_ns.push((t2 - t1).as_nanos() as u64);
        max_h = max_h.max(step.info.cube_height);
        if let Some(t) = targets.as_mut() {
            t.push(step.applied);
        }
        if step.done {
            let cpu_ns = cpu0.zip(thread_cpu_ns()).map(|(a, b)| b.saturating_sub(a));
            return Ok(Episode {
                cpu_ns,
                steps: step.info.step,
                success: step.info.progress.success,
                max_cube_height: max_h,
                step_ns,
                reset_ns,
                expert_ns,
                targets,
            });
        }
    }
}

/// Our side of one replay round: `repeats` times, a reset (not timed), then
/// `targets` through `Env::step`. Returns the steps taken, the thread's CPU
/// time over the stepping (wall clock where the OS does not tell it), and
/// every step's time.
fn replay_targets(
    env: &mut Env,
    seed: u64,
    targets: &[Vec<f32>],
    repeats: usize,
) -> anyhow::Result<(usize, u64, Vec<u64>)> {
    let mut steps = 0;
    let mut busy_ns = 0;
    let mut step_ns = Vec::with_capacity(repeats * targets.len());
    for _ in 0..repeats {
        env.reset(seed)?;
        let cpu0 = thread_cpu_ns();
        let wall0 = Instant::now();
        for t in targets {
            let t0 = Instant::now();
            let step = env.step(t)?;
            step_ns.push(t0.elapsed().as_nanos() as u64);
            steps += 1;
            if step.done {
                break;
            }
        }
        let wall_ns = wall0.elapsed().as_nanos() as u64;
        busy_ns += match (cpu0, thread_cpu_ns()) {
            (Some(a), Some(b)) => b.saturating_sub(a),
            _ => wall_ns,
        };
    }
    Ok((steps, busy_ns, step_ns))
}

/// The median of `values` (0 when empty).
fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => 0.0,
        n if n % 2 == 1 => v[n / 2],
        n => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

/// CPU time this thread has run, in ns (Linux `/proc/thread-self/schedstat`):
/// unlike wall-clock time it does not count time other processes held the core.
fn thread_cpu_ns() -> Option<u64> {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// CPU time of the whole process, all threads, in ns (Linux `/proc/self/stat`,
/// clock-tick resolution).
fn process_cpu_ns() -> Option<u64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are the
    // 14th and 15th fields of the line.
    let rest = stat.rsplit_once(')')?.1;
    let mut fields = rest.split_whitespace().skip(11);
    let utime: u64 = fields.next()?.parse().ok()?;
    let stime: u64 = fields.next()?.parse().ok()?;
    // SAFETY: sysconf has no preconditions.
    let ticks = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    (ticks > 0).then(|| (utime + stime) * 1_000_000_000 / ticks as u64)
}

/// Steps a [`VecEnv`] of `n` environments on `threads` threads for about
/// `total` environment steps, replaying `targets` in every environment.
fn bench_vec_env(
    spec: &TaskSpec,
    seed: u64,
    targets: &[Vec<f32>],
    n: usize,
    threads: usize,
    total: usize,
) -> anyhow::Result<VecEnvStats> {
    anyhow::ensure!(!targets.is_empty(), "no recorded targets to replay");
    let envs = (0..n)
        .map(|_| Env::new(spec.clone()))
        .collect::<Result<Vec<_>, _>>()?;
    let mut vec = VecEnv::new(envs, threads)?;
    for r in vec.map(|_, env| env.reset(seed).map(|_| ())) {
        r?;
    }
    let mut cursor = vec![0usize; n];
    let batches = total.div_ceil(n).max(1);
    let mut batch_ns = Vec::with_capacity(batches);
    let cpu0 = process_cpu_ns();
    let start = Instant::now();
    for _ in 0..batches {
        let actions: Vec<Vec<f32>> = cursor.iter().map(|&c| targets[c].to_vec()).collect();
        let t = Instant::now();
        let steps = vec.step(&actions);
        batch_ns.push(t.elapsed().as_nanos() as u64);
        let mut ended = vec![false; n];
        for (i, step) in steps.into_iter().enumerate() {
            cursor[i] += 1;
            ended[i] = step?.done || cursor[i] >= targets.len();
        }
        if ended.iter().any(|&e| e) {
            for r in vec.map(|i, env| {
                if ended[i] {
                    env.reset(seed).map(|_| ())
                } else {
                    Ok(())
                }
            }) {
                r?;
            }
            for (c, e) in cursor.iter_mut().zip(&ended) {
                if *e {
                    *c = 0;
                }
            }
        }
    }
    let wall_s = start.elapsed().as_secs_f64();
    let cpu_s = cpu0
        .zip(process_cpu_ns())
        .map(|(a, b)| b.saturating_sub(a) as f64 / 1e9);
    let env_steps = batches * n;
    Ok(VecEnvStats {
        envs: n,
        threads,
        env_steps,
        wall_s,
        steps_per_s: env_steps as f64 / wall_s.max(1e-9),
        steps_per_cpu_s: cpu_s.filter(|c| *c > 0.0).map(|c| env_steps as f64 / c),
        batch_step_us: Micros::from_nanos(&mut batch_ns),
    })
}

fn stats(threads: usize, wall_s: f64, episodes: &[Episode]) -> RunStats {
    let steps: usize = episodes.iter().map(|e| e.steps).sum();
    let mut ns: Vec<u64> = episodes
        .iter()
        .flat_map(|e| e.step_ns.iter().copied())
        .collect();
    let step_total: u64 = ns.iter().sum();
    let step_us = Micros::from_nanos(&mut ns);
    let n = episodes.len().max(1) as f64;
    let steps_per_s = steps as f64 / wall_s.max(1e-9);
    let cpu_s = episodes
        .iter()
        .map(|e| e.cpu_ns.map(|n| n as f64 / 1e9))
        .sum::<Option<f64>>();
    RunStats {
        cpu_s,
        steps_per_cpu_s: cpu_s.filter(|c| *c > 0.0).map(|c| steps as f64 / c),
        threads,
        episodes: episodes.len(),
        successes: episodes.iter().filter(|e| e.success).count(),
        steps,
        wall_s,
        steps_per_s,
        steps_per_s_per_core: steps_per_s / threads as f64,
        step_us,
        env_step_only_steps_per_s: if step_us.mean > 0.0 {
            1e6 / step_us.mean
        } else {
            0.0
        },
        step_share: step_total as f64 / 1e9 / (wall_s * threads as f64).max(1e-9),
        reset_ms_mean: episodes.iter().map(|e| e.reset_ns as f64).sum::<f64>() / n / 1e6,
        expert_us_mean: episodes.iter().map(|e| e.expert_ns as f64).sum::<f64>()
            / steps.max(1) as f64
            / 1e3,
    }
}

/// The episode file the MuJoCo script reads.
#[derive(Debug, Serialize)]
struct EpisodeFile<'a> {
    task: &'a str,
    seed: u64,
    dt: f32,
    action_joints: Vec<&'static str>,
    couplings: Vec<(&'static str, &'static str, f64)>,
    home: Vec<f32>,
    cube_start: [f32; 3],
    cube_side: f32,
    cube_mass: f32,
    friction: f32,
    box_side: f32,
    boxes: &'a [[f32; 3]],
    rest_height: f32,
    lift_height: f32,
    target_xy: Option<[[f32; 2]; 2]>,
    targets: &'a [Vec<f32>],
}

/// The Python interpreter to run the MuJoCo script with.
fn python(args: &SimArgs) -> PathBuf {
    super::bench_python(args.python.as_deref())
}

/// Checks that `python` imports `mujoco` before any long run starts.
fn check_mujoco(py: &Path) -> anyhow::Result<String> {
    let out = Command::new(py)
        .args(["-c", "import mujoco, numpy; print(mujoco.__version__)"])
        .output()
        .with_context(|| {
            format!(
                "running {} for the MuJoCo peer (pass --python PATH, or --skip-mujoco)",
                py.display()
            )
        })?;
    anyhow::ensure!(
        out.status.success(),
        "{} cannot import mujoco (install it: python3 -m venv build/venv-bench && \
         build/venv-bench/bin/pip install -r bench/requirements-bench.txt; or pass --skip-mujoco)",
        py.display()
    );
    Ok(String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// The MuJoCo peer of one task: `bench/mujoco_sim.py`, the URDF and the
/// episode to replay, written to a temporary directory that is removed
/// when the peer is dropped.
struct MujocoPeer {
    dir: PathBuf,
    python: PathBuf,
}

impl MujocoPeer {
    /// Writes the script, the URDF and the episode (`env`'s scene after its
    /// reset to `seed`, and `targets`).
    fn new(
        args: &SimArgs,
        spec: &TaskSpec,
        env: &Env,
        seed: u64,
        targets: &[Vec<f32>],
    ) -> anyhow::Result<Self> {
        let dir = std::env::temp_dir().join(format!(
            "dexbridge-bench-sim-{}-{}",
            std::process::id(),
            spec.kind.name()
        ));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        // From here on, dropping the peer removes the directory.
        let peer = MujocoPeer {
            dir,
            python: python(args),
        };
        let urdf = peer.dir.join("ur5_adapt_hand.urdf");
        let script = peer.dir.join("mujoco_sim.py");
        let episode = peer.dir.join("episode.json");
        std::fs::write(&urdf, URDF).with_context(|| format!("writing {}", urdf.display()))?;
        std::fs::write(&script, MUJOCO_SCRIPT)
            .with_context(|| format!("writing {}", script.display()))?;
        let c = env.cube_start();
        let file = EpisodeFile {
            task: spec.kind.name(),
            seed,
            dt: task::CONTROL_DT,
            action_joints: joints::action_joints().collect(),
            couplings: COUPLINGS
                .iter()
                .map(|c| (c.follower, c.leader, c.ratio))
                .collect(),
            home: spec.home.clone(),
            cube_start: [c.x, c.y, c.z],
            cube_side: task::CUBE_SIDE,
            cube_mass: task::CUBE_MASS,
            friction: FRICTION,
            box_side: task::BOX_SIDE,
            boxes: &spec.boxes,
            rest_height: spec.rest_height(),
            lift_height: spec.lift_height,
            target_xy: (spec.kind == TaskKind::PickPlace).then_some(spec.target_xy),
            targets,
        };
        std::fs::write(&episode, serde_json::to_vec(&file)?)
            .with_context(|| format!("writing {}", episode.display()))?;
        Ok(peer)
    }

    /// Replays the episode `repeats` times in MuJoCo, and times the solver
    /// variants too when `variants` is set.
    fn run(&self, repeats: usize, variants: bool) -> anyhow::Result<MujocoStats> {
        let mut cmd = Command::new(&self.python);
        cmd.arg(self.dir.join("mujoco_sim.py"))
            .arg("--urdf")
            .arg(self.dir.join("ur5_adapt_hand.urdf"))
            .arg("--episode")
            .arg(self.dir.join("episode.json"))
            .arg("--repeats")
            .arg(repeats.to_string());
        if !variants {
            cmd.arg("--no-variants");
        }
        let out = cmd.output().with_context(|| {
            format!(
                "running {} (pass --python or --skip-mujoco)",
                self.python.display()
            )
        })?;
        if !out.status.success() {
            let err = String::from_utf8_lossy(&out.stderr);
            let last = err
                .lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .unwrap_or("no output");
            anyhow::bail!(
                "the MuJoCo peer failed ({} with {}): {last}",
                out.status,
                self.python.display()
            );
        }
        serde_json::from_slice::<MujocoStats>(&out.stdout)
            .context("reading the MuJoCo script's JSON output")
    }
}

impl Drop for MujocoPeer {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Our replays and MuJoCo's of the same episode, in `args.rounds` rounds of
/// MuJoCo's replays then ours; `first` is MuJoCo's first round, already run.
fn compare_replays(
    args: &SimArgs,
    peer: &MujocoPeer,
    first: &MujocoStats,
    env: &mut Env,
    seed: u64,
    targets: &[Vec<f32>],
) -> anyhow::Result<ReplayComparison> {
    let mut rounds = Vec::with_capacity(args.rounds);
    let mut all_ns = Vec::new();
    for r in 0..args.rounds {
        let theirs = if r == 0 {
            first.steps_per_cpu_s
        } else {
            peer.run(args.mujoco_repeats, false)?.steps_per_cpu_s
        }
        .context("the MuJoCo peer reported no CPU time")?;
        let (steps, busy_ns, step_ns) = replay_targets(env, seed, targets, args.mujoco_repeats)?;
        all_ns.extend(step_ns);
        let ours = steps as f64 / (busy_ns as f64 / 1e9).max(1e-9);
        rounds.push(ReplayRound {
            ours_steps_per_cpu_s: ours,
            mujoco_steps_per_cpu_s: theirs,
            ratio: ours / theirs.max(1e-9),
        });
    }
    let pick = |f: fn(&ReplayRound) -> f64| median(&rounds.iter().map(f).collect::<Vec<_>>());
    Ok(ReplayComparison {
        replays_per_round: args.mujoco_repeats,
        ours_step_us: Micros::from_nanos(&mut all_ns),
        ours_steps_per_cpu_s: pick(|r| r.ours_steps_per_cpu_s),
        mujoco_steps_per_cpu_s: pick(|r| r.mujoco_steps_per_cpu_s),
        ratio_cpu: pick(|r| r.ratio),
        rounds,
    })
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}

/// Measures one task.
fn bench_task(
    args: &SimArgs,
    kind: TaskKind,
    threads: usize,
    bar: &indicatif::ProgressBar,
) -> anyhow::Result<TaskReport> {
    let spec = TaskSpec::new(kind);
    let mut env = Env::new(spec.clone()).with_context(|| format!("building the {kind} scene"))?;

    // One thread, on this thread.
    bar.set_message(format!("{kind}, 1 thread"));
    let start = Instant::now();
    let mut single = Vec::with_capacity(args.episodes);
    for i in 0..args.episodes {
        let seed = episode_seed(args.seed, i);
        let ep = timed_episode(&mut env, seed, i == 0)
            .with_context(|| format!("{kind} episode {i} (seed {seed})"))?;
        single.push(ep);
        bar.inc(1);
    }
    let single_stats = stats(1, start.elapsed().as_secs_f64(), &single);

    // All threads: each worker owns an environment and runs whole episodes.
    bar.set_message(format!("{kind}, {threads} threads"));
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("starting worker threads")?;
    let n = args.episodes * threads;
    let start = Instant::now();
    let parallel: Vec<Episode> = par_episodes(&pool, &spec, 0..n, |env, i| {
        let seed = episode_seed(args.seed, i);
        let ep = timed_episode(env, seed, false)
            .with_context(|| format!("{kind} episode {i} (seed {seed})"))?;
        bar.inc(1);
        Ok::<_, anyhow::Error>(ep)
    })?;
    let parallel_stats = stats(threads, start.elapsed().as_secs_f64(), &parallel);

    // The first single-thread episode, replayed in MuJoCo.
    let first = &single[0];
    let seed0 = episode_seed(args.seed, 0);
    let replayed_episode = ReplayedEpisode {
        seed: seed0,
        steps: first.steps,
        success: first.success,
        max_cube_height: first.max_cube_height,
    };
    let (mujoco, replay) = if args.skip_mujoco {
        (None, None)
    } else {
        bar.set_message(format!("{kind}, MuJoCo"));
        let targets = first.targets.as_deref().unwrap_or(&[]);
        // The scene of that episode (cube placement) comes from its reset.
        env.reset(seed0)
            .with_context(|| format!("resetting {kind} for MuJoCo"))?;
        let peer = MujocoPeer::new(args, &spec, &env, seed0, targets)
            .with_context(|| format!("{kind}: writing the MuJoCo episode"))?;
        let stats = peer
            .run(args.mujoco_repeats, true)
            .with_context(|| format!("{kind}"))?;
        bar.set_message(format!("{kind}, replays against MuJoCo"));
        let replay = compare_replays(args, &peer, &stats, &mut env, seed0, targets)
            .with_context(|| format!("{kind}: replaying against MuJoCo"))?;
        (Some(stats), Some(replay))
    };
    let sizes: &[usize] = if args.skip_vec_env {
        &[]
    } else {
        &args.vec_envs
    };
    let mut vec_env = Vec::with_capacity(sizes.len());
    for &n in sizes {
        bar.set_message(format!("{kind}, VecEnv of {n}"));
        let targets = first.targets.as_deref().unwrap_or(&[]);
        vec_env.push(
            bench_vec_env(&spec, seed0, targets, n, threads, args.vec_steps)
                .with_context(|| format!("{kind}: VecEnv of {n}"))?,
        );
    }
    let ratio_vs_mujoco = mujoco
        .as_ref()
        .filter(|m| m.steps_per_s > 0.0)
        .map(|m| single_stats.env_step_only_steps_per_s / m.steps_per_s);
    let ratio_vs_mujoco_p50 = mujoco
        .as_ref()
        .filter(|m| m.step_us.p50 > 0.0 && single_stats.step_us.p50 > 0.0)
        .map(|m| m.step_us.p50 / single_stats.step_us.p50);
    let ratio_vs_mujoco_cpu = replay.as_ref().map(|r| r.ratio_cpu);
    Ok(TaskReport {
        task: kind,
        single_thread: single_stats,
        all_threads: parallel_stats,
        mujoco,
        replay,
        ratio_vs_mujoco,
        ratio_vs_mujoco_p50,
        ratio_vs_mujoco_cpu,
        replayed_episode,
        vec_env,
    })
}

/// Runs `dexbridge bench sim`.
pub fn run(args: SimArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.episodes > 0, "--episodes must be at least 1");
    anyhow::ensure!(
        args.mujoco_repeats > 0,
        "--mujoco-repeats must be at least 1"
    );
    anyhow::ensure!(args.rounds > 0, "--rounds must be at least 1");
    anyhow::ensure!(
        args.vec_envs.iter().all(|&n| n > 0),
        "--vec-envs sizes must be at least 1"
    );
    let nproc = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let threads = if args.threads == 0 {
        nproc
    } else {
        args.threads
    };
    let asked = if args.tasks.is_empty() {
        vec![TaskKind::Lift, TaskKind::PickPlace]
    } else {
        args.tasks.clone()
    };
    let mut tasks: Vec<TaskKind> = Vec::new();
    for t in asked {
        if !tasks.contains(&t) {
            tasks.push(t);
        }
    }
    if !args.skip_mujoco {
        let version = check_mujoco(&python(&args))?;
        tracing::info!("MuJoCo {version} found");
    }
    let loadavg_1m = std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()));
    let bar = super::super::progress_bar(
        (tasks.len() * args.episodes * (1 + threads)) as u64,
        "episodes",
        args.json,
    );
    let mut reports = Vec::new();
    for &kind in &tasks {
        reports.push(bench_task(&args, kind, threads, &bar)?);
    }
    bar.finish_and_clear();
    let goal = reports
        .iter()
        .find(|r| r.task == TaskKind::PickPlace)
        .map(|r| {
            let per_core = r.all_threads.steps_per_s_per_core;
            // Per CPU-second where the OS reports it: a busy machine then does not
            // count against the simulator.
            let basis = r.all_threads.steps_per_cpu_s.unwrap_or(per_core);
            Goal {
                target_steps_per_s_per_core: GOAL_STEPS_PER_S_PER_CORE,
                measured_steps_per_s_per_core: per_core,
                measured_steps_per_cpu_s: r.all_threads.steps_per_cpu_s,
                env_step_only_steps_per_s: r.single_thread.env_step_only_steps_per_s,
                fraction_of_goal: basis / GOAL_STEPS_PER_S_PER_CORE,
                speedup_needed: (GOAL_STEPS_PER_S_PER_CORE / basis.max(1e-9)).max(1.0),
            }
        });
    let report = Report {
        machine: Machine {
            cpu: cpu_model(),
            nproc,
            loadavg_1m,
        },
        seed: args.seed,
        episodes: args.episodes,
        solver_iterations: SOLVER_ITERATIONS,
        control_dt: task::CONTROL_DT,
        tasks: reports,
        goal,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_text(&report);
    }
    Ok(())
}

fn print_text(r: &Report) {
    println!(
        "dexbridge bench sim on {} ({} cores, load {}), seed {}, {} episodes/thread, \
         {} solver iterations, dt {} s",
        r.machine.cpu,
        r.machine.nproc,
        r.machine
            .loadavg_1m
            .map(|l| format!("{l:.1}"))
            .unwrap_or_else(|| "?".into()),
        r.seed,
        r.episodes,
        r.solver_iterations,
        r.control_dt
    );
    for t in &r.tasks {
        println!("{}:", t.task);
        for s in [&t.single_thread, &t.all_threads] {
            println!(
                "  {:>2} thread(s): {:>6.0} steps/s, {:.0}/core, {} per CPU-second; \
                 Env::step mean {:.0} µs, p50 {:.0}, p99 {:.0} ({:.0}% of the time); \
                 reset {:.1} ms, expert {:.1} µs/step; {}/{} successes",
                s.threads,
                s.steps_per_s,
                s.steps_per_s_per_core,
                s.steps_per_cpu_s
                    .map(|v| format!("{v:.0}"))
                    .unwrap_or_else(|| "?".into()),
                s.step_us.mean,
                s.step_us.p50,
                s.step_us.p99,
                100.0 * s.step_share,
                s.reset_ms_mean,
                s.expert_us_mean,
                s.successes,
                s.episodes
            );
        }
        for v in &t.vec_env {
            println!(
                "  VecEnv of {:>2} on {} thread(s): {:>6.0} env steps/s, {} per CPU-second; \
                 batch step p50 {:.0} µs, p99 {:.0}",
                v.envs,
                v.threads,
                v.steps_per_s,
                v.steps_per_cpu_s
                    .map(|x| format!("{x:.0}"))
                    .unwrap_or_else(|| "?".into()),
                v.batch_step_us.p50,
                v.batch_step_us.p99
            );
        }
        match (&t.mujoco, t.ratio_vs_mujoco) {
            (Some(m), Some(ratio)) => println!(
                "  MuJoCo {}: {:.0} steps/s (step mean {:.1} µs, p50 {:.1}, p99 {:.1}); \
                 ours/MuJoCo = {:.3} by mean, {} by p50; \
                 cube lifted in MuJoCo: {} (max {:.3} m){}",
                m.mujoco_version,
                m.steps_per_s,
                m.step_us.mean,
                m.step_us.p50,
                m.step_us.p99,
                ratio,
                t.ratio_vs_mujoco_p50
                    .map(|v| format!("{v:.3}"))
                    .unwrap_or_else(|| "?".into()),
                m.lifted,
                m.max_cube_height,
                m.in_target
                    .map(|b| format!(", left in target: {b}"))
                    .unwrap_or_default()
            ),
            _ => println!("  MuJoCo: skipped"),
        }
        if let Some(p) = &t.replay {
            println!(
                "  the same episode replayed, {} rounds of {} replays each: ours {:.0} steps per \
                 CPU-second (Env::step p50 {:.0} µs), MuJoCo {:.0}; ours/MuJoCo per CPU-second \
                 = {:.3} (median of the rounds' {})",
                p.rounds.len(),
                p.replays_per_round,
                p.ours_steps_per_cpu_s,
                p.ours_step_us.p50,
                p.mujoco_steps_per_cpu_s,
                p.ratio_cpu,
                p.rounds
                    .iter()
                    .map(|r| format!("{:.2}", r.ratio))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
    }
    if let Some(g) = &r.goal {
        println!(
            "goal (pick-place, all threads): {:.0} steps/s/core ({} per CPU-second) vs {:.0} asked \
             = {:.0}% of the goal, {:.1}x to go; Env::step alone on one thread: {:.0} steps/s",
            g.measured_steps_per_s_per_core,
            g.measured_steps_per_cpu_s.map(|v| format!("{v:.0}")).unwrap_or_else(|| "?".into()),
            g.target_steps_per_s_per_core,
            100.0 * g.fraction_of_goal,
            g.speedup_needed,
            g.env_step_only_steps_per_s
        );
    }
}
