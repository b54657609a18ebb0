//! Franka Panda tests: the generated URDFs (franka.urdf with the Franka Hand,
//! franka_adapt_hand.urdf) against the joint tables and the modified-DH
//! product, and the differential IK (round trips, limits, centring, errors).

use crate::common::{assert_chains_match_the_tree, assert_pose_close};
use dexbridge_robot::joints::{
    self, RobotTable, COUPLINGS, FRANKA, FRANKA_ADAPT_HAND, PANDA_ARM_JOINTS, PANDA_EFFORT_LIMITS,
    PANDA_FINGER_TRAVEL, PANDA_VELOCITY_LIMITS,
};
use dexbridge_robot::kinematics::panda::{self, IkOptions, DOF, LIMITS, READY};
use dexbridge_robot::kinematics::{
    self, JointKind, JointRole, KinematicsError, RobotModel, EMBEDDED_FRANKA_URDF,
};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::FRAC_PI_4;

fn model(table: &'static RobotTable) -> RobotModel {
    RobotModel::embedded_robot(table).expect("embedded URDF loads")
}

fn random_arm(rng: &mut ChaCha8Rng) -> [f64; DOF] {
    std::array::from_fn(|i| rng.random_range(LIMITS[i].0..LIMITS[i].1))
}

fn random_action(m: &RobotModel, rng: &mut ChaCha8Rng) -> Vec<f64> {
    m.action_ranges()
        .iter()
        .map(|&(lo, hi)| rng.random_range(lo..hi))
        .collect()
}

#[test]
fn franka_urdf_has_7_arm_joints_a_mimic_finger_and_13_links() {
    let m = model(&FRANKA);
    assert_eq!((m.joints().len(), m.links().len()), (12, 13));
    assert_eq!((m.num_movable(), m.action_dim()), (9, 8));
    let names: Vec<&str> = m
        .movable_joints()
        .take(8)
        .map(|j| j.name.as_str())
        .collect();
    assert_eq!(names, FRANKA.action_joints().collect::<Vec<_>>());
    for (i, name) in PANDA_ARM_JOINTS.iter().enumerate() {
        let j = m.joint(name).unwrap();
        assert_eq!(j.kind, JointKind::Revolute, "{name}");
        assert_eq!(j.role, JointRole::Action(i));
        assert_eq!(j.limits, Some(LIMITS[i]), "{name}");
        assert_eq!(j.velocity_limit, PANDA_VELOCITY_LIMITS[i], "{name}");
        assert_eq!(j.effort_limit, PANDA_EFFORT_LIMITS[i], "{name}");
    }
    for i in 0..=8 {
        assert!(m.link(&format!("panda_link{i}")).is_some(), "panda_link{i}");
    }
    let f1 = m.joint("panda_finger_joint1").unwrap();
    let f2 = m.joint("panda_finger_joint2").unwrap();
    assert_eq!(
        (f1.kind, f2.kind),
        (JointKind::Prismatic, JointKind::Prismatic)
    );
    assert_eq!(f1.role, JointRole::Action(7));
    assert_eq!(
        f2.role,
        JointRole::Coupled {
            leader: 7,
            ratio: 1.0
        }
    );
    assert_eq!(f2.mimic.as_ref().unwrap().leader, "panda_finger_joint1");
    for f in [f1, f2] {
        assert_eq!(f.limits, Some(PANDA_FINGER_TRAVEL));
    }
    // The fingers slide apart: opposite axes.
    assert!((f1.axis.into_inner() + f2.axis.into_inner()).norm() < 1e-12);
}

#[test]
fn franka_adapt_hand_urdf_has_the_ur5_hand_and_couplings() {
    let m = model(&FRANKA_ADAPT_HAND);
    assert_eq!((m.num_movable(), m.action_dim()), (29, 22));
    let ur5 = RobotModel::embedded().unwrap();
    // Same hand: the joints below the mount match the UR5's one by one.
    // (name, type, limits, parent) of each joint.
    type HandJoint = (String, JointKind, Option<(f64, f64)>, String);
    let hand = |m: &RobotModel| -> Vec<HandJoint> {
        m.joints()
            .iter()
            .skip_while(|j| j.child != "hand_mount")
            .skip(1)
            .map(|j| (j.name.clone(), j.kind, j.limits, j.parent.clone()))
            .collect()
    };
    assert_eq!(hand(&m), hand(&ur5));
    assert_eq!(
        m.joint("panda_link8-hand_mount_fixed_joint")
            .unwrap()
            .parent,
        "panda_link8"
    );
    for c in COUPLINGS {
        let j = m.joint(c.follower).unwrap();
        assert_eq!(
            j.role,
            JointRole::Coupled {
                leader: FRANKA_ADAPT_HAND.action_index(c.leader).unwrap(),
                ratio: c.ratio
            }
        );
    }
    assert!((m.hand_mass() - ur5.hand_mass()).abs() < 1e-12);
    // The mount sits on the flange, so the hand frame is the flange's.
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let a = random_action(&m, &mut rng);
    let q: [f64; DOF] = a[..DOF].try_into().unwrap();
    let mount = m.chain("hand_mount").unwrap().pose_actions(&a).unwrap();
    assert_pose_close(&mount, &panda::fk(&q), 1e-9, "hand mount");
}

