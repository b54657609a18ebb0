//! `dexbridge robot` end to end: fk -> ik round trips through JSON, info, and
//! bad input (unreachable poses, wrong argument counts, bad quaternions).

use crate::common::{fails, fails_one_line, json, ok};

fn floats(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

fn strs(v: &[f64]) -> Vec<String> {
    v.iter().map(|x| format!("{x:e}")).collect()
}

#[test]
fn fk_then_ik_round_trips_through_json() {
    let configs: [[f64; 6]; 3] = [
        [0.3, -1.2, 1.4, -0.6, 1.1, -0.5],
        [-2.0, -0.7, -1.9, 2.5, -0.8, 3.0],
        [1.0, -2.0, 0.5, -1.0, 2.0, 0.25],
    ];
    for q in configs {
        let qs = strs(&q);
        let mut args = vec!["robot", "fk", "--json", "--joints"];
        args.extend(qs.iter().map(String::as_str));
        let fk = json(&args);
        let mut pose = floats(&fk["position"]);
        pose.extend(floats(&fk["quaternion"]));
        assert_eq!(pose.len(), 7);

        let ps = strs(&pose);
        let mut args = vec!["robot", "ik", "--json", "--pose"];
        args.extend(ps.iter().map(String::as_str));
        args.push("--near");
        args.extend(qs.iter().map(String::as_str));
        let ik = json(&args);
        let got = floats(&ik["joints"]);
        for i in 0..6 {
            assert!((got[i] - q[i]).abs() < 1e-6, "{q:?} -> {got:?}");
        }
        assert_eq!(ik["method"], "analytic");
        let sols = ik["solutions"].as_array().unwrap();
        assert!(!sols.is_empty() && sols.len() <= 8);

        // Every listed solution maps back to the same pose.
        for s in sols {
            let ss = strs(&floats(s));
            let mut args = vec!["robot", "fk", "--json", "--joints"];
            args.extend(ss.iter().map(String::as_str));
            let back = json(&args);
            let mut p2 = floats(&back["position"]);
            p2.extend(floats(&back["quaternion"]));
            let dot: f64 = (3..7).map(|i| pose[i] * p2[i]).sum();
            assert!(
                (0..3).all(|i| (pose[i] - p2[i]).abs() < 1e-6),
                "{pose:?} vs {p2:?}"
            );
            assert!(dot.abs() > 1.0 - 1e-9, "{pose:?} vs {p2:?}");
        }
    }
}

#[test]
fn fk_text_output_and_negative_values() {
    let out = ok(&[
        "robot", "fk", "--joints", "0", "-1.5708", "1.5708", "-1.5708", "-1.5708", "0",
    ]);
    assert!(
        out.contains("position (m):") && out.contains("quaternion (w x y z):"),
        "{out}"
    );
}

#[test]
fn ik_normalises_the_quaternion() {
    let fk = json(&[
        "robot", "fk", "--json", "--joints", "0.2", "-1.0", "1.2", "-1.7", "-1.5", "0.4",
    ]);
    let mut pose = floats(&fk["position"]);
    pose.extend(floats(&fk["quaternion"]).iter().map(|x| 3.0 * x));
    let ps = strs(&pose);
    let mut args = vec!["robot", "ik", "--json", "--pose"];
    args.extend(ps.iter().map(String::as_str));
    let ik = json(&args);
    assert!(ik["position_error"].as_f64().unwrap() < 1e-6);
    let q = floats(&ik["joints"]);
    // Default reference is 0 -pi/2 pi/2 -pi/2 -pi/2 0: this pose is on the same branch.
    let expect = [0.2, -1.0, 1.2, -1.7, -1.5, 0.4];
    assert!((0..6).all(|i| (q[i] - expect[i]).abs() < 1e-6), "{q:?}");
}

#[test]
fn unreachable_pose_exits_non_zero_with_one_line() {
    let e = fails_one_line(&["robot", "ik", "--pose", "2", "0", "0.5", "1", "0", "0", "0"]);
    assert!(
        e.contains("unreachable") && e.contains("reaches at most"),
        "{e}"
    );
}

#[test]
fn bad_quaternions_are_refused() {
    let e = fails_one_line(&[
        "robot", "ik", "--pose", "0.4", "0.1", "0.3", "0", "0", "0", "0",
    ]);
    assert!(e.contains("quaternion") && e.contains("non-zero"), "{e}");
    let e = fails_one_line(&[
        "robot", "ik", "--pose", "0.4", "0.1", "0.3", "NaN", "0", "0", "1",
    ]);
    assert!(e.contains("quaternion"), "{e}");
    let e = fails_one_line(&["robot", "fk", "--joints", "0", "0", "inf", "0", "0", "0"]);
    assert!(e.contains("elbow_joint") && e.contains("finite"), "{e}");
}

#[test]
fn wrong_argument_counts_are_errors() {
    for args in [
        &["robot", "fk", "--joints", "0", "0", "0"][..],
        &["robot", "fk", "--joints", "0", "0", "0", "0", "0", "0", "0"][..],
        &["robot", "fk"][..],
        &["robot", "ik", "--pose", "0.4", "0.1", "0.3", "1", "0", "0"][..],
        &[
            "robot", "ik", "--pose", "0.4", "0.1", "0.3", "1", "0", "0", "0", "--near", "0", "0",
        ][..],
        &["robot", "fk", "--joints", "0", "0", "x", "0", "0", "0"][..],
    ] {
        let e = fails(args);
        assert!(e.contains("error"), "{args:?}: {e}");
    }
}

#[test]
fn near_outside_limits_is_refused() {
    let e = fails_one_line(&[
        "robot", "ik", "--pose", "0.4", "0.1", "0.3", "0", "1", "0", "0", "--near", "0", "0", "4",
        "0", "0", "0",
    ]);
    assert!(e.contains("elbow_joint") && e.contains("limits"), "{e}");
}

#[test]
fn info_lists_joints_couplings_and_masses() {
    let v = json(&["robot", "info", "--json"]);
    assert_eq!(v["movable"], 28);
    assert_eq!(v["action"], 21);
    assert_eq!(v["coupled"], 7);
    let joints = v["joints"].as_array().unwrap();
    let find = |n: &str| {
        joints
            .iter()
            .find(|j| j["name"] == n)
            .unwrap_or_else(|| panic!("{n}"))
    };
    assert_eq!(find("elbow_joint")["action_index"], 2);
    assert_eq!(
        find("little_spread_joint")["coupled"]["leader"],
        "index_spread_joint"
    );
    assert_eq!(find("little_spread_joint")["coupled"]["ratio"], -1.5);
    assert_eq!(find("index_tip_fixed_joint")["type"], "fixed");
    let hand = v["hand_mass"].as_f64().unwrap();
    assert!((hand - 1.6).abs() < 0.01, "{hand}");

    let text = ok(&["robot", "info"]);
    assert!(
        text.contains("= -1.5 x index_spread_joint") && text.contains("hand mass"),
        "{text}"
    );
}

#[test]
fn urdf_option_reads_a_file_and_reports_bad_ones() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("robot.urdf");
    std::fs::write(&good, dexbridge_robot::kinematics::EMBEDDED_URDF).unwrap();
    let g = good.to_str().unwrap();
    let a = json(&[
        "robot", "fk", "--json", "--urdf", g, "--joints", "0.1", "0.2", "0.3", "0.4", "0.5", "0.6",
    ]);
    let b = json(&[
        "robot", "fk", "--json", "--joints", "0.1", "0.2", "0.3", "0.4", "0.5", "0.6",
    ]);
    assert_eq!(a, b);

    let bad = dir.path().join("bad.urdf");
    let text = dexbridge_robot::kinematics::EMBEDDED_URDF.replace(
        r#"<mimic joint="ring_pip_joint" multiplier="1" offset="0"/>"#,
        "",
    );
    std::fs::write(&bad, text).unwrap();
    let e = fails_one_line(&["robot", "info", "--urdf", bad.to_str().unwrap()]);
    assert!(
        e.contains("bad.urdf") && e.contains("ring_dip_joint"),
        "{e}"
    );

    let e = fails_one_line(&["robot", "info", "--urdf", "/nonexistent/x.urdf"]);
    assert!(e.contains("/nonexistent/x.urdf"), "{e}");
}

