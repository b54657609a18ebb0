//! Kinematics tests: the URDF against the joint table and the DH model, and
//! the UR5 IK (analytic, nearest choice, DLS near singularities, unreachable).

use crate::common::{assert_chains_match_the_tree, assert_pose_close};
use dexbridge_robot::joints::{self, ACTION_DIM, ARM_JOINTS, COUPLINGS, FINGERTIPS};
use dexbridge_robot::kinematics::ur5::{self, IkMethod, LIMITS};
use dexbridge_robot::kinematics::{
    JointKind, JointRole, KinematicsError, RobotModel, EMBEDDED_URDF,
};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::{FRAC_PI_2, PI};

fn model() -> RobotModel {
    RobotModel::embedded().expect("embedded URDF loads")
}

fn random_arm(rng: &mut ChaCha8Rng) -> [f64; 6] {
    std::array::from_fn(|i| rng.random_range(LIMITS[i].0..LIMITS[i].1))
}

fn random_action(m: &RobotModel, rng: &mut ChaCha8Rng) -> [f64; ACTION_DIM] {
    let lim = m.action_limits();
    std::array::from_fn(|i| {
        if lim[i].0 < lim[i].1 {
            rng.random_range(lim[i].0..lim[i].1)
        } else {
            lim[i].0
        }
    })
}

fn assert_reproduces(q: &[f64; 6], pose: &Isometry3<f64>, what: &str) {
    assert_pose_close(&ur5::fk(q), pose, 1e-6, what);
    for i in 0..6 {
        assert!(
            q[i] >= LIMITS[i].0 && q[i] <= LIMITS[i].1,
            "{what}: joint {i} = {} outside limits",
            q[i]
        );
    }
}

#[test]
fn urdf_has_28_movable_joints_21_action_7_coupled() {
    let m = model();
    let movable: Vec<_> = m.movable_joints().collect();
    assert_eq!(movable.len(), 28);
    let arm = movable
        .iter()
        .filter(|j| ARM_JOINTS.contains(&j.name.as_str()))
        .count();
    assert_eq!(arm, 6);
    assert_eq!(movable.len() - arm, 22, "hand joints");
    let action = movable
        .iter()
        .filter(|j| matches!(j.role, JointRole::Action(_)))
        .count();
    let coupled = movable
        .iter()
        .filter(|j| matches!(j.role, JointRole::Coupled { .. }))
        .count();
    assert_eq!((action, coupled), (21, 7));
    for (i, name) in joints::action_joints().enumerate() {
        let j = m.joint(name).expect("action joint present");
        assert_eq!(j.kind, JointKind::Revolute, "{name}");
        assert_eq!(j.role, JointRole::Action(i));
        assert_eq!(j.movable_index, Some(i));
    }
}

#[test]
fn urdf_mimic_tags_match_the_coupling_table() {
    // Read the tags straight from the URDF, independently of RobotModel.
    let urdf = urdf_rs::read_from_string(EMBEDDED_URDF).unwrap();
    let mut tags: Vec<(String, String, f64)> = urdf
        .joints
        .iter()
        .filter_map(|j| {
            let mm = j.mimic.as_ref()?;
            Some((
                j.name.clone(),
                mm.joint.clone(),
                mm.multiplier.unwrap_or(1.0),
            ))
        })
        .collect();
    tags.sort_by(|a, b| a.0.cmp(&b.0));
    let mut table: Vec<(String, String, f64)> = COUPLINGS
        .iter()
        .map(|c| (c.follower.to_string(), c.leader.to_string(), c.ratio))
        .collect();
    table.sort_by(|a, b| a.0.cmp(&b.0));
    assert_eq!(tags, table);

    let m = model();
    for c in COUPLINGS {
        let j = m.joint(c.follower).unwrap();
        let leader = joints::action_index(c.leader).unwrap();
        assert_eq!(
            j.role,
            JointRole::Coupled {
                leader,
                ratio: c.ratio
            }
        );
        let mm = j.mimic.as_ref().unwrap();
        assert_eq!(
            (mm.leader.as_str(), mm.multiplier, mm.offset),
            (c.leader, c.ratio, 0.0)
        );
    }
}

