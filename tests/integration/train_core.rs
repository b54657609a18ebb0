//! Library-level tests of the trainers: BC learning, PPO learning on a toy
//! problem, BC-PPO = PPO at lambda_BC 0, checkpoints, evaluation,
//! HDF5 demos, and clear errors on bad input.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use candle_core::Device;
use dexbridge::sim::{Observation, TaskKind, TaskSpec};
use dexbridge::train::action::ActionSpec;
use dexbridge::train::bc::{env_actions, loss_and_grads, mean_actions, train_bc, BcRun};
use dexbridge::train::checkpoint;
use dexbridge::train::demos::{
    from_expert, load_hdf5, write_expert_dataset, DemoSet, DemoSource, Demos,
};
use dexbridge::train::env::{SimVecEnv, ToyEnv};
use dexbridge::train::eval::{evaluate_policy, EvalOutput};
use dexbridge::train::log::read_csv;
use dexbridge::train::model::{ActorCritic, Arch};
use dexbridge::train::policy::Policy;
use dexbridge::train::ppo::{train_ppo, PpoRun, PpoSummary};
use dexbridge::train::{
    default_obs_keys, Activation, BcConfig, BcLoss, PpoConfig, PpoLrSchedule, TrainError,
};

/// A small network on the thesis' observation and absolute targets at a
/// constant rate, which these tests' loss thresholds were set for.
fn small_bc(loss: BcLoss) -> BcConfig {
    BcConfig {
        loss,
        hidden: vec![128, 128],
        lr: 1e-3,
        batch_size: 128,
        epochs: 40,
        eval_every: 0,
        ..BcConfig::thesis()
    }
}

fn demos_of(set: DemoSet) -> Demos {
    Demos {
        valid: DemoSet::new(set.obs_dim, set.act_dim),
        train: set,
        source: DemoSource::default(),
        action_limits: None,
    }
}

fn expert_demos(episodes: usize) -> DemoSet {
    from_expert(
        &TaskSpec::new(TaskKind::Lift),
        &default_obs_keys(),
        episodes,
        3,
    )
    .unwrap()
}

fn bc_run(cfg: BcConfig, demos: Demos, out: &Path) -> BcRun {
    BcRun {
        cfg,
        spec: TaskSpec::new(TaskKind::Lift),
        demos,
        out: out.to_path_buf(),
        seed: 1,
        resume: false,
        device: Device::Cpu,
        stop: None,
    }
}

#[test]
fn mse_bc_drives_the_training_loss_down_tenfold() {
    let dir = tempfile::tempdir().unwrap();
    let set = expert_demos(2);
    assert!(set.len() > 200, "{} pairs", set.len());
    let s = train_bc(
        bc_run(small_bc(BcLoss::Mse), demos_of(set), dir.path()),
        &mut |_, _| {},
    )
    .unwrap();
    assert!(
        s.final_train_loss < s.initial_train_loss / 10.0,
        "loss {} -> {}",
        s.initial_train_loss,
        s.final_train_loss
    );
    assert!(dir.path().join("checkpoints/best.safetensors").is_file());
    assert!(dir.path().join("checkpoints/last.json").is_file());
    let log = std::fs::read_to_string(dir.path().join("log.csv")).unwrap();
    assert_eq!(log.lines().count(), 41, "header + one row per epoch");
    assert!(dir.path().join("curves.png").metadata().unwrap().len() > 1000);
}

#[test]
fn gradients_computed_in_blocks_equal_the_whole_batch_gradient() {
    let dev = Device::Cpu;
    let arch = Arch {
        obs_dim: 5,
        act_dim: 3,
        actor_hidden: vec![16, 16],
        critic_hidden: vec![],
        activation: Activation::Relu,
        init_std: 0.7,
        value_heads: 1,
    };
    let model = ActorCritic::new(&arch, 3, &dev).unwrap();
    let mut rng = dexbridge::train::nn::rng(5);
    let o =
        dexbridge::train::nn::matrix(dexbridge::train::nn::randn(&mut rng, 50), 5, &dev).unwrap();
    let a =
        dexbridge::train::nn::matrix(dexbridge::train::nn::randn(&mut rng, 30), 3, &dev).unwrap();
    for loss in [BcLoss::Mse, BcLoss::Mle] {
        let (l1, g1) = loss_and_grads(&model, loss, &o, &a, 1).unwrap();
        // 10 rows in blocks of 4, 4 and 2.
        let (l3, g3) = loss_and_grads(&model, loss, &o, &a, 3).unwrap();
        assert!(
            (l1 - l3).abs() < 1e-5 * l1.abs().max(1.0),
            "{loss:?}: {l1} vs {l3}"
        );
        for var in model.store.vars() {
            let (x, y) = match (g1.get(var.as_tensor()), g3.get(var.as_tensor())) {
                (Some(x), Some(y)) => (x.flatten_all().unwrap(), y.flatten_all().unwrap()),
                (None, None) => continue, // not in this loss (MSE: the log std)
                _ => panic!("{loss:?}: a gradient is missing on one side"),
            };
            let (x, y): (Vec<f32>, Vec<f32>) = (x.to_vec1().unwrap(), y.to_vec1().unwrap());
            let d = x
                .iter()
                .zip(&y)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f32::max);
            assert!(d < 1e-5, "{loss:?}: gradients differ by {d}");
        }
    }
}