#[test]
fn urdf_flange_equals_dh_fk_at_2000_configurations() {
    for table in [&FRANKA, &FRANKA_ADAPT_HAND] {
        let m = model(table);
        let chain = m.chain("panda_link8").unwrap();
        let links: Vec<_> = (0..8)
            .map(|i| m.chain(&format!("panda_link{i}")).unwrap())
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        for k in 0..2000 {
            let a = random_action(&m, &mut rng);
            let q: [f64; DOF] = a[..DOF].try_into().unwrap();
            let dh = panda::fk(&q);
            let what = format!("{}, sample {k}", table.name);
            assert_pose_close(&chain.pose_actions(&a).unwrap(), &dh, 1e-9, &what);
            if k % 100 == 0 {
                // Every link frame is the DH frame of the same index.
                let frames = panda::frames(&q);
                for (i, c) in links.iter().enumerate() {
                    assert_pose_close(&c.pose_actions(&a).unwrap(), &frames[i], 1e-9, &what);
                }
                assert_chains_match_the_tree(&m, &m.full_positions(&a).unwrap());
            }
        }
    }
}

#[test]
fn franka_hand_tcp_and_fingers_sit_where_the_design_puts_them() {
    let m = model(&FRANKA);
    let q = [0.3, -0.5, 0.2, -2.1, 0.4, 1.8, -0.6];
    let mut a = q.to_vec();
    a.push(0.03);
    let flange = panda::fk(&q);
    let tcp = m.chain("panda_hand_tcp").unwrap().pose_actions(&a).unwrap();
    // TCP: 0.1034 m along the flange z, turned -pi/4 about it.
    let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -FRAC_PI_4);
    let want = flange * Isometry3::from_parts(Translation3::new(0.0, 0.0, 0.1034), turn);
    assert_pose_close(&tcp, &want, 1e-9, "tcp");
    // Each finger moves 0.03 m along the hand's +-y: 0.06 m apart.
    let full = m.full_positions(&a).unwrap();
    let left = m.link_pose("panda_leftfinger", &full).unwrap();
    let right = m.link_pose("panda_rightfinger", &full).unwrap();
    let gap = tcp.inverse_transform_vector(&(left.translation.vector - right.translation.vector));
    assert!(
        (gap - Vector3::new(0.0, 0.06, 0.0)).norm() < 1e-9,
        "{gap:?}"
    );
}

#[test]
fn panda_masses_are_the_designs() {
    let m = model(&FRANKA);
    let masses: Vec<f64> = (1..=7)
        .map(|i| m.link(&format!("panda_link{i}")).unwrap().mass)
        .collect();
    assert_eq!(masses, [4.971, 0.647, 3.229, 3.588, 1.226, 1.667, 0.735]);
    for l in m.links() {
        let d = l.inertia.diagonal();
        if l.mass > 0.0 {
            // Plausible: positive principal moments obeying the triangle inequality.
            assert!(d.iter().all(|v| *v > 0.0), "{}", l.name);
            assert!(d[0] + d[1] >= d[2] && d[1] + d[2] >= d[0] && d[0] + d[2] >= d[1]);
        }
    }
    assert!((m.hand_mass() - 0.76).abs() < 1e-9, "{}", m.hand_mass());
}

#[test]
fn ik_round_trips_random_targets_within_the_limits() {
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let opts = IkOptions::default();
    let n = 400;
    let mut failed = 0;
    for k in 0..n {
        let pose = panda::fk(&random_arm(&mut rng));
        match panda::ik(&pose, &READY, &opts) {
            Ok(s) => {
                assert!(panda::within_limits(&s.q), "sample {k}: {:?}", s.q);
                let (dp, dr) = kinematics::pose_error(&panda::fk(&s.q), &pose);
                assert!(dp < 1e-4 && dr < 1e-3, "sample {k}: {dp:e} m, {dr:e} rad");
                assert!(dp <= opts.position_tolerance && dr <= opts.rotation_tolerance);
            }
            Err(KinematicsError::NotConverged { .. }) => failed += 1,
            Err(e) => panic!("sample {k}: {e}"),
        }
    }
    // Poses drawn over the whole joint box include ones reachable only from
    // a sliver of it, against several limits at once (3 of these 400).
    assert!(failed * 50 <= n, "{failed} of {n} did not converge");
}

