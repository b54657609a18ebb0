//! The Franka scenes: the Panda with the Franka Hand (franka-lift) and with
//! the Adapt Hand (franka-reach-pose) build with the thesis' action and
//! observation widths, the kinematic arm sits where the Panda's DH forward
//! kinematics puts it, the gripper really grasps and lifts the cube, and the
//! reach task's pinch is reachable and scored as section 4.1.1 says.

use dexbridge::sim::{Env, SimError, TaskKind, TaskSpec};
use dexbridge_robot::kinematics::panda;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

fn env(kind: TaskKind) -> Env {
    Env::new(TaskSpec::new(kind)).expect("the embedded URDF builds the scene")
}

fn arm_of(q: &[f32]) -> [f64; 7] {
    std::array::from_fn(|i| q[i] as f64)
}

/// The flange pose of an observation's `eef_pose`.
fn eef(p: &[f32; 7]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(p[0] as f64, p[1] as f64, p[2] as f64),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            p[3] as f64,
            p[4] as f64,
            p[5] as f64,
            p[6] as f64,
        )),
    )
}

#[test]
fn franka_scenes_have_the_thesis_action_and_observation_widths() {
    let mut lift = env(TaskKind::FrankaLift);
    let o = lift.reset(3).unwrap();
    assert_eq!(lift.action_limits().len(), 8);
    assert_eq!(lift.action_limits()[7], [0.0, 0.04], "the jaw's travel");
    // The thesis' 40 values plus the cube in the flange frame.
    assert_eq!(o.flat_all().len(), 43);
    assert_eq!(o.key("goal_pose").map(<[f32]>::len), Some(7));
    assert!(o.key("fingertip_pos").is_none());
    let mut reach = env(TaskKind::FrankaReachPose);
    let o = reach.reset(3).unwrap();
    assert_eq!(reach.action_limits().len(), 22);
    // The thesis' 71 values, the target in the flange frame and the tips' gap.
    assert_eq!(o.flat_all().len(), 80);
    let [pos, rot, pinch] = reach.reach_error();
    let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
    let rel = o.key("goal_in_eef").unwrap();
    assert!((norm(&rel[..3]) - pos).abs() < 1e-4, "{rel:?} vs {pos}");
    assert!((norm(&rel[3..]) - rot).abs() < 1e-3, "{rel:?} vs {rot}");
    assert!((norm(o.key("tip_gap").unwrap()) - pinch).abs() < 1e-5);
    assert!(o.key("object_pos").is_none());
    let e = o.flat(&["object_pos".to_string()]).unwrap_err().to_string();
    assert!(e.contains("object_pos") && e.contains("goal_pose"), "{e}");
    assert!(matches!(
        reach.step(&[0.0; 21]),
        Err(SimError::ActionLength {
            got: 21,
            expected: 22
        })
    ));
    // The goal is part of the episode's seed.
    let g3 = reach.goal();
    reach.reset(4).unwrap();
    assert_ne!(g3.0, reach.goal().0);
    reach.reset(3).unwrap();
    assert_eq!(g3, reach.goal());
}

#[test]
fn the_panda_flange_sits_where_its_dh_forward_kinematics_puts_it() {
    for kind in [TaskKind::FrankaLift, TaskKind::FrankaReachPose] {
        let mut e = env(kind);
        e.reset(1).unwrap();
        let limits = e.action_limits().to_vec();
        let mut bits = 0x2545_f491_4f6c_dd1du64;
        let mut worst = 0f64;
        for _ in 0..200 {
            let a: Vec<f32> = limits
                .iter()
                .map(|[lo, hi]| {
                    bits ^= bits << 13;
                    bits ^= bits >> 7;
                    bits ^= bits << 17;
                    lo + (bits >> 40) as f32 / (1u64 << 24) as f32 * (hi - lo)
                })
                .collect();
            let s = match e.step(&a) {
                Ok(s) => s,
                Err(SimError::EpisodeOver) => break,
                Err(err) => panic!("{kind}: {err}"),
            };
            let o = s.obs;
            let fk = panda::fk(&arm_of(&o.arm_joint_pos));
            let got = eef(&o.eef_pose);
            let d = (fk.translation.vector - got.translation.vector).norm();
            worst = worst.max(d).max(fk.rotation.angle_to(&got.rotation));
            assert!(
                o.arm_joint_pos
                    .iter()
                    .zip(&limits)
                    .all(|(q, [lo, hi])| q >= lo && q <= hi),
                "{kind}: a joint left its limits"
            );
        }
        assert!(worst < 1e-4, "{kind}: flange off its FK by {worst}");
    }
}