#[test]
fn mle_bc_learns_and_shrinks_the_std() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = small_bc(BcLoss::Mle);
    cfg.epochs = 20;
    let s = train_bc(
        bc_run(cfg, demos_of(expert_demos(1)), dir.path()),
        &mut |_, _| {},
    )
    .unwrap();
    assert!(
        s.final_train_loss < s.initial_train_loss - 5.0,
        "{} -> {}",
        s.initial_train_loss,
        s.final_train_loss
    );
    let p = Policy::load(&dir.path().join("checkpoints/last.json")).unwrap();
    assert_eq!(p.meta.algorithm, "bc-mle");
    assert!(p.model.policy.std().unwrap().iter().all(|s| *s < 1.0));
}

#[test]
fn checkpoint_round_trip_gives_identical_actions() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = small_bc(BcLoss::Mle);
    cfg.epochs = 2;
    let set = expert_demos(1);
    let rows: Vec<f32> = set.obs[..set.obs_dim * 7].to_vec();
    train_bc(bc_run(cfg, demos_of(set), dir.path()), &mut |_, _| {}).unwrap();
    let (meta, model) = checkpoint::load(
        &dir.path().join("checkpoints/last.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    let a = mean_actions(&model, &meta.obs_norm, rows.clone()).unwrap();
    let p = Policy::load(dir.path()).unwrap();
    let b = p.mean_actions(rows.clone()).unwrap();
    assert_eq!(a, b);
    // A second save/load cycle keeps every bit.
    checkpoint::save(&dir.path().join("again"), "x", &model, &meta, None).unwrap();
    let p2 = Policy::load(&dir.path().join("again/x.json")).unwrap();
    assert_eq!(p2.mean_actions(rows).unwrap(), a);
    assert_eq!(p2.meta.obs_keys, default_obs_keys());
    assert_eq!(p2.meta.action.lower.len(), 21);
}

#[test]
fn default_bc_trains_prev_action_residuals_with_a_decaying_rate() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = BcConfig {
        hidden: vec![32, 32],
        epochs: 3,
        eval_every: 0,
        ..BcConfig::default()
    };
    let keys = cfg.obs_keys.clone();
    assert!(keys.iter().any(|k| k == "prev_action"));
    let set = from_expert(&TaskSpec::new(TaskKind::Lift), &keys, 1, 3).unwrap();
    let s = train_bc(bc_run(cfg, demos_of(set), dir.path()), &mut |_, _| {}).unwrap();
    assert!(s.final_train_loss < s.initial_train_loss, "{s:?}");
    let lrs = log_column(dir.path(), "lr");
    assert_eq!(lrs.len(), 3);
    assert!(
        (lrs[0] - 1e-3).abs() < 1e-12 && (lrs[2] - 1e-5).abs() < 1e-12,
        "{lrs:?}"
    );
    let p = Policy::load(dir.path()).unwrap();
    assert_eq!(p.meta.algorithm, "bc-mse");
}

#[test]
fn a_chunking_bc_checkpoint_predicts_next_actions_and_acts_one_step_at_a_time() {
    // Chunk targets: each step's action and the next, the episode's last
    // repeated past its end.
    let mut set = DemoSet::new(1, 1);
    set.push_episode("a", &[0.0; 3], &[1.0, 2.0, 3.0]).unwrap();
    set.push_episode("b", &[0.0; 2], &[4.0, 5.0]).unwrap();
    let c = set.chunked(2);
    assert_eq!((c.len(), c.act_dim), (5, 2));
    assert_eq!(
        c.actions,
        vec![1.0, 2.0, 2.0, 3.0, 3.0, 3.0, 4.0, 5.0, 5.0, 5.0]
    );
    assert_eq!(c.obs, set.obs);

    let dir = tempfile::tempdir().unwrap();
    let (ws, demos, _, _) = small_bc_checkpoint(dir.path());
    let p = Policy::load(&ws).unwrap();
    assert_eq!(p.meta.chunk, 3);
    assert_eq!(p.meta.arch.act_dim, 3 * demos.act_dim);
    // The checkpoint (standardisation and the residual base of every
    // chunked action folded in) acts as the model it was trained as.
    let limits = p.meta.action.limits();
    let transform = p.meta.action_transform(&limits).unwrap();
    let unfolded = transform.unfold(&p.model, &p.meta.obs_norm).unwrap();
    let rows = demos.obs[..10 * demos.obs_dim].to_vec();
    let trained = env_actions(&unfolded, &p.meta.obs_norm, &transform, rows.clone()).unwrap();
    let folded = p.mean_actions(rows).unwrap();
    assert_eq!(trained.len(), 10 * 3 * demos.act_dim);
    let diff = trained
        .iter()
        .zip(&folded)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(diff < 1e-4, "folded chunks differ by {diff}");
    // Evaluated, it takes one (ensembled) action per step.
    let mut spec = TaskSpec::new(TaskKind::Lift);
    spec.max_steps = 30;
    let r = evaluate_policy(&p, &spec, 2, 5, 1, EvalOutput::default()).unwrap();
    assert_eq!(r.success.episodes, 2);
    assert!(r.episodes.iter().all(|e| e.steps == 30), "{:?}", r.episodes);
}