#[test]
fn ik_converges_on_every_target_around_the_ready_pose() {
    let mut rng = ChaCha8Rng::seed_from_u64(32);
    for k in 0..300 {
        let q: [f64; DOF] = std::array::from_fn(|i| {
            (READY[i] + rng.random_range(-0.8..0.8)).clamp(LIMITS[i].0, LIMITS[i].1)
        });
        let pose = panda::fk(&q);
        let s = panda::ik(&pose, &READY, &IkOptions::default())
            .unwrap_or_else(|e| panic!("sample {k}: {e}"));
        assert!(panda::within_limits(&s.q));
        assert_pose_close(&panda::fk(&s.q), &pose, 1e-6, &format!("sample {k}"));
    }
}

#[test]
fn ik_solutions_respect_limits_when_the_target_needs_joints_on_them() {
    let mut rng = ChaCha8Rng::seed_from_u64(33);
    for k in 0..100 {
        let mut q = random_arm(&mut rng);
        // Two joints on a limit: joint 4 (elbow) and one other.
        q[3] = LIMITS[3].1;
        let other = [0, 1, 5][k % 3];
        q[other] = if k % 2 == 0 {
            LIMITS[other].0
        } else {
            LIMITS[other].1
        };
        let pose = panda::fk(&q);
        if let Ok(s) = panda::ik(&pose, &READY, &IkOptions::default()) {
            assert!(panda::within_limits(&s.q), "sample {k}: {:?}", s.q);
            assert_pose_close(&panda::fk(&s.q), &pose, 1e-6, &format!("sample {k}"));
        }
        // Started on a solution, IK keeps the pose and only centres.
        let s = panda::ik(&pose, &q, &IkOptions::default()).unwrap();
        assert_eq!(s.starts, 1);
        assert!(panda::within_limits(&s.q));
        assert_pose_close(&panda::fk(&s.q), &pose, 1e-6, &format!("sample {k}"));
    }
}

/// |(I - J+ J)(centre - q)|: what is left of the centring direction along
/// the self-motion at `q` (0 where `q` is nearest the centre locally).
fn null_space_pull(q: &[f64; DOF], centre: &[f64; DOF]) -> f64 {
    let j = panda::jacobian(q);
    let pinv = j.transpose() * (j * j.transpose()).try_inverse().unwrap();
    let n = nalgebra::SMatrix::<f64, DOF, DOF>::identity() - pinv * j;
    let d = nalgebra::SVector::<f64, DOF>::from_fn(|i, _| centre[i] - q[i]);
    (n * d).norm()
}

/// Centring pull (rad) a centred solution may keep: the centring stops when
/// a step no longer brings it measurably nearer the centre; without centring
/// the pull is typically 0.1-1.
const PULL_LEFT: f64 = 1e-2;

#[test]
fn null_space_centring_pulls_solutions_toward_the_centre() {
    let mut rng = ChaCha8Rng::seed_from_u64(34);
    let centred = IkOptions::default();
    let plain = IkOptions {
        gain: 0.0,
        ..centred
    };
    let c = centred.centre;
    let dist =
        |q: &[f64; DOF]| -> f64 { (0..DOF).map(|i| (q[i] - c[i]).powi(2)).sum::<f64>().sqrt() };
    let (mut settled, mut plain_settled, mut n) = (0, 0, 0);
    for k in 0..100 {
        let q: [f64; DOF] = std::array::from_fn(|i| {
            (READY[i] + rng.random_range(-0.6..0.6)).clamp(0.9 * LIMITS[i].0, 0.9 * LIMITS[i].1)
        });
        let pose = panda::fk(&q);
        let a = panda::ik(&pose, &READY, &centred).unwrap();
        let b = panda::ik(&pose, &READY, &plain).unwrap();
        // Joints off their limits: the centring direction is used up along
        // the self-motion with the gain, mostly not without it.
        if panda::within_limits(&a.q)
            && a.q
                .iter()
                .zip(LIMITS)
                .all(|(v, (lo, hi))| *v > lo && *v < hi)
        {
            n += 1;
            settled += usize::from(null_space_pull(&a.q, &c) < PULL_LEFT);
            plain_settled += usize::from(null_space_pull(&b.q, &c) < PULL_LEFT);
        }
        // Started on a solution, centring moves it along the self-motion,
        // never further from the centre.
        let s = panda::ik(&pose, &q, &centred).unwrap();
        assert!(
            dist(&s.q) <= dist(&q) + 1e-9,
            "sample {k}: {} > {}",
            dist(&s.q),
            dist(&q)
        );
        assert_pose_close(&panda::fk(&s.q), &pose, 1e-6, &format!("sample {k}"));
        if s.q
            .iter()
            .zip(LIMITS)
            .all(|(v, (lo, hi))| *v > lo && *v < hi)
        {
            let pull = null_space_pull(&s.q, &c);
            assert!(pull < PULL_LEFT, "sample {k}: centring pull {pull} left");
        }
    }
    assert!(n >= 90, "{n}");
    assert_eq!(settled, n, "centred solutions with a centring pull left");
    assert!(
        plain_settled * 10 < n,
        "{plain_settled} of {n} plain solutions centred"
    );
}

