//! The simulator's contract: a cube at rest stays put, episodes are
//! deterministic, bad actions are clamped or refused, the kinematic arm
//! follows its rate-limited targets exactly, many environments step
//! in parallel, the scripted expert really grasps, its noise-injected
//! episodes execute noisy actions while labelling them with clean ones, and
//! an episode whose physics diverges ends as a failure.

use dexbridge::expert::{episode_seed, run_episode, run_episode_with, ActionNoise};
use dexbridge::sim::{
    par_episodes, Env, SimError, TaskKind, TaskSpec, VecEnv, CONTROL_DT, SERVO_SPEED_LIMIT,
};
use dexbridge_robot::kinematics::ur5;

fn env(kind: TaskKind) -> Env {
    Env::new(TaskSpec::new(kind)).expect("the embedded URDF builds a scene")
}

#[test]
fn cube_left_alone_drifts_less_than_a_millimetre_in_five_seconds() {
    for kind in [TaskKind::Lift, TaskKind::PickPlace] {
        let mut e = env(kind);
        let start = e.reset(11).expect("reset");
        let home = e.spec().home.clone();
        let mut last = start.clone();
        for _ in 0..500 {
            match e.step(&home) {
                Ok(s) => last = s.obs,
                // Lift's 4 s time-out comes first: reset keeps the same placement.
                Err(SimError::EpisodeOver) => break,
                Err(err) => panic!("{err}"),
            }
        }
        let drift: f32 = (0..3)
            .map(|i| (last.object_pos[i] - start.object_pos[i]).powi(2))
            .sum::<f32>()
            .sqrt();
        assert!(drift < 1e-3, "{kind}: cube drifted {drift} m");
    }
    // The pick-and-place episode is 7 s long, so it ran the full 5 s.
    let mut e = env(TaskKind::PickPlace);
    let start = e.reset(3).unwrap();
    let home = e.spec().home.clone();
    let mut obs = start.clone();
    for _ in 0..500 {
        obs = e.step(&home).unwrap().obs;
    }
    let dz = (obs.object_pos[2] - start.object_pos[2]).abs();
    assert!(dz < 1e-3, "cube sank {dz} m in 5 s");
}

#[test]
fn same_seed_and_actions_give_the_same_trajectory_bit_for_bit() {
    let run = || {
        let mut e = env(TaskKind::Lift);
        let mut states = Vec::new();
        run_episode(&mut e, 5, |_, _, s| {
            states.push((s.obs.clone(), s.reward.to_bits()))
        })
        .unwrap();
        states
    };
    let a = run();
    let b = run();
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert_eq!(x, y, "trajectories differ at step {i}");
    }
    // A different seed places the cube elsewhere.
    let mut e = env(TaskKind::Lift);
    let o5 = e.reset(5).unwrap();
    let o6 = e.reset(6).unwrap();
    assert_ne!(o5.object_pos, o6.object_pos);
}