/// A small MSE BC policy trained `epochs` on one expert demo in `dir`, and
/// the lift task cut to `max_steps`.
fn small_lift_policy(dir: &Path, epochs: usize, max_steps: usize) -> (Policy, TaskSpec) {
    let mut cfg = small_bc(BcLoss::Mse);
    cfg.epochs = epochs;
    train_bc(bc_run(cfg, demos_of(expert_demos(1)), dir), &mut |_, _| {}).unwrap();
    let mut spec = TaskSpec::new(TaskKind::Lift);
    spec.max_steps = max_steps;
    (Policy::load(dir).unwrap(), spec)
}

#[test]
fn eval_is_deterministic_for_a_seed() {
    let dir = tempfile::tempdir().unwrap();
    let (p, spec) = small_lift_policy(dir.path(), 3, 120);
    let a = evaluate_policy(&p, &spec, 3, 9, 1, EvalOutput::default()).unwrap();
    let b = evaluate_policy(&p, &spec, 3, 9, 2, EvalOutput::default()).unwrap();
    assert_eq!(a.success, b.success);
    assert_eq!(a.failures, b.failures);
    for (x, y) in a.episodes.iter().zip(&b.episodes) {
        assert_eq!(
            (x.seed, x.steps, x.success, x.max_cube_height),
            (y.seed, y.steps, y.success, y.max_cube_height)
        );
    }
    assert_eq!(a.success.episodes, 3);
    assert!(a.mean_length > 0.0 && a.mean_length <= 120.0);
    // Recorded, the same rollouts land in a new dataset, failures tagged;
    // an existing file is refused.
    let out = dir.path().join("rollouts.h5");
    let c = evaluate_policy(&p, &spec, 3, 9, 1, EvalOutput::record(&out)).unwrap();
    assert_eq!(c.failures, a.failures);
    let ds = dexbridge_datasets::Dataset::open(&out).unwrap();
    let info = dexbridge_datasets::curation::info(&ds).unwrap();
    assert_eq!(info.episodes, 3);
    let steps: usize = a.episodes.iter().map(|e| e.steps).sum();
    assert_eq!(info.steps, steps as u64);
    let failed = a.episodes.iter().filter(|e| !e.success).count();
    let tagged: usize = info
        .tags
        .iter()
        .filter(|(t, _)| t.starts_with("failure:"))
        .map(|(_, n)| *n)
        .sum();
    assert_eq!(tagged, failed, "{:?}", info.tags);
    let again = evaluate_policy(&p, &spec, 3, 9, 1, EvalOutput::record(&out)).unwrap_err();
    assert!(again.to_string().contains("already exists"), "{again}");
}

/// Counts what `evaluate` hands a watcher.
#[derive(Default)]
struct Watched {
    resets: Vec<(usize, u64)>,
    steps: Vec<usize>,
    ends: usize,
}

impl dexbridge::sim::watch::EpisodeWatch for Watched {
    fn reset(&mut self, episode: usize, seed: u64, _obs: &Observation, state: &[f32]) {
        assert!(!state.is_empty());
        self.resets.push((episode, seed));
    }
    fn step(
        &mut self,
        episode: usize,
        _seed: u64,
        _obs: &Observation,
        state: &[f32],
        step: &dexbridge::sim::Step,
    ) {
        assert!(!state.is_empty());
        self.steps.resize(self.steps.len().max(episode + 1), 0);
        self.steps[episode] += 1;
        self.ends += usize::from(step.done);
    }
}

#[test]
fn a_watched_evaluation_hands_over_every_reset_and_step_and_ends_the_same() {
    let dir = tempfile::tempdir().unwrap();
    let (p, spec) = small_lift_policy(dir.path(), 2, 40);
    let plain = evaluate_policy(&p, &spec, 3, 4, 1, EvalOutput::default()).unwrap();
    let mut w = Watched::default();
    let watched = evaluate_policy(
        &p,
        &spec,
        3,
        4,
        1,
        EvalOutput {
            record: None,
            watch: Some(&mut w),
        },
    )
    .unwrap();
    let seeds: Vec<u64> = (0..3)
        .map(|i| dexbridge::expert::episode_seed(4, i))
        .collect();
    assert_eq!(
        w.resets,
        seeds.iter().copied().enumerate().collect::<Vec<_>>()
    );
    let steps: Vec<usize> = watched.episodes.iter().map(|e| e.steps).collect();
    assert_eq!(w.steps, steps);
    assert_eq!(w.ends, 3);
    for (x, y) in plain.episodes.iter().zip(&watched.episodes) {
        assert_eq!((x.steps, x.success), (y.steps, y.success));
    }
}

