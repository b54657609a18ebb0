//! What the kinematics tests of both robots share.

use dexbridge_robot::kinematics::{self, RobotModel};
use nalgebra::Isometry3;

/// Asserts `a` and `b` agree within `tol` in position (m) and rotation (rad).
pub fn assert_pose_close(a: &Isometry3<f64>, b: &Isometry3<f64>, tol: f64, what: &str) {
    let (dp, dr) = kinematics::pose_error(a, b);
    assert!(
        dp < tol && dr < tol,
        "{what}: position error {dp:e} m, rotation error {dr:e} rad"
    );
}

/// Asserts every link's own chain agrees with the one-pass tree walk at
/// the full joint positions `full`.
pub fn assert_chains_match_the_tree(m: &RobotModel, full: &[f64]) {
    let all = m.link_poses(full).unwrap();
    for (li, l) in m.links().iter().enumerate() {
        assert_pose_close(
            &m.chain(&l.name).unwrap().pose(full).unwrap(),
            &all[li],
            1e-12,
            &l.name,
        );
    }
}
