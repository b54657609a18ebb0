//! PPO on the Franka reach-with-hand-pose task: a short seeded run of the
//! CPU preset on every observation key, on its full reward, raises from
//! zero the success of the hand's part (thumb and index tips brought
//! together and held), with the reach tolerances opened so that it fits the
//! test budget (the whole task is measured in BENCHMARKS.md).

use candle_core::Device;
use dexbridge::sim::{TaskKind, TaskSpec};
use dexbridge::train::arm_action::{ArmAction, MAX_LINEAR_STEP};
use dexbridge::train::config::{task_obs_keys, ActionCentre};
use dexbridge::train::env::RlEnv;
use dexbridge::train::env::SimVecEnv;
use dexbridge::train::eval::{evaluate_policy, EvalOutput};
use dexbridge::train::policy::Policy;
use dexbridge::train::ppo::{train_ppo, PpoRun, PpoSummary};
use dexbridge::train::PpoConfig;

#[test]
fn a_twist_action_moves_the_panda_flange_along_its_own_axes() {
    let spec = TaskSpec::new(TaskKind::FrankaReachPose);
    let keys = task_obs_keys(spec.kind);
    let mut env = SimVecEnv::new(&spec, 1, &keys, 0, 1)
        .unwrap()
        .with_arm(ArmAction::Twist)
        .unwrap();
    assert_eq!(env.act_dim(), 21, "6 twist values and 15 hand targets");
    assert_eq!(env.action_spec().names[0], "flange_x");
    // eef_pose follows the arm's joints (7 + 7) and the hand's (15).
    let pose = |obs: &[f32]| {
        let p = &obs[29..36];
        (
            nalgebra::Vector3::new(p[0], p[1], p[2]),
            nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                p[3], p[4], p[5], p[6],
            )),
        )
    };
    let (p0, r0) = pose(&env.reset().unwrap());
    // Full +y and a zero rotation for 10 steps: 5 cm along the flange's y.
    let mut a = vec![0.0f32; 21];
    a[1] = 1.0;
    let mut obs = Vec::new();
    for _ in 0..10 {
        obs = env.step(&a).unwrap().obs;
    }
    let (p1, r1) = pose(&obs);
    let moved = r0.inverse() * (p1 - p0);
    let want = 10.0 * MAX_LINEAR_STEP;
    assert!(
        (moved.y - want).abs() < 2e-3 && moved.x.abs() < 2e-3 && moved.z.abs() < 2e-3,
        "the flange moved {moved:?} in its own axes"
    );
    assert!(
        r0.angle_to(&r1) < 0.01,
        "it turned {} rad",
        r0.angle_to(&r1)
    );
    // Centring on home moves the hand's ranges only, before or after.
    let venv = || SimVecEnv::new(&spec, 1, &keys, 0, 1).unwrap();
    let before = venv()
        .centred(ActionCentre::Home)
        .with_arm(ArmAction::Twist)
        .unwrap();
    let after = venv()
        .with_arm(ArmAction::Twist)
        .unwrap()
        .centred(ActionCentre::Home);
    assert_eq!(before.limits(), after.limits());
    assert_eq!(before.limits()[..6], env.limits()[..6]);
    assert_ne!(before.limits()[6..], env.limits()[6..]);
    // The UR5's six joints take no twist.
    let lift = TaskSpec::new(TaskKind::Lift);
    let e = SimVecEnv::new(&lift, 1, &task_obs_keys(lift.kind), 0, 1)
        .unwrap()
        .with_arm(ArmAction::Twist)
        .err()
        .unwrap();
    assert!(e.to_string().contains("Panda"), "{e}");
}