fn toy_cfg() -> PpoConfig {
    PpoConfig {
        num_envs: 16,
        steps_per_env: 8,
        iterations: 12,
        actor_hidden: vec![32, 32],
        critic_hidden: vec![32, 32],
        lr: 1e-3,
        normalize_obs: false,
        save_every: 0,
        ..PpoConfig::default()
    }
}

fn toy_run(cfg: PpoConfig, out: &Path, demos: Option<(DemoSet, DemoSource)>) -> PpoRun<ToyEnv> {
    PpoRun {
        cfg,
        env: ToyEnv::new(16, 8, 5),
        spec: None,
        action: ActionSpec {
            names: vec!["a".into()],
            lower: vec![-1.0],
            upper: vec![1.0],
            arm: Default::default(),
        },
        demos,
        out: out.to_path_buf(),
        seed: 11,
        resume: false,
        device: Device::Cpu,
        stop: None,
    }
}

#[test]
fn ppo_raises_the_return_on_a_toy_problem() {
    let dir = tempfile::tempdir().unwrap();
    let s = train_ppo(toy_run(toy_cfg(), dir.path(), None), &mut |_, _| {}).unwrap();
    let r: Vec<f64> = s.mean_returns.iter().map(|r| r.unwrap()).collect();
    let first = (r[0] + r[1]) / 2.0;
    let last = (r[r.len() - 1] + r[r.len() - 2]) / 2.0;
    eprintln!("toy PPO mean returns: {r:?}");
    assert!(last > first + 1.0, "returns {r:?}");
}

fn toy_demos() -> (DemoSet, DemoSource) {
    let mut d = DemoSet::new(2, 1);
    let obs: Vec<f32> = (0..64).flat_map(|i| [i as f32 / 40.0 - 0.8, 0.0]).collect();
    let act: Vec<f32> = (0..64).map(|i| i as f32 / 40.0 - 0.8).collect();
    d.push_episode("demo_0", &obs, &act).unwrap();
    (d, DemoSource::default())
}

fn weights(dir: &Path) -> Vec<(String, Vec<f32>)> {
    let (_, m) = checkpoint::load(&dir.join("checkpoints/last.json"), &Device::Cpu).unwrap();
    m.store
        .entries()
        .iter()
        .map(|(n, v)| {
            (
                n.clone(),
                v.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
            )
        })
        .collect()
}

#[test]
fn bc_ppo_with_zero_lambda_takes_the_same_step_as_ppo() {
    let mut cfg = toy_cfg();
    cfg.iterations = 1;
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    train_ppo(toy_run(cfg.clone(), a.path(), None), &mut |_, _| {}).unwrap();
    let mut zero = cfg.clone();
    zero.bc_coef = 0.0;
    zero.bc_batch_size = 16;
    train_ppo(
        toy_run(zero.clone(), b.path(), Some(toy_demos())),
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(weights(a.path()), weights(b.path()));
    let mut some = zero;
    some.bc_coef = 0.5;
    train_ppo(toy_run(some, c.path(), Some(toy_demos())), &mut |_, _| {}).unwrap();
    assert_ne!(weights(a.path()), weights(c.path()));
    let log = std::fs::read_to_string(c.path().join("log.csv")).unwrap();
    let row = log.lines().nth(1).unwrap();
    assert!(
        row.split(',').nth(7).is_some_and(|v| !v.is_empty()),
        "bc_loss logged: {row}"
    );
}

#[test]
fn bc_ppo_with_the_mse_loss_leaves_the_std_to_ppo() {
    // One gradient step, unclipped, so the std's update is PPO's alone
    // unless the BC term reaches it.
    let mut cfg = toy_cfg();
    cfg.iterations = 1;
    cfg.epochs = 1;
    cfg.mini_batches = 1;
    cfg.max_grad_norm = 0.0;
    cfg.bc_batch_size = 16;
    let dirs: Vec<_> = (0..3).map(|_| tempfile::tempdir().unwrap()).collect();
    train_ppo(toy_run(cfg.clone(), dirs[0].path(), None), &mut |_, _| {}).unwrap();
    for (loss, dir) in [(BcLoss::Mse, &dirs[1]), (BcLoss::Mle, &dirs[2])] {
        let mut c = cfg.clone();
        c.bc_coef = 0.5;
        c.bc_loss = loss;
        train_ppo(toy_run(c, dir.path(), Some(toy_demos())), &mut |_, _| {}).unwrap();
    }
    let log_std = |dir: &Path| {
        weights(dir)
            .into_iter()
            .find(|(name, _)| name == "actor.log_std")
            .map(|(_, v)| v)
            .unwrap()
    };
    let (ppo, mse, mle) = (
        log_std(dirs[0].path()),
        log_std(dirs[1].path()),
        log_std(dirs[2].path()),
    );
    assert_eq!(ppo, mse, "the MSE term does not move the std");
    assert_ne!(ppo, mle, "the MLE term does");
    assert_ne!(
        weights(dirs[0].path()),
        weights(dirs[1].path()),
        "the MSE term moves the mean"
    );
}

#[test]
fn bc_ppo_lambda_decays_and_warm_start_loads_the_actor() {
    let dir = tempfile::tempdir().unwrap();
    // A "BC checkpoint" for the toy problem: a 2-32-32-1 actor.
    let arch = Arch {
        obs_dim: 2,
        act_dim: 1,
        actor_hidden: vec![32, 32],
        critic_hidden: vec![],
        activation: Activation::Elu,
        init_std: 1.0,
        value_heads: 1,
    };
    let bc = ActorCritic::new(&arch, 99, &Device::Cpu).unwrap();
    let meta = checkpoint::CheckpointMeta {
        algorithm: "bc-mle".into(),
        code_version: "test".into(),
        created_unix: 0,
        task: "toy".into(),
        obs_keys: vec![],
        arch,
        obs_norm: dexbridge::train::nn::ObsNorm::new(2, false),
        action: ActionSpec {
            names: vec!["a".into()],
            lower: vec![-1.0],
            upper: vec![1.0],
            arm: Default::default(),
        },
        dataset: None,
        hyper_parameters: serde_json::Value::Null,
        seed: 0,
        progress: Default::default(),
        action_norm: None,
        chunk: 1,
        sim_revision: None,
    };
    let ws = checkpoint::save(&dir.path().join("bc"), "best", &bc, &meta, None).unwrap();
    let mut cfg = toy_cfg();
    cfg.iterations = 3;
    cfg.bc_coef = 0.4;
    cfg.bc_coef_decay = 0.5;
    cfg.bc_passes_per_iteration = Some(1.0);
    cfg.warm_start = Some(ws.display().to_string());
    cfg.epochs = 1;
    cfg.mini_batches = 1;
    cfg.lr = 1e-12; // with a fixed schedule the actor barely moves from the warm start
    cfg.schedule = PpoLrSchedule::Fixed;
    let out = dir.path().join("run");
    train_ppo(toy_run(cfg, &out, Some(toy_demos())), &mut |_, _| {}).unwrap();
    let log = std::fs::read_to_string(out.join("log.csv")).unwrap();
    let coefs: Vec<f64> = log
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(8).unwrap().parse().unwrap())
        .collect();
    assert_eq!(coefs, vec![0.4, 0.2, 0.1]);
    let w = weights(&out);
    let bc_w: Vec<f32> = bc.store.entries()[0]
        .1
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let diff: f32 = w[0]
        .1
        .iter()
        .zip(&bc_w)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(diff < 1e-6, "warm-started actor moved by {diff}");
}