#[test]
fn ik_refuses_unreachable_and_non_finite_targets() {
    let far = Isometry3::from_parts(Translation3::new(1.2, 0.0, 0.5), UnitQuaternion::identity());
    let e = panda::ik(&far, &READY, &IkOptions::default()).unwrap_err();
    assert!(matches!(e, KinematicsError::NotConverged { .. }), "{e:?}");
    let msg = e.to_string();
    assert!(
        msg.contains("franka") && msg.contains("reach") && !msg.contains('\n'),
        "{msg}"
    );

    // Out of iterations: an error with the best residual, not a wrong answer.
    let pose = panda::fk(&[2.0, 1.0, -2.0, -1.0, 2.0, 3.0, -2.0]);
    let opts = IkOptions {
        max_iterations: 2,
        restarts: 3,
        ..IkOptions::default()
    };
    match panda::ik(&pose, &READY, &opts).unwrap_err() {
        KinematicsError::NotConverged {
            position_error,
            reason,
            ..
        } => assert!(
            position_error > 1e-3 && reason.contains("4 starts"),
            "{reason}"
        ),
        other => panic!("{other:?}"),
    }

    let nan = Isometry3::from_parts(
        Translation3::new(f64::NAN, 0.0, 0.0),
        UnitQuaternion::identity(),
    );
    assert!(matches!(
        panda::ik(&nan, &READY, &IkOptions::default()),
        Err(KinematicsError::NonFinite(_))
    ));
}

#[test]
fn wrong_length_actions_and_bad_franka_urdfs_are_errors() {
    let m = model(&FRANKA);
    assert_eq!(
        m.chain("panda_link8")
            .unwrap()
            .pose_actions(&[0.0; 7])
            .unwrap_err(),
        KinematicsError::WrongLength {
            expected: 8,
            got: 7
        }
    );
    // The UR5 table refuses the Panda's URDF, and the Franka table a finger
    // without its mimic.
    let err = RobotModel::from_urdf_str(EMBEDDED_FRANKA_URDF)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("shoulder_pan_joint") || err.contains("panda_"),
        "{err}"
    );
    let no_mimic = EMBEDDED_FRANKA_URDF.replace(
        r#"<mimic joint="panda_finger_joint1" multiplier="1" offset="0"/>"#,
        "",
    );
    let err = RobotModel::from_urdf_robot(&no_mimic, "x.urdf", &FRANKA)
        .unwrap_err()
        .to_string();
    assert!(
        err.starts_with("x.urdf: ") && err.contains("panda_finger_joint2"),
        "{err}"
    );
    let revolute_finger = EMBEDDED_FRANKA_URDF.replace(
        r#"<joint name="panda_finger_joint1" type="prismatic">"#,
        r#"<joint name="panda_finger_joint1" type="revolute">"#,
    );
    let err = RobotModel::from_urdf_robot(&revolute_finger, "x.urdf", &FRANKA)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("panda_finger_joint1") && err.contains("prismatic"),
        "{err}"
    );
    assert_eq!(joints::ROBOTS[0], &joints::UR5_ADAPT_HAND);
}

#[test]
fn committed_urdfs_are_what_the_generator_writes() {
    // The generator writes assets/*.urdf under its working directory.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = std::env::temp_dir().join(format!("dexbridge-urdf-gen-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("assets")).unwrap();
    let status = std::process::Command::new("python3")
        .arg(root.join("assets/gen/make_urdf.py"))
        .current_dir(&dir)
        .status()
        .expect("python3 runs the URDF generator");
    assert!(status.success());
    for name in [
        "ur5_adapt_hand.urdf",
        "franka.urdf",
        "franka_adapt_hand.urdf",
    ] {
        let generated = std::fs::read_to_string(dir.join("assets").join(name)).unwrap();
        let committed = std::fs::read_to_string(root.join("assets").join(name)).unwrap();
        assert!(
            generated == committed,
            "assets/{name} differs from make_urdf.py's output"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