#[test]
fn ik_at_the_wrist_singularity_stays_near_the_reference() {
    let q = [0.4, -1.1, 1.3, -0.9, 0.0, 0.7];
    let qs = strs(&q);
    let mut args = vec!["robot", "fk", "--json", "--joints"];
    args.extend(qs.iter().map(String::as_str));
    let fk = json(&args);
    let mut pose = floats(&fk["position"]);
    pose.extend(floats(&fk["quaternion"]));
    let ps = strs(&pose);
    let mut args = vec!["robot", "ik", "--json", "--pose"];
    args.extend(ps.iter().map(String::as_str));
    args.push("--near");
    args.extend(qs.iter().map(String::as_str));
    let ik = json(&args);
    assert!(ik["position_error"].as_f64().unwrap() < 1e-6);
    assert!(ik["rotation_error"].as_f64().unwrap() < 1e-6);
    let got = floats(&ik["joints"]);
    assert!(
        (0..6).all(|i| (got[i] - q[i]).abs() < 1e-3),
        "{got:?} vs {q:?}"
    );
}

/// `robot fk --robot ROBOT --json --joints Q..` as (position, quaternion, the JSON).
fn fk_json(robot: &str, q: &[f64]) -> (Vec<f64>, serde_json::Value) {
    let qs = strs(q);
    let mut args = vec!["robot", "fk", "--robot", robot, "--joints"];
    args.extend(qs.iter().map(String::as_str));
    // Flags may follow the joint values, as for the UR5.
    args.push("--json");
    let v = json(&args);
    let mut pose = floats(&v["position"]);
    pose.extend(floats(&v["quaternion"]));
    (pose, v)
}