#[test]
fn actions_are_clamped_to_limits_and_velocity_and_non_finite_ones_refused() {
    let mut e = env(TaskKind::Lift);
    e.reset(1).unwrap();
    let limits = e.action_limits().to_vec();
    let before = e.target().to_vec();
    // Far outside every limit: the target moves by at most pi * 10 ms per step.
    let wild = [100.0f32; 21];
    let s = e.step(&wild).unwrap();
    for i in 0..21 {
        let [lo, hi] = limits[i];
        assert!(
            s.applied[i] >= lo && s.applied[i] <= hi,
            "joint {i} outside its limits"
        );
        let moved = (s.applied[i] - before[i]).abs();
        assert!(
            moved <= std::f32::consts::PI * 0.01 + 1e-6,
            "joint {i} moved {moved} in one step"
        );
    }
    // Held long enough, the target reaches the upper limits and stays there.
    let mut last = s;
    for _ in 0..400 {
        match e.step(&wild) {
            Ok(s) => last = s,
            Err(SimError::EpisodeOver) => break,
            Err(err) => panic!("{err}"),
        }
    }
    for (i, l) in limits.iter().enumerate() {
        assert!(last.applied[i] <= l[1] + 1e-6);
        assert!(last.obs.hand_joint_pos.iter().all(|v| v.is_finite()));
    }

    let mut e = env(TaskKind::Lift);
    e.reset(1).unwrap();
    let mut bad = e.spec().home.clone();
    bad[7] = f32::NAN;
    let err = e.step(&bad).unwrap_err();
    assert!(
        matches!(err, SimError::NonFiniteAction { index: 7, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("finite"), "{err}");
    bad[7] = f32::INFINITY;
    assert!(matches!(
        e.step(&bad),
        Err(SimError::NonFiniteAction { .. })
    ));
    assert!(matches!(
        e.step(&[0.0; 5]),
        Err(SimError::ActionLength {
            got: 5,
            expected: 21
        })
    ));
    // The refused actions left the environment usable.
    let home = e.spec().home.clone();
    assert!(e.step(&home).is_ok());
}

#[test]
fn the_kinematic_arm_tracks_its_targets_within_the_rate_and_joint_limits() {
    // Random targets far past every limit: the 6 arm and 2 wrist joints sit
    // exactly on their rate-limited, clamped targets after every step, move
    // at most pi rad/s, report that rate as their velocity, and tool0 is
    // where the UR5's forward kinematics puts it.
    let mut e = env(TaskKind::Lift);
    let limits = e.action_limits().to_vec();
    let max_step = std::f32::consts::PI * CONTROL_DT;
    let mut bits = 0x9e37_79b9_7f4a_7c15u64;
    let mut moved = 0f32;
    for seed in 0..2 {
        let mut prev = e.reset(seed).unwrap().joint_positions();
        for _ in 0..150 {
            let a: Vec<f32> = (0..21)
                .map(|_| {
                    bits ^= bits << 13;
                    bits ^= bits >> 7;
                    bits ^= bits << 17;
                    (bits % 2001) as f32 / 100.0 - 10.0
                })
                .collect();
            let s = e.step(&a).expect("no divergence under random targets");
            let q = s.obs.joint_positions();
            for i in 0..8 {
                let [lo, hi] = limits[i];
                assert_eq!(q[i], s.applied[i], "joint {i} is not on its target");
                assert!(
                    q[i] >= lo && q[i] <= hi,
                    "joint {i} at {} past its limits",
                    q[i]
                );
                let dq = q[i] - prev[i];
                assert!(
                    dq.abs() <= max_step + 1e-6,
                    "joint {i} moved {dq} in one step"
                );
                moved = moved.max(dq.abs());
                if i < 6 {
                    let v = s.obs.arm_joint_vel[i];
                    assert!(
                        (v - dq / CONTROL_DT).abs() <= 1e-3 * (1.0 + v.abs()),
                        "joint {i} reports {v} rad/s, moved at {}",
                        dq / CONTROL_DT
                    );
                }
            }
            let arm: [f64; 6] = std::array::from_fn(|i| q[i] as f64);
            let tool = ur5::fk(&arm);
            let p = s.obs.eef_pose;
            let gap = ((p[0] as f64 - tool.translation.x).powi(2)
                + (p[1] as f64 - tool.translation.y).powi(2)
                + (p[2] as f64 - tool.translation.z).powi(2))
            .sqrt();
            assert!(
                gap < 1e-4,
                "tool0 is {gap} m from the UR5's forward kinematics"
            );
            prev = q;
            if s.done {
                break;
            }
        }
    }
    assert!(
        moved > 0.5 * max_step,
        "the arm moved ({moved} rad per step)"
    );
    // A state snapshot: 28 joint positions and velocities, the cube's 13
    // values, the 21 targets.
    assert_eq!(e.state().len(), 2 * 28 + 13 + 21);
}

#[test]
fn many_environments_step_in_parallel_like_one() {
    let envs: Vec<Env> = (0..4).map(|_| env(TaskKind::PickPlace)).collect();
    let mut batch = VecEnv::new(envs, 2).unwrap();
    let seeds: Vec<u64> = (0..4).collect();
    let first = batch.map(|i, e| e.reset(seeds[i]).unwrap());
    let home = batch.envs()[0].spec().home.to_vec();
    let actions = vec![home.clone(); 4];
    let mut parallel = Vec::new();
    for _ in 0..20 {
        parallel = batch
            .step(&actions)
            .into_iter()
            .map(|r| r.unwrap().obs)
            .collect();
    }
    for (i, obs0) in first.iter().enumerate() {
        let mut single = env(TaskKind::PickPlace);
        assert_eq!(&single.reset(seeds[i]).unwrap(), obs0);
        let mut obs = obs0.clone();
        for _ in 0..20 {
            obs = single.step(&home).unwrap().obs;
        }
        assert_eq!(obs, parallel[i], "environment {i} differs from a lone run");
    }
}

fn expert_success(kind: TaskKind, episodes: usize) -> usize {
    let pool = rayon::ThreadPoolBuilder::new().build().unwrap();
    par_episodes(&pool, &TaskSpec::new(kind), 0..episodes, |e, i| {
        run_episode(e, episode_seed(0, i), |_, _, _| {}).map(|o| o.success)
    })
    .unwrap()
    .into_iter()
    .filter(|ok| *ok)
    .count()
}

#[test]
fn scripted_expert_lifts_in_at_least_90_percent_of_30_seeded_episodes() {
    let ok = expert_success(TaskKind::Lift, 30);
    assert!(ok >= 27, "lift: {ok}/30");
}

#[test]
fn scripted_expert_places_in_at_least_80_percent_of_30_seeded_episodes() {
    let ok = expert_success(TaskKind::PickPlace, 30);
    assert!(ok >= 24, "pick-place: {ok}/30");
}

#[test]
fn success_is_the_simulators_verdict_not_the_scripts() {
    // Holding still never lifts the cube: the simulator must not report success.
    let mut e = env(TaskKind::Lift);
    e.reset(2).unwrap();
    let home = e.spec().home.clone();
    loop {
        let s = e.step(&home).unwrap();
        assert!(!s.info.progress.success);
        if s.done {
            assert!(s.info.timed_out);
            break;
        }
    }
}

#[test]
fn noise_injected_expert_executes_noise_and_labels_with_the_clean_action() {
    type Trace = Vec<(Vec<f32>, Vec<f32>, Vec<f32>)>;
    let run = |noise: &ActionNoise| -> (Trace, bool) {
        let mut e = env(TaskKind::Lift);
        let mut trace = Vec::new();
        let out = run_episode_with(&mut e, 7, noise, |obs, _, s, label| {
            trace.push((obs.prev_action.clone(), s.applied.clone(), label.to_vec()))
        })
        .expect("the episode runs");
        (trace, out.success)
    };
    // Without noise the label is what was executed, step for step as run_episode.
    let (clean, _) = run(&ActionNoise::default());
    let mut e = env(TaskKind::Lift);
    let mut applied = Vec::new();
    run_episode(&mut e, 7, |_, _, s| applied.push(s.applied.clone())).expect("the episode runs");
    assert_eq!(clean.len(), applied.len());
    for ((_, a, l), b) in clean.iter().zip(&applied) {
        assert_eq!(a, b);
        assert_eq!(a, l);
    }
    let noise = ActionNoise {
        arm_sigma: 0.01,
        hand_sigma: 0.0,
        correlation_steps: 20.0,
    };
    assert!(noise.validate().is_ok());
    assert!(ActionNoise {
        arm_sigma: -1.0,
        ..noise
    }
    .validate()
    .is_err());
    let (noisy, _) = run(&noise);
    assert_eq!(noisy, run(&noise).0, "the noise is seeded");
    let max_delta = std::f32::consts::PI * 0.01 + 1e-6;
    let mut arm_gap = 0.0f32;
    for (prev, applied, label) in &noisy {
        for j in 0..21 {
            // Both respect the velocity limit from the executed previous target.
            assert!((label[j] - prev[j]).abs() <= max_delta, "label joint {j}");
            assert!(
                (applied[j] - prev[j]).abs() <= max_delta,
                "applied joint {j}"
            );
        }
        // No hand noise was asked for.
        assert_eq!(applied[6..], label[6..]);
        for j in 0..6 {
            arm_gap = arm_gap.max((applied[j] - label[j]).abs());
        }
    }
    assert!(
        arm_gap > 0.005,
        "the arm noise was executed (max gap {arm_gap})"
    );
    assert!(noise.tag().contains("arm=0.01"), "{}", noise.tag());
}

#[test]
fn an_expert_episode_whose_physics_diverges_ends_as_a_failure() {
    let mut spec = TaskSpec::new(TaskKind::Lift);
    // Any joint faster than 1 mrad/s counts as diverged: the expert's first
    // motion ends the episode.
    spec.max_joint_speed = 1e-3;
    let mut e = Env::new(spec).unwrap();
    let mut seen = 0;
    let out = run_episode(&mut e, 3, |_, _, _| seen += 1).unwrap();
    assert!(out.diverged && !out.success, "{out:?}");
    assert_eq!(out.steps, seen, "the steps before the diverged one");
    // Under the default bound the same episode succeeds.
    let mut e = env(TaskKind::Lift);
    let out = run_episode(&mut e, 3, |_, _, _| {}).unwrap();
    assert!(!out.diverged && out.success, "{out:?}");
}

#[test]
fn bang_bang_targets_keep_every_joint_within_the_servo_speed_limit() {
    // Each step every target jumps to a random end of its range (rate-limited
    // to pi rad/s): the arm's wrist joints used to reach 15-45 rad/s.
    let mut e = env(TaskKind::Lift);
    let limits = e.action_limits().to_vec();
    let mut bits = 0x2545_f491_4f6c_dd1du64;
    let mut fastest = 0f32;
    for seed in 0..2 {
        e.reset(seed).unwrap();
        for _ in 0..200 {
            let a: Vec<f32> = limits
                .iter()
                .map(|l| {
                    bits ^= bits << 13;
                    bits ^= bits >> 7;
                    bits ^= bits << 17;
                    l[(bits & 1) as usize]
                })
                .collect();
            let s = e.step(&a).expect("no divergence under bang-bang targets");
            let v = s.obs.key("arm_joint_vel").unwrap();
            fastest = v.iter().fold(fastest, |m, x| m.max(x.abs()));
            if s.done {
                break;
            }
        }
    }
    assert!(fastest <= SERVO_SPEED_LIMIT + 1e-4, "{fastest} rad/s");
    assert!(fastest > 1.0, "the arm moved ({fastest} rad/s)");
}