#[test]
fn action_limits_match_dh_and_design() {
    let lim = model().action_limits();
    for i in 0..6 {
        assert!(
            (lim[i].0 - LIMITS[i].0).abs() < 1e-9 && (lim[i].1 - LIMITS[i].1).abs() < 1e-9,
            "arm {i}"
        );
    }
    let expect = [
        (-0.5, 0.5),
        (-0.5, 0.5),
        (0.0, 1.5),
        (-0.5, 0.5),
        (0.0, 1.5),
        (0.0, 1.2),
        (-0.3, 0.0),
        (0.0, 1.5),
        (0.0, 1.2),
        (0.0, 1.5),
        (0.0, 1.2),
        (0.0, 1.5),
        (0.0, 1.2),
        (0.0, 1.5),
        (0.0, 1.2),
    ];
    assert_eq!(&lim[6..], &expect[..]);
}

#[test]
fn full_joint_positions_apply_couplings() {
    let m = model();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let a = random_action(&m, &mut rng);
    let full = m.full_joint_positions(&a);
    assert_eq!(full.len(), 28);
    assert_eq!(&full[..ACTION_DIM], &a[..]);
    for c in COUPLINGS {
        let j = m.joint(c.follower).unwrap();
        let lead = a[joints::action_index(c.leader).unwrap()];
        assert_eq!(
            full[j.movable_index.unwrap()],
            c.ratio * lead,
            "{}",
            c.follower
        );
        let (lo, hi) = j.limits.unwrap();
        assert!(
            full[j.movable_index.unwrap()] >= lo - 1e-12
                && full[j.movable_index.unwrap()] <= hi + 1e-12
        );
    }
}

#[test]
fn urdf_tool0_equals_dh_fk_at_2000_configurations() {
    let m = model();
    let chain = m.chain("tool0").unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for k in 0..2000 {
        let mut a = random_action(&m, &mut rng);
        let q: [f64; 6] = random_arm(&mut rng);
        a[..6].copy_from_slice(&q);
        let dh = ur5::fk(&q);
        assert_pose_close(
            &chain.pose_action(&a),
            &dh,
            1e-9,
            &format!("chain, sample {k}"),
        );
        if k % 100 == 0 {
            let full = m.full_joint_positions(&a);
            assert_pose_close(
                &m.link_pose("tool0", &full).unwrap(),
                &dh,
                1e-9,
                "link_pose",
            );
            let all = m.link_poses(&full).unwrap();
            let ti = m.links().iter().position(|l| l.name == "tool0").unwrap();
            assert_pose_close(&all[ti], &dh, 1e-9, "link_poses");
            assert_chains_match_the_tree(&m, &full);
        }
    }
}

#[test]
fn fingertips_sit_at_the_design_segment_lengths() {
    let m = model();
    let mut a = [0.0; ACTION_DIM];
    a[..6].copy_from_slice(&[0.4, -1.2, 1.3, -0.5, 1.1, 0.2]);
    // The palm frame sits on the wrist joints, MOUNT_LEN (5 cm) above tool0.
    let palm = ur5::fk(&a[..6].try_into().unwrap()) * Isometry3::translation(0.0, 0.0, 0.05);
    let tips = m.fingertip_poses(&a);
    // The palm layout (where each finger's MCP / the thumb base sits) comes
    // from the URDF; the segment lengths are the design's (DESIGN.md).
    let base = |joint: &str| m.joint(joint).unwrap().origin.translation.vector;
    let lengths = [
        ("thumb_cmc1_joint", 0.045 + 0.032 + 0.0175),
        ("index_spread_joint", 0.040 + 0.030 + 0.0175),
        ("middle_spread_joint", 0.045 + 0.030 + 0.0175),
        ("ring_spread_joint", 0.040 + 0.030 + 0.0175),
        ("little_spread_joint", 0.032 + 0.020 + 0.0175),
    ];
    for (k, (joint, len)) in lengths.iter().enumerate() {
        // Straight fingers at zero: the tip is `len` along the palm's z.
        let p = palm.inverse() * tips[k];
        let want = base(joint) + Vector3::new(0.0, 0.0, *len);
        assert!(
            (p.translation.vector - want).norm() < 1e-9,
            "{}: {:?} vs {want:?}",
            FINGERTIPS[k],
            p.translation
        );
    }
    assert_eq!(m.joint("index_spread_joint").unwrap().parent, "palm");
    assert_eq!(m.joint("thumb_cmc1_joint").unwrap().parent, "palm");

    // Flexing the index PIP by pi/2 moves the DIP too (coupling): the middle
    // segment points to -y (palm side), the distal one back down (-z).
    let pip = joints::action_index("index_pip_joint").unwrap();
    a[pip] = FRAC_PI_2;
    let p = palm.inverse() * m.fingertip_poses(&a)[1];
    let want = base("index_spread_joint") + Vector3::new(0.0, -0.030, 0.040 - 0.0175);
    assert!(
        (p.translation.vector - want).norm() < 1e-9,
        "curled index {:?}",
        p.translation
    );
}