#[test]
fn ppo_raises_franka_reach_pose_pinch_success_from_zero() {
    let mut spec = TaskSpec::new(TaskKind::FrankaReachPose);
    // One target 15 cm from the ready flange (the ranges collapsed to a
    // point, a yaw of +-0.05 rad left); the reach tolerances wide open and
    // the tips within 5 cm (10 cm open) for the last 20 of 100 steps: the
    // hand's part of the task. Reaching too is more than the test budget
    // affords (BENCHMARKS.md, Franka rows).
    spec.reach.radius = [0.40, 0.40];
    spec.reach.height = [0.48, 0.48];
    spec.reach.azimuth = 0.0;
    spec.reach.tilt = 0.0;
    spec.reach.yaw = 0.05;
    spec.reach.position_tolerance = 2.0;
    spec.reach.rotation_tolerance = std::f32::consts::PI;
    spec.reach.pinch_tolerance = 0.05;
    spec.max_steps = 100;
    spec.hold_steps = 20;
    // The CPU preset with RSL-RL's clipped value loss: its critic stays
    // near zero, so the +10 of the pinch dominates the advantages and the
    // hand learns it within the budget (unclipped, the arm's errors are
    // learned first; BENCHMARKS.md, Franka rows).
    // Scored on its best checkpoint, as a user would take it: the trainer
    // evaluates every 10 iterations on its own episodes and keeps the best
    // (the last one's pinch, in steps, lands on either side of 5 cm with the
    // seed and the machine).
    let cfg = PpoConfig {
        iterations: 100,
        eval_every: 10,
        save_every: 0,
        obs_keys: task_obs_keys(spec.kind),
        threads: 0,
        clipped_value_loss: true,
        ..PpoConfig::cpu()
    };
    let dir = tempfile::tempdir().unwrap();
    // The untrained policy of the same seed (its first checkpoint), then
    // the trained one.
    let once = PpoConfig {
        iterations: 1,
        eval_every: 0,
        ..cfg.clone()
    };
    let (untrained, _) = train(&spec, once, &dir.path().join("run0"), "last");
    let (trained, summary) = train(&spec, cfg, &dir.path().join("run"), "best");
    let first = summary.mean_rewards[0];
    let last = *summary.mean_rewards.last().unwrap();
    assert!(
        trained > untrained && trained >= 0.3,
        "success {untrained} -> {trained} (mean reward {first:.2} -> {last:.2})"
    );
}

#[test]
fn a_twist_checkpoint_records_its_arm_action_and_evaluates_through_it() {
    let mut spec = TaskSpec::new(TaskKind::FrankaReachPose);
    spec.max_steps = 20;
    let dir = tempfile::tempdir().unwrap();
    run(&spec, two_twist_iterations(&spec), dir.path());
    let sidecar = std::fs::read_to_string(dir.path().join("checkpoints/last.json")).unwrap();
    assert!(sidecar.contains("\"arm\": \"twist\""), "{sidecar}");
    let policy = Policy::load(&dir.path().join("checkpoints/last.json")).unwrap();
    assert_eq!(policy.meta.action.names.len(), 21);
    let rep = evaluate_policy(&policy, &spec, 2, 5, 1, EvalOutput::default()).unwrap();
    assert_eq!(rep.episodes.len(), 2);
    assert!(rep.episodes.iter().all(|e| e.steps == 20));
    // Another task's observation and joint targets do not fit it.
    let lift = TaskSpec::new(TaskKind::FrankaLift);
    assert!(evaluate_policy(&policy, &lift, 1, 5, 1, EvalOutput::default()).is_err());
}