/// A small BC run on lift (BC's defaults: standardised actions relative to
/// prev_action in chunks of 3, folded into the checkpoint): its best
/// checkpoint and demos.
fn small_bc_checkpoint(dir: &Path) -> (PathBuf, DemoSet, TaskSpec, Vec<String>) {
    let spec = TaskSpec::new(TaskKind::Lift);
    let keys = dexbridge::train::bc_obs_keys();
    let set = from_expert(&spec, &keys, 2, 3).unwrap();
    let bc_cfg = BcConfig {
        hidden: vec![32, 32],
        epochs: 2,
        eval_every: 0,
        chunk: 3,
        ..BcConfig::default()
    };
    let mut bc = bc_run(bc_cfg, demos_of(set.clone()), &dir.join("bc"));
    bc.spec = spec.clone();
    train_bc(bc, &mut |_, _| {}).unwrap();
    (dir.join("bc/checkpoints/best.json"), set, spec, keys)
}

/// Runs BC-PPO from the warm start `ws` with `cfg` into `out` and returns
/// the largest difference between its saved policy's actions and BC's on
/// the first demo states.
fn bc_ppo_drift_from_bc(
    ws: &Path,
    set: &DemoSet,
    spec: &TaskSpec,
    cfg: PpoConfig,
    out: &Path,
) -> f32 {
    let keys = cfg.obs_keys.clone();
    let env = SimVecEnv::new(spec, cfg.num_envs, &keys, 4, 1).unwrap();
    let action = env.action_spec();
    let s = train_ppo(
        PpoRun {
            cfg,
            env,
            spec: Some(spec.clone()),
            action,
            demos: Some((set.clone(), DemoSource::default())),
            out: out.to_path_buf(),
            seed: 4,
            resume: false,
            device: Device::Cpu,
            stop: None,
        },
        &mut |_, _| {},
    )
    .unwrap();
    assert!(s.mean_rewards[0].is_finite());
    let bc_policy = Policy::load(ws).unwrap();
    let ppo_policy = Policy::load(&out.join("checkpoints/last.json")).unwrap();
    assert_eq!(
        ppo_policy.meta.arch.actor_hidden,
        bc_policy.meta.arch.actor_hidden
    );
    // BC-PPO keeps BC's action chunks.
    assert_eq!(ppo_policy.meta.chunk, bc_policy.meta.chunk);
    assert_eq!(
        ppo_policy.meta.arch.act_dim,
        set.act_dim * bc_policy.meta.chunk
    );
    let rows = set.obs[..20 * set.obs_dim].to_vec();
    let a = bc_policy.mean_actions(rows.clone()).unwrap();
    let b = ppo_policy.mean_actions(rows).unwrap();
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// BC-PPO settings for the warm-start tests: a tiny rollout, a fixed rate.
fn warm_bc_ppo(ws: &Path, keys: &[String], lr: f64) -> PpoConfig {
    PpoConfig {
        num_envs: 2,
        steps_per_env: 4,
        iterations: 1,
        epochs: 1,
        mini_batches: 1,
        lr,
        schedule: PpoLrSchedule::Fixed,
        obs_keys: keys.to_vec(),
        warm_start: Some(ws.display().to_string()),
        bc_coef: 0.5,
        ..PpoConfig::bc_ppo()
    }
}

#[test]
fn a_warm_start_from_a_residual_bc_checkpoint_acts_as_bc_does() {
    // BC-PPO trains BC's network unfolded and must start from, and save,
    // the very policy BC saved.
    let dir = tempfile::tempdir().unwrap();
    let (ws, set, spec, keys) = small_bc_checkpoint(dir.path());
    let cfg = warm_bc_ppo(&ws, &keys, 1e-12);
    let diff = bc_ppo_drift_from_bc(&ws, &set, &spec, cfg, &dir.path().join("bc-ppo"));
    assert!(
        diff < 1e-4,
        "BC-PPO's saved policy differs from BC's by {diff}"
    );
}

#[test]
fn the_kl_anchor_holds_bc_ppo_near_the_bc_policy() {
    let dir = tempfile::tempdir().unwrap();
    let (ws, set, spec, keys) = small_bc_checkpoint(dir.path());
    let run = |anchor_coef: f64, name: &str| {
        let cfg = PpoConfig {
            iterations: 4,
            epochs: 2,
            bc_coef: 0.0,
            anchor_coef,
            ..warm_bc_ppo(&ws, &keys, 1e-2)
        };
        bc_ppo_drift_from_bc(&ws, &set, &spec, cfg, &dir.path().join(name))
    };
    let free = run(0.0, "free");
    let anchored = run(10.0, "anchored");
    assert!(
        free > 1e-3,
        "PPO alone moved the policy ({free}, anchored {anchored})"
    );
    assert!(
        anchored < 0.7 * free,
        "anchored drift {anchored} against {free} without the anchor"
    );
}

/// The values of column `name` in the run folder `run`'s log.csv, one per
/// iteration that logged it.
fn log_column(run: &Path, name: &str) -> Vec<f64> {
    read_csv(&run.join("log.csv"))
        .unwrap()
        .into_iter()
        .find(|(n, _)| n == name)
        .map(|(_, pts)| pts.into_iter().map(|(_, v)| v).collect())
        .unwrap_or_else(|| panic!("no {name} column"))
}

/// PPO on `spec` in the simulator, seed 4, its run folder `out`.
fn sim_ppo(spec: &TaskSpec, cfg: PpoConfig, out: &Path, resume: bool) -> PpoSummary {
    let env = SimVecEnv::new(spec, cfg.num_envs, &cfg.obs_keys, 4, cfg.threads).unwrap();
    let action = env.action_spec();
    train_ppo(
        PpoRun {
            cfg,
            env,
            spec: Some(spec.clone()),
            action,
            demos: None,
            out: out.to_path_buf(),
            seed: 4,
            resume,
            device: Device::Cpu,
            stop: None,
        },
        &mut |_, _| {},
    )
    .unwrap()
}

#[test]
fn ppo_runs_in_the_simulator_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let spec = TaskSpec::new(TaskKind::Lift);
    let cfg = PpoConfig {
        num_envs: 2,
        steps_per_env: 8,
        iterations: 2,
        actor_hidden: vec![32],
        critic_hidden: vec![32],
        threads: 2,
        ..PpoConfig::default()
    };
    let run = |cfg: PpoConfig, resume: bool| sim_ppo(&spec, cfg, dir.path(), resume);
    let s = run(cfg.clone(), false);
    assert_eq!(s.iterations, 2);
    assert!(s.mean_rewards.iter().all(|r| r.is_finite()));
    let mut more = cfg;
    more.iterations = 3;
    let s = run(more, true);
    assert_eq!(s.iterations, 3);
    assert_eq!(s.mean_rewards.len(), 1, "only the third iteration ran");
    let log = std::fs::read_to_string(dir.path().join("log.csv")).unwrap();
    assert_eq!(log.lines().count(), 4, "{log}");
    let meta = checkpoint::load_meta(&dir.path().join("checkpoints"), "last").unwrap();
    assert_eq!(meta.progress.env_steps, 3 * 2 * 8);
    assert_eq!(meta.algorithm, "ppo");
}