#[test]
fn masses_add_up() {
    let m = model();
    let arm: f64 = [
        "shoulder_link",
        "upper_arm_link",
        "forearm_link",
        "wrist_1_link",
        "wrist_2_link",
        "wrist_3_link",
    ]
    .iter()
    .map(|l| m.link(l).unwrap().mass)
    .sum();
    assert!((arm - (3.7 + 8.393 + 2.33 + 1.219 + 1.219 + 0.1879)).abs() < 1e-9);
    assert!((m.hand_mass() - 1.6).abs() < 0.01, "hand {}", m.hand_mass());
    assert!((m.link("palm").unwrap().mass - 0.081).abs() < 1e-12);
}

#[test]
fn ik_round_trips_random_poses() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut total = 0;
    for k in 0..1000 {
        let q = random_arm(&mut rng);
        let pose = ur5::fk(&q);
        let sols = ur5::ik(&pose).unwrap_or_else(|e| panic!("sample {k}: {e}"));
        assert!(!sols.is_empty() && sols.len() <= 8);
        total += sols.len();
        for s in &sols {
            assert_reproduces(s, &pose, &format!("sample {k}"));
        }
        // Away from singularities the original is one of the solutions.
        if q[4].sin().abs() > 1e-3 && q[2].sin().abs() > 1e-3 {
            let found = sols
                .iter()
                .any(|s| (0..6).all(|i| ur5::wrap_pi(s[i] - q[i]).abs() < 1e-6));
            assert!(found, "sample {k}: {q:?} not among {sols:?}");
            // ... and the nearest solution to it is itself, 2pi-equivalents included.
            let near = ur5::ik_nearest_weighted(&pose, &q, &ur5::DEFAULT_WEIGHTS).unwrap();
            assert!(
                (0..6).all(|i| (near.q[i] - q[i]).abs() < 1e-6),
                "sample {k}: {near:?} vs {q:?}"
            );
            assert_eq!(near.method, IkMethod::Analytic, "sample {k}");
            assert!(
                near.position_error < 1e-9 && near.rotation_error < 1e-9,
                "sample {k}: {near:?}"
            );
        }
    }
    assert!(total > 6 * 1000, "mostly 8 solutions: {total}");
}

#[test]
fn ik_nearest_beats_every_other_solution() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for k in 0..500 {
        let pose = ur5::fk(&random_arm(&mut rng));
        let near = random_arm(&mut rng);
        let best = ur5::ik_nearest_weighted(&pose, &near, &ur5::DEFAULT_WEIGHTS).unwrap();
        assert_reproduces(&best.q, &pose, &format!("sample {k}"));
        let d_best = ur5::weighted_distance(&best.q, &near, &ur5::DEFAULT_WEIGHTS);
        for s in ur5::ik(&pose).unwrap() {
            // Brute force over every 2pi-equivalent inside the limits.
            let mut options: Vec<Vec<f64>> = Vec::new();
            for i in 0..6 {
                options.push(
                    (-2..=2)
                        .map(|n| s[i] + n as f64 * 2.0 * PI)
                        .filter(|v| *v >= LIMITS[i].0 && *v <= LIMITS[i].1)
                        .collect(),
                );
            }
            let d_min: f64 = (0..6)
                .map(|i| {
                    options[i]
                        .iter()
                        .map(|v| ur5::DEFAULT_WEIGHTS[i] * (v - near[i]).powi(2))
                        .fold(f64::INFINITY, f64::min)
                })
                .sum();
            assert!(
                d_best <= d_min + 1e-9,
                "sample {k}: chose {d_best}, {s:?} gives {d_min}"
            );
        }
    }
}