#[test]
fn split_rewards_come_per_group_and_train_a_critic_head_each() {
    let mut spec = TaskSpec::new(TaskKind::FrankaReachPose);
    spec.max_steps = 20;
    let keys = task_obs_keys(spec.kind);
    let env = |arm| {
        SimVecEnv::new(&spec, 2, &keys, 0, 1)
            .unwrap()
            .with_arm(arm)
            .unwrap()
    };
    // The arm's dimensions and the hand's, for either arm action.
    let mut twist = env(ArmAction::Twist).with_split_rewards(true).unwrap();
    assert_eq!(twist.reward_groups(), vec![0..6, 6..21]);
    let joints = env(ArmAction::Joints).with_split_rewards(true).unwrap();
    assert_eq!(joints.reward_groups(), vec![0..7, 7..22]);
    assert_eq!(env(ArmAction::Joints).reward_groups(), vec![0..22]);
    // Each environment's two parts sum to its reward.
    twist.reset().unwrap();
    let a: Vec<f32> = (0..42).map(|i| ((i * 7) % 11) as f32 / 5.5 - 1.0).collect();
    for _ in 0..5 {
        let b = twist.step(&a).unwrap();
        assert_eq!(b.group_rewards.len(), 4);
        for (e, r) in b.rewards.iter().enumerate() {
            let parts = b.group_rewards[2 * e] + b.group_rewards[2 * e + 1];
            assert!((parts - r).abs() < 1e-5, "{parts} vs {r}");
        }
    }
    // Lift's reward follows the cube: it does not split.
    let lift = TaskSpec::new(TaskKind::FrankaLift);
    let e = SimVecEnv::new(&lift, 1, &task_obs_keys(lift.kind), 0, 1)
        .unwrap()
        .with_split_rewards(true)
        .err()
        .unwrap();
    assert!(e.to_string().contains("does not split"), "{e}");
    // A run with split advantages: a critic head per group in the
    // checkpoint, which evaluates as any other.
    let cfg = PpoConfig {
        split_advantages: true,
        ..two_twist_iterations(&spec)
    };
    let dir = tempfile::tempdir().unwrap();
    let summary = run(&spec, cfg, dir.path());
    assert!(summary.mean_rewards.iter().all(|r| r.is_finite()));
    let policy = Policy::load(&dir.path().join("checkpoints/last.json")).unwrap();
    assert_eq!(policy.meta.arch.value_heads, 2);
    let rep = evaluate_policy(&policy, &spec, 2, 5, 1, EvalOutput::default()).unwrap();
    assert_eq!(rep.episodes.len(), 2);
}

/// Two iterations of 4 environments x 8 steps of the CPU preset with the
/// flange twist: enough to write a checkpoint.
fn two_twist_iterations(spec: &TaskSpec) -> PpoConfig {
    PpoConfig {
        iterations: 2,
        num_envs: 4,
        steps_per_env: 8,
        eval_every: 0,
        save_every: 0,
        obs_keys: task_obs_keys(spec.kind),
        threads: 1,
        arm_action: ArmAction::Twist,
        ..PpoConfig::cpu()
    }
}

/// Trains `cfg` on `spec` (seed 3) into `out`; the success of its
/// checkpoint `name` (`last`, `best`) and the run's summary.
fn train(spec: &TaskSpec, cfg: PpoConfig, out: &std::path::Path, name: &str) -> (f64, PpoSummary) {
    let summary = run(spec, cfg, out);
    (score(out, name, spec), summary)
}

/// Trains `cfg` on `spec` (seed 3) into `out`.
fn run(spec: &TaskSpec, cfg: PpoConfig, out: &std::path::Path) -> PpoSummary {
    let env = SimVecEnv::new(spec, cfg.num_envs, &cfg.obs_keys, 3, cfg.threads)
        .unwrap()
        .centred(cfg.action_centre)
        .with_arm(cfg.arm_action)
        .unwrap()
        .with_split_rewards(cfg.split_advantages)
        .unwrap();
    train_ppo(
        PpoRun {
            cfg,
            action: env.action_spec(),
            env,
            spec: Some(spec.clone()),
            demos: None,
            out: out.to_path_buf(),
            seed: 3,
            resume: false,
            device: Device::Cpu,
            stop: None,
        },
        &mut |_, _| {},
    )
    .unwrap()
}

/// Success of the run's checkpoint `name` on 20 fresh episodes.
fn score(run: &std::path::Path, name: &str, spec: &TaskSpec) -> f64 {
    let policy = Policy::load(&run.join(format!("checkpoints/{name}.json"))).unwrap();
    let rep = evaluate_policy(&policy, spec, 20, 1_000, 0, EvalOutput::default()).unwrap();
    // Every episode reports how far from the target it ended.
    assert!(rep.episodes.iter().all(|e| e.reach_error.is_some()));
    let [pos, rot, pinch] = rep.mean_reach_error().unwrap();
    assert!(pos.is_finite() && rot.is_finite() && pinch > 0.0);
    rep.success.rate
}