#[test]
fn the_linear_schedule_lowers_the_rate_every_iteration() {
    let dir = tempfile::tempdir().unwrap();
    let spec = TaskSpec::new(TaskKind::Lift);
    let cfg = PpoConfig {
        num_envs: 2,
        steps_per_env: 4,
        iterations: 4,
        actor_hidden: vec![16],
        critic_hidden: vec![16],
        lr: 1e-3,
        schedule: PpoLrSchedule::Linear,
        threads: 1,
        ..PpoConfig::default()
    };
    sim_ppo(&spec, cfg, dir.path(), false);
    let lr = log_column(dir.path(), "lr");
    let want = [1e-3, 7.5e-4, 5e-4, 2.5e-4];
    assert_eq!(lr.len(), want.len(), "{lr:?}");
    for (got, want) in lr.iter().zip(want) {
        assert!((got - want).abs() < 1e-12, "{lr:?}");
    }
}

#[test]
fn a_stop_request_saves_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let mut run = bc_run(small_bc(BcLoss::Mse), demos_of(expert_demos(1)), dir.path());
    run.stop = Some(Arc::new(AtomicBool::new(true)));
    let s = train_bc(run, &mut |_, _| {}).unwrap();
    assert!(s.interrupted);
    assert!(dir.path().join("checkpoints/last.safetensors").is_file());
}