#[test]
fn ik_near_wrist_singularity() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for q5 in [0.0, 1e-12, 1e-8, 1e-5, PI, -PI + 1e-9] {
        for _ in 0..50 {
            let mut q = random_arm(&mut rng);
            q[4] = q5;
            let pose = ur5::fk(&q);
            for s in ur5::ik(&pose).unwrap_or_else(|e| panic!("{q:?}: {e}")) {
                assert_reproduces(&s, &pose, &format!("q5 = {q5}"));
            }
            let best = ur5::ik_nearest_weighted(&pose, &q, &ur5::DEFAULT_WEIGHTS).unwrap();
            assert_reproduces(&best.q, &pose, &format!("nearest, q5 = {q5}"));
            // The redundant q4/q6 pair stays where it was.
            let d = ur5::weighted_distance(&best.q, &q, &ur5::DEFAULT_WEIGHTS).sqrt();
            assert!(d < 1e-3, "q5 = {q5}: moved {d} from {q:?} to {:?}", best.q);
        }
    }
}

#[test]
fn ik_near_shoulder_and_elbow_singularities() {
    // Shoulder: the wrist centre straight above the shoulder axis, i.e.
    // a2 c2 + a3 c23 + d5 sin(q2 + q3 + q4) = 0 (wrist centre at radius d4).
    let (a2, a3, d5) = (ur5::A[1], ur5::A[2], ur5::D[4]);
    for (q2, q3) in [(-FRAC_PI_2, 0.0), (-1.5, 0.05), (-1.7, 0.1)] {
        let s: f64 = -(a2 * q2.cos() + a3 * (q2 + q3).cos()) / d5;
        assert!(s.abs() < 1.0);
        let q4 = s.asin() - q2 - q3;
        let q = [0.3, q2, q3, q4, 0.8, -0.4];
        let pose = ur5::fk(&q);
        let best = ur5::ik_nearest_weighted(&pose, &q, &ur5::DEFAULT_WEIGHTS).unwrap();
        assert_reproduces(&best.q, &pose, "shoulder singular");
        assert!(ur5::weighted_distance(&best.q, &q, &ur5::DEFAULT_WEIGHTS).sqrt() < 1e-3);
    }
    // Elbow stretched straight.
    for q3 in [0.0, 1e-9, -1e-7] {
        let q = [-0.7, -0.9, q3, 0.4, 1.2, 0.1];
        let pose = ur5::fk(&q);
        let best = ur5::ik_nearest(&pose, &q).unwrap();
        assert_reproduces(&best, &pose, "elbow singular");
        assert!(ur5::weighted_distance(&best, &q, &ur5::DEFAULT_WEIGHTS).sqrt() < 1e-3);
    }
}

#[test]
fn dls_converges_from_nearby_starts_even_at_singularities() {
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let mut qs: Vec<[f64; 6]> = (0..50).map(|_| random_arm(&mut rng)).collect();
    qs.push([0.2, -1.0, 1.2, 0.3, 0.0, 0.5]); // wrist singular
    qs.push([0.2, -1.0, 0.0, 0.3, 1.0, 0.5]); // elbow straight
    for q in qs {
        let pose = ur5::fk(&q);
        let start: [f64; 6] = std::array::from_fn(|i| q[i] + rng.random_range(-0.1..0.1));
        let s = ur5::ik_dls(&pose, &start).unwrap_or_else(|e| panic!("{q:?}: {e}"));
        assert_eq!(s.method, IkMethod::Dls);
        assert!(s.position_error < 1e-6 && s.rotation_error < 1e-6);
        assert_reproduces(&s.q, &pose, "dls");
    }
}