const PANDA_LIMITS: [(f64, f64); 7] = dexbridge_robot::joints::PANDA_LIMITS;

#[test]
fn franka_fk_gives_panda_link8_in_panda_link0_with_the_ur5_keys() {
    let (pose, v) = fk_json("franka", &[0.0; 7]);
    // q = 0: the arm upright, a6 = 0.088 out along x, the flange pointing down.
    let want = [0.088, 0.0, 0.333 + 0.316 + 0.384 - 0.107];
    assert!(
        (0..3).all(|i| (pose[i] - want[i]).abs() < 1e-12),
        "{pose:?}"
    );
    assert_eq!(
        (v["link"].as_str(), v["frame"].as_str()),
        (Some("panda_link8"), Some("panda_link0"))
    );
    let (_, ur5) = fk_json("ur5-adapt-hand", &[0.0; 6]);
    let keys = |v: &serde_json::Value| {
        let mut k: Vec<String> = v.as_object().unwrap().keys().cloned().collect();
        k.sort();
        k
    };
    assert_eq!(keys(&v), keys(&ur5));
    // The Panda with the Adapt Hand has the same arm.
    let q = [0.4, -0.3, 0.2, -2.0, 0.1, 1.7, -0.8];
    assert_eq!(fk_json("franka", &q).0, fk_json("franka-adapt-hand", &q).0);
    // The default robot is the UR5 + Adapt Hand, output unchanged.
    let text = ok(&["robot", "fk", "--joints", "0", "0", "0", "0", "0", "0"]);
    assert!(text.starts_with("tool0 in base_link\n"), "{text}");
    let text = ok(&[
        "robot", "fk", "--robot", "franka", "--joints", "0", "0", "0", "-1", "0", "1", "0",
    ]);
    assert!(text.starts_with("panda_link8 in panda_link0\n"), "{text}");
}

#[test]
fn franka_fk_then_ik_round_trips_within_the_limits() {
    let configs: [[f64; 7]; 3] = [
        [0.3, -0.5, 0.2, -2.1, 0.4, 1.8, -0.6],
        [-1.2, 0.6, -0.9, -1.0, 1.5, 2.5, 2.0],
        [2.0, -1.2, 1.8, -2.8, -1.9, 0.5, -2.2],
    ];
    for robot in ["franka", "franka-adapt-hand"] {
        for (k, q) in configs.iter().enumerate() {
            let (pose, _) = fk_json(robot, q);
            let ps = strs(&pose);
            let mut args = vec!["robot", "ik", "--robot", robot, "--pose"];
            args.extend(ps.iter().map(String::as_str));
            // Start from the default ready pose for one, from the answer for another.
            let qs = strs(q);
            if k == 1 {
                args.push("--near");
                args.extend(qs.iter().map(String::as_str));
            }
            args.push("--json");
            let ik = json(&args);
            assert_eq!(ik["method"], "differential");
            let got = floats(&ik["joints"]);
            assert_eq!(got.len(), 7);
            for (i, v) in got.iter().enumerate() {
                let (lo, hi) = PANDA_LIMITS[i];
                assert!((lo..=hi).contains(v), "{robot} {q:?}: joint {i} = {v}");
            }
            let (back, _) = fk_json(robot, &got);
            assert!(
                (0..3).all(|i| (back[i] - pose[i]).abs() < 1e-4),
                "{pose:?} vs {back:?}"
            );
            let dot: f64 = (3..7).map(|i| pose[i] * back[i]).sum();
            assert!(
                2.0 * dot.abs().min(1.0).acos() < 1e-3,
                "{pose:?} vs {back:?}"
            );
            if k == 1 {
                // Started on a solution, null-space centring moves it toward
                // the middle of the limits, keeping the pose.
                let mid: Vec<f64> = PANDA_LIMITS
                    .iter()
                    .map(|(lo, hi)| 0.5 * (lo + hi))
                    .collect();
                let dist = |v: &[f64]| (0..7).map(|i| (v[i] - mid[i]).powi(2)).sum::<f64>();
                assert!(dist(&got) < dist(q) - 1e-3, "{got:?} from {q:?}");
            }
        }
    }
    let text = ok(&[
        "robot", "ik", "--robot", "franka", "--pose", "0.4", "0.1", "0.5", "0", "1", "0", "0",
    ]);
    assert!(
        text.contains("joints (rad):") && text.contains("differential"),
        "{text}"
    );
}