#[test]
fn hdf5_demos_honour_the_split_and_bad_input_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("demos.h5");
    let mut spec = TaskSpec::new(TaskKind::Lift);
    spec.max_steps = 60;
    write_expert_dataset(&path, &spec, 4, 2, 0.25).unwrap();
    let d = load_hdf5(&path, &default_obs_keys(), "train", "valid", 0.0).unwrap();
    assert_eq!(d.train.episodes.len(), 3);
    assert_eq!(d.valid.episodes.len(), 1);
    assert!(d
        .train
        .episodes
        .iter()
        .all(|e| !d.valid.episodes.contains(e)));
    assert_eq!(d.train.obs_dim, 24);
    assert_eq!(d.train.len(), 180);
    assert!(d.train.actions.iter().all(|a| (-1.0..=1.0).contains(a)));
    // The same expert in memory gives the same pairs.
    let mem = from_expert(&spec, &default_obs_keys(), 4, 2).unwrap();
    let first = &d.train.episodes[0];
    let k: usize = first.trim_start_matches("demo_").parse().unwrap();
    let off: usize = mem.episode_len[..k].iter().sum();
    assert_eq!(d.train.obs_row(0), mem.obs_row(off));
    assert_eq!(d.train.action_row(0), mem.action_row(off));

    let e = load_hdf5(&path, &default_obs_keys(), "no_such_key", "", 0.0).unwrap_err();
    assert!(e.to_string().contains("no_such_key"), "{e}");
    let e = load_hdf5(&path, &["joint_torques".to_string()], "train", "", 0.0).unwrap_err();
    assert!(e.to_string().contains("joint_torques"), "{e}");
}

#[test]
fn idle_steps_are_left_out_of_the_demos_when_asked() {
    // The expert holds its targets still while the hand closes on the cube
    // and starts every leg slowly: those steps move no joint by 1 mrad.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("demos.h5");
    let mut spec = TaskSpec::new(TaskKind::Lift);
    spec.max_steps = 250;
    write_expert_dataset(&path, &spec, 4, 2, 0.25).unwrap();
    let ds = dexbridge_datasets::Dataset::open(&path).unwrap();
    let limits = ds.env_args().env_kwargs.action_layout.clone();
    let (mut moving, mut steps) = (0, 0);
    let episodes = ds.mask("train").unwrap().len();
    for name in ds.mask("train").unwrap() {
        let a = ds.read_key(name, "actions").unwrap();
        steps += a.rows();
        moving += 1
            + (1..a.rows())
                .filter(|&i| {
                    (0..a.cols).any(|j| {
                        let half = 0.5 * (limits.upper[j] - limits.lower[j]);
                        (a.row(i)[j] - a.row(i - 1)[j]).abs() * half >= 1e-3
                    })
                })
                .count();
    }
    drop(ds);
    let load = |idle| load_hdf5(&path, &default_obs_keys(), "train", "", idle).unwrap();
    let all = load(0.0);
    assert_eq!(all.train.len(), steps);
    let kept = load(1e-3);
    assert_eq!(kept.train.len(), moving);
    assert!(
        moving * 20 < steps * 19,
        "idle steps: {moving} of {steps} moved"
    );
    assert!(moving * 2 > steps, "most steps move: {moving} of {steps}");
    // Only each episode's first step survives a threshold nothing reaches.
    assert_eq!(load(10.0).train.len(), episodes);
    let cfg = BcConfig {
        idle_below: f32::NAN,
        ..BcConfig::default()
    };
    assert!(cfg
        .validate()
        .unwrap_err()
        .to_string()
        .contains("idle_below"));
    let cfg = BcConfig {
        ema_decay: 1.0,
        ..BcConfig::default()
    };
    assert!(cfg
        .validate()
        .unwrap_err()
        .to_string()
        .contains("ema_decay"));
}