#[test]
fn jacobian_matches_finite_differences_at_random_configurations() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    for _ in 0..100 {
        let q = random_arm(&mut rng);
        let j = ur5::jacobian(&q);
        let h = 1e-6;
        for i in 0..6 {
            let (mut qp, mut qm) = (q, q);
            qp[i] += h;
            qm[i] -= h;
            let (tp, tm) = (ur5::fk(&qp), ur5::fk(&qm));
            let v = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
            let w = (tp.rotation * tm.rotation.inverse()).scaled_axis() / (2.0 * h);
            for r in 0..3 {
                assert!((j[(r, i)] - v[r]).abs() < 1e-6 && (j[(r + 3, i)] - w[r]).abs() < 1e-6);
            }
        }
    }
}

#[test]
fn unreachable_poses_are_refused() {
    let far = Isometry3::from_parts(Translation3::new(2.0, 0.0, 0.5), UnitQuaternion::identity());
    for result in [
        ur5::ik(&far).map(|_| ()),
        ur5::ik_nearest(&far, &[0.0; 6]).map(|_| ()),
    ] {
        match result {
            Err(KinematicsError::Unreachable {
                distance, reach, ..
            }) => {
                assert!(
                    distance > 2.0 && reach < 1.01 && reach > 0.99,
                    "{distance} {reach}"
                );
            }
            other => panic!("expected Unreachable, got {other:?}"),
        }
    }
    let msg = ur5::ik(&far).unwrap_err().to_string();
    assert!(
        msg.contains("unreachable") && msg.contains("2.0") && !msg.contains('\n'),
        "{msg}"
    );

    // Within reach by distance but the wrist centre inside the d4 cylinder.
    let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI);
    let axis = Isometry3::from_parts(Translation3::new(0.0, 0.0, 0.3 - ur5::D[5]), down);
    assert!(matches!(
        ur5::ik_nearest(&axis, &[0.0; 6]),
        Err(KinematicsError::Unreachable { .. })
    ));

    let nan = Isometry3::from_parts(
        Translation3::new(f64::NAN, 0.0, 0.0),
        UnitQuaternion::identity(),
    );
    assert!(matches!(ur5::ik(&nan), Err(KinematicsError::NonFinite(_))));
}

#[test]
fn bad_urdfs_give_one_line_errors() {
    let cases: Vec<(String, &str)> = vec![
        (
            EMBEDDED_URDF.replace(
                r#"<mimic joint="index_pip_joint" multiplier="1" offset="0"/>"#,
                "",
            ),
            "index_dip_joint",
        ),
        (
            EMBEDDED_URDF.replace(r#"multiplier="-1.5""#, r#"multiplier="-1.25""#),
            "little_spread_joint",
        ),
        (
            EMBEDDED_URDF.replace(
                r#"<joint name="elbow_joint" type="revolute">"#,
                r#"<joint name="elbow_joint" type="prismatic">"#,
            ),
            "elbow_joint",
        ),
        (
            EMBEDDED_URDF.replace("thumb_ip_joint", "thumb_ipx_joint"),
            "thumb_ip",
        ),
        (
            EMBEDDED_URDF.replace(r#"<link name="index_tip">"#, r#"<link name="index_tip2">"#),
            "index_tip",
        ),
        ("<robot name=\"x\"><link name=\"a\"".to_string(), "parse"),
    ];
    for (text, needle) in cases {
        let err = RobotModel::from_urdf_str(&text)
            .expect_err(needle)
            .to_string();
        assert!(err.starts_with("<string>: "), "{err}");
        assert!(err.contains(needle), "{needle}: {err}");
        assert!(!err.contains('\n'), "{err}");
    }
    let err = RobotModel::load("/nonexistent/robot.urdf").unwrap_err();
    assert!(matches!(err, KinematicsError::Io { .. }));
    assert!(
        err.to_string()
            .starts_with("/nonexistent/robot.urdf: cannot read"),
        "{err}"
    );
}

#[test]
fn wrong_length_joint_vectors_are_errors() {
    let m = model();
    assert_eq!(
        m.link_pose("tool0", &[0.0; 21]).unwrap_err(),
        KinematicsError::WrongLength {
            expected: 28,
            got: 21
        }
    );
    assert!(matches!(
        m.chain("nope"),
        Err(KinematicsError::UnknownLink(_))
    ));
}