/// The flange pose that puts the Franka Hand's tool centre point at `tcp`
/// with the ready pose's orientation (jaws pointing down).
fn flange_for_tcp(tcp: Vector3<f64>) -> Isometry3<f64> {
    let rot = panda::fk(&panda::READY).rotation;
    Isometry3::from_parts(
        Translation3::from(tcp - rot * Vector3::new(0.0, 0.0, 0.1034)),
        rot,
    )
}

#[test]
fn the_franka_hand_grasps_the_cube_and_lifts_it_to_success() {
    let mut e = env(TaskKind::FrankaLift);
    for seed in [0, 5] {
        let o = e.reset(seed).unwrap();
        let c = Vector3::new(
            o.object_pos[0] as f64,
            o.object_pos[1] as f64,
            o.object_pos[2] as f64,
        );
        let mut q = arm_of(&o.arm_joint_pos);
        let above = c + Vector3::new(0.0, 0.0, 0.12);
        let grasp = c + Vector3::new(0.0, 0.0, 0.005);
        let lifted = c + Vector3::new(0.0, 0.0, 0.15);
        // (tcp from, tcp to, jaw target, steps)
        let start = (panda::fk(&q) * nalgebra::Point3::new(0.0, 0.0, 0.1034)).coords;
        let legs = [
            (start, above, 0.04, 120),
            (above, grasp, 0.04, 80),
            (grasp, grasp, 0.0, 40),
            (grasp, lifted, 0.0, 120),
            (lifted, lifted, 0.0, 200),
        ];
        let mut success = false;
        let mut contacts = Vec::new();
        'episode: for (from, to, jaw, steps) in legs {
            for k in 1..=steps {
                let t = k as f64 / steps as f64;
                let target = flange_for_tcp(from + (to - from) * t);
                q = panda::ik(&target, &q, &panda::IkOptions::default())
                    .expect("the path is reachable")
                    .q;
                let mut a: Vec<f32> = q.iter().map(|v| *v as f32).collect();
                a.push(jaw);
                let s = e.step(&a).unwrap();
                if jaw == 0.0 {
                    contacts.extend(e.cube_contacts());
                }
                if s.done {
                    success = s.info.progress.success;
                    break 'episode;
                }
            }
        }
        assert!(
            contacts.iter().any(|c| c.contains("finger")),
            "seed {seed}: the jaws never touched the cube ({contacts:?})"
        );
        assert!(success, "seed {seed}: the cube was not lifted and held");
    }
}

#[test]
fn the_reach_pinch_is_reachable_and_judged_by_the_tip_distance() {
    let mut spec = TaskSpec::new(TaskKind::FrankaReachPose);
    spec.home[7..].copy_from_slice(&dexbridge::teleop::operator::PINCH);
    let mut e = Env::new(spec.clone()).unwrap();
    let o = e.reset(2).unwrap();
    let tips = &o.fingertip_pos;
    let d =
        ((tips[0] - tips[3]).powi(2) + (tips[1] - tips[4]).powi(2) + (tips[2] - tips[5]).powi(2))
            .sqrt();
    assert!(d < spec.reach.pinch_tolerance, "thumb-index distance {d}");
    assert!((e.reach_error()[2] - d).abs() < 1e-6);
    // Holding the pinch pays the pinch bonus every step; the open hand does not.
    let hold = e.target().to_vec();
    let s = e.step(&hold).unwrap();
    assert!(s.info.progress.pinched && s.reward > 5.0, "{}", s.reward);
    let mut open = env(TaskKind::FrankaReachPose);
    open.reset(2).unwrap();
    let open_hand = open.target().to_vec();
    let s = open.step(&open_hand).unwrap();
    assert!(!s.info.progress.pinched && s.reward < 1.0, "{}", s.reward);
    // Driving the flange onto the target by IK while pinching: success at the end.
    let (p, r) = e.goal();
    let target = Isometry3::from_parts(
        Translation3::new(p.x as f64, p.y as f64, p.z as f64),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            r.w as f64, r.x as f64, r.y as f64, r.z as f64,
        )),
    );
    let q = panda::ik(&target, &arm_of(&hold), &panda::IkOptions::default())
        .expect("the sampled target is reachable")
        .q;
    let mut a = hold.clone();
    for (v, x) in a.iter_mut().zip(q) {
        *v = x as f32;
    }
    let mut last = None;
    for _ in 1..spec.max_steps {
        let s = e.step(&a).unwrap();
        let done = s.done;
        last = Some(s);
        if done {
            break;
        }
    }
    let last = last.unwrap();
    assert!(
        last.done && last.info.progress.success,
        "{:?}",
        e.reach_error()
    );
}