#[test]
fn wrong_joint_counts_name_the_robot_and_the_count() {
    let e = fails_one_line(&[
        "robot", "fk", "--robot", "franka", "--joints", "0", "0", "0", "-1", "0", "1",
    ]);
    assert!(e.contains("franka") && e.contains("needs 7"), "{e}");
    let e = fails_one_line(&["robot", "fk", "--joints", "0", "0", "0", "0", "0", "0", "0"]);
    assert!(e.contains("ur5-adapt-hand") && e.contains("needs 6"), "{e}");
    let e = fails_one_line(&[
        "robot",
        "ik",
        "--robot",
        "franka-adapt-hand",
        "--pose",
        "0.4",
        "0.1",
        "0.5",
        "0",
        "1",
        "0",
        "0",
        "--near",
        "0",
        "0",
        "0",
        "-1",
        "0",
        "1",
    ]);
    assert!(
        e.contains("franka-adapt-hand") && e.contains("needs 7"),
        "{e}"
    );
    let e = fails_one_line(&[
        "robot", "ik", "--pose", "0.4", "0.1", "0.3", "0", "1", "0", "0", "--near", "0", "-1.5",
        "1.5", "-1.5", "-1.5", "0", "0.5",
    ]);
    assert!(e.contains("ur5-adapt-hand") && e.contains("needs 6"), "{e}");
    let e = fails_one_line(&[
        "robot", "ik", "--robot", "franka", "--pose", "0.4", "0.1", "0.5", "0", "1", "0", "0",
        "--near", "0", "0", "0", "0", "0", "1", "0",
    ]);
    assert!(e.contains("panda_joint4") && e.contains("limits"), "{e}");
    let e = fails_one_line(&[
        "robot", "ik", "--robot", "franka", "--pose", "1.2", "0", "0.5", "1", "0", "0", "0",
    ]);
    assert!(e.contains("franka") && e.contains("reach"), "{e}");
    let e = fails(&["robot", "info", "--robot", "panda"]);
    assert!(e.contains("franka-adapt-hand"), "{e}");
}

#[test]
fn franka_info_lists_joints_mimics_and_masses() {
    let v = json(&["robot", "info", "--robot", "franka", "--json"]);
    assert_eq!(
        (
            v["movable"].as_u64(),
            v["action"].as_u64(),
            v["coupled"].as_u64()
        ),
        (Some(9), Some(8), Some(1))
    );
    let joints = v["joints"].as_array().unwrap();
    let find = |n: &str| {
        joints
            .iter()
            .find(|j| j["name"] == n)
            .unwrap_or_else(|| panic!("{n}"))
    };
    assert_eq!(find("panda_joint4")["upper"], -0.0698);
    assert_eq!(find("panda_joint7")["velocity"], 2.61);
    assert_eq!(find("panda_joint1")["effort"], 87.0);
    assert_eq!(find("panda_finger_joint1")["type"], "prismatic");
    assert_eq!(find("panda_finger_joint1")["action_index"], 7);
    assert_eq!(
        find("panda_finger_joint2")["coupled"]["leader"],
        "panda_finger_joint1"
    );
    let links = v["links"].as_array().unwrap();
    let mass = |n: &str| {
        links.iter().find(|l| l["name"] == n).unwrap()["mass"]
            .as_f64()
            .unwrap()
    };
    assert_eq!(mass("panda_link1"), 4.971);
    assert!((v["hand_mass"].as_f64().unwrap() - 0.76).abs() < 1e-9);
    let text = ok(&["robot", "info", "--robot", "franka"]);
    assert!(
        text.starts_with("franka: 12 joints, 9 movable (8 action, 1 coupled), 13 links")
            && text.contains("= 1 x panda_finger_joint1")
            && text.contains("hand mass (below panda_link8)"),
        "{text}"
    );

    let v = json(&["robot", "info", "--robot", "franka-adapt-hand", "--json"]);
    assert_eq!(
        (
            v["movable"].as_u64(),
            v["action"].as_u64(),
            v["coupled"].as_u64()
        ),
        (Some(29), Some(22), Some(7))
    );
    assert!((v["hand_mass"].as_f64().unwrap() - 1.6).abs() < 0.01);
    // The default is the UR5 + Adapt Hand.
    assert_eq!(
        json(&["robot", "info", "--json"]),
        json(&["robot", "info", "--robot", "ur5-adapt-hand", "--json"])
    );
}