#[test]
fn bad_input_gives_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    // Empty dataset.
    let e = train_bc(
        bc_run(
            small_bc(BcLoss::Mse),
            demos_of(DemoSet::new(24, 21)),
            dir.path(),
        ),
        &mut |_, _| {},
    )
    .unwrap_err();
    assert!(matches!(e, TrainError::Empty(_)), "{e}");
    // Demos of the wrong width for the task's observation keys.
    let mut narrow = DemoSet::new(5, 21);
    narrow
        .push_episode("demo_0", &[0.0; 10], &[0.0; 42])
        .unwrap();
    let e = train_bc(
        bc_run(small_bc(BcLoss::Mse), demos_of(narrow), dir.path()),
        &mut |_, _| {},
    )
    .unwrap_err();
    assert!(matches!(e, TrainError::Dimension(_)), "{e}");
    assert!(e.to_string().contains("24"), "{e}");
    // A checkpoint whose input width does not fit the task.
    let arch = Arch {
        obs_dim: 10,
        act_dim: 21,
        actor_hidden: vec![8],
        critic_hidden: vec![],
        activation: Activation::Relu,
        init_std: 1.0,
        value_heads: 1,
    };
    let model = ActorCritic::new(&arch, 0, &Device::Cpu).unwrap();
    let meta = checkpoint::CheckpointMeta {
        algorithm: "bc-mse".into(),
        code_version: "test".into(),
        created_unix: 0,
        task: "lift".into(),
        obs_keys: default_obs_keys(),
        arch,
        obs_norm: dexbridge::train::nn::ObsNorm::new(10, false),
        action: ActionSpec::from_limits(
            &dexbridge_robot::joints::UR5_ADAPT_HAND,
            &[[-1.0, 1.0]; 21],
        ),
        dataset: None,
        hyper_parameters: serde_json::Value::Null,
        seed: 0,
        progress: Default::default(),
        action_norm: None,
        chunk: 1,
        sim_revision: None,
    };
    checkpoint::save(dir.path(), "odd", &model, &meta, None).unwrap();
    let p = Policy::load(&dir.path().join("odd.json")).unwrap();
    let e = evaluate_policy(
        &p,
        &TaskSpec::new(TaskKind::Lift),
        1,
        0,
        1,
        EvalOutput::default(),
    )
    .unwrap_err();
    assert!(
        e.to_string().contains("expects 10 observation values"),
        "{e}"
    );
    // A missing checkpoint and a bad file name.
    assert!(Policy::load(&dir.path().join("nothing.json")).is_err());
    let e = Policy::load(&dir.path().join("weights.bin")).err().unwrap();
    assert!(e.to_string().contains(".safetensors"), "{e}");
}

#[test]
fn folding_the_action_standardisation_is_exact_and_invertible() {
    use dexbridge::train::action::{fold_action_norm, ActionNorm};
    let arch = Arch {
        obs_dim: 3,
        act_dim: 2,
        actor_hidden: vec![8, 8],
        critic_hidden: vec![],
        activation: Activation::Relu,
        init_std: 0.7,
        value_heads: 1,
    };
    let m = ActorCritic::new(&arch, 5, &Device::Cpu).unwrap();
    let an = ActionNorm {
        mean: vec![0.25, -0.5],
        std: vec![0.01, 2.0],
    };
    let folded = fold_action_norm(&m, &an, false).unwrap();
    let norm = dexbridge::train::nn::ObsNorm::new(3, false);
    let rows = vec![0.1, -0.3, 0.8, 1.0, 0.0, -1.0];
    let mut y = mean_actions(&m, &norm, rows.clone()).unwrap();
    an.invert(&mut y);
    let z = mean_actions(&folded, &norm, rows).unwrap();
    for (a, b) in y.iter().zip(&z) {
        assert!((a - b).abs() < 1e-5, "{y:?} vs {z:?}");
    }
    let s = folded.policy.std().unwrap();
    assert!(
        (s[0] - 0.007).abs() < 1e-6 && (s[1] - 1.4).abs() < 1e-5,
        "{s:?}"
    );
    let back = fold_action_norm(&folded, &an, true).unwrap();
    for ((_, a), (_, b)) in back.store.entries().iter().zip(m.store.entries()) {
        let (a, b): (Vec<f32>, Vec<f32>) = (
            a.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
            b.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
        );
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5));
    }
}

#[test]
fn resumed_bc_matches_an_uninterrupted_run() {
    let set = expert_demos(1);
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut cfg = small_bc(BcLoss::Mle);
    cfg.epochs = 6;
    let whole = train_bc(
        bc_run(cfg.clone(), demos_of(set.clone()), a.path()),
        &mut |_, _| {},
    )
    .unwrap();
    let mut half = cfg.clone();
    half.epochs = 3;
    train_bc(
        bc_run(half, demos_of(set.clone()), b.path()),
        &mut |_, _| {},
    )
    .unwrap();
    let mut run = bc_run(cfg, demos_of(set), b.path());
    run.resume = true;
    let resumed = train_bc(run, &mut |_, _| {}).unwrap();
    assert_eq!(resumed.epochs, 6);
    let rel =
        (resumed.final_train_loss - whole.final_train_loss).abs() / whole.final_train_loss.abs();
    assert!(
        rel < 1e-3,
        "resumed {} vs whole {}",
        resumed.final_train_loss,
        whole.final_train_loss
    );
    let log = std::fs::read_to_string(b.path().join("log.csv")).unwrap();
    assert_eq!(log.lines().count(), 7);
}
