//! UR5 (CB series) arm kinematics from its standard DH parameters.
//!
//! Frames follow `assets/gen/make_urdf.py`: `base_link` is DH frame 0 turned
//! 180° about z and `tool0` is DH frame 6, so
//! `T_base_link_tool0(q) = Rz(pi) * prod_i Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`.
//!
//! [`ik`] returns every analytic solution (up to 8) of a tool0 pose;
//! [`ik_nearest`] picks the one closest to a given configuration and falls
//! back to damped least squares ([`ik_dls`]) where the closed form loses
//! accuracy near a singularity.

use nalgebra::{Isometry3, Matrix6, Point3, Translation3, UnitQuaternion, Vector3, Vector6};
use std::f64::consts::{FRAC_PI_2, PI, TAU};

use super::KinematicsError;

/// DH link offsets `d_i`, m.
pub const D: [f64; 6] = [0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823];
/// DH link lengths `a_i`, m.
pub const A: [f64; 6] = [0.0, -0.425, -0.39225, 0.0, 0.0, 0.0];
/// DH link twists `alpha_i`, rad.
pub const ALPHA: [f64; 6] = [FRAC_PI_2, 0.0, 0.0, FRAC_PI_2, -FRAC_PI_2, 0.0];
/// Joint position limits `(lower, upper)`, rad: ±2pi, the elbow ±pi.
pub const LIMITS: [(f64, f64); 6] = [
    (-TAU, TAU),
    (-TAU, TAU),
    (-PI, PI),
    (-TAU, TAU),
    (-TAU, TAU),
    (-TAU, TAU),
];
/// Default weights of the joint distance [`ik_nearest`] minimises: the
/// proximal joints move more mass and sweep more space, so they count more.
pub const DEFAULT_WEIGHTS: [f64; 6] = [2.0, 2.0, 1.5, 1.0, 1.0, 1.0];
/// Position residual (m) below which a solution is accepted.
pub const POSITION_TOLERANCE: f64 = 1e-6;
/// Rotation residual (rad) below which a solution is accepted.
pub const ROTATION_TOLERANCE: f64 = 1e-6;
/// The shoulder (joint 2 axis origin) in base_link, m.
pub const SHOULDER: [f64; 3] = [0.0, 0.0, D[0]];

/// Upper bound of |tool0 - shoulder| over all configurations, m.
pub fn reach() -> f64 {
    let planar = -A[1] - A[2] + D[4];
    (planar * planar + D[3] * D[3]).sqrt() + D[5]
}

/// `sin q5` below which the wrist counts as singular (joints 4 and 6 aligned).
const WRIST_SINGULAR: f64 = 1e-10;
/// How far an `acos`/`asin` argument may leave [-1, 1] and still be clamped.
const CLAMP_SLACK: f64 = 1e-6;

/// One DH factor `Rz(q) Tz(d) Tx(a) Rx(alpha)`.
pub fn dh(q: f64, d: f64, a: f64, alpha: f64) -> Isometry3<f64> {
    let (s, c) = q.sin_cos();
    let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), q)
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), alpha);
    Isometry3::from_parts(Translation3::new(a * c, a * s, d), rot)
}

/// DH frame 0 in base_link: a half turn about z.
pub fn base_turn() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), PI),
    )
}

/// DH frames 0..=6 in base_link (`frames[6]` is tool0).
pub fn frames(q: &[f64; 6]) -> [Isometry3<f64>; 7] {
    let mut out = [base_turn(); 7];
    for i in 0..6 {
        out[i + 1] = out[i] * dh(q[i], D[i], A[i], ALPHA[i]);
    }
    out
}

/// Pose of tool0 in base_link.
pub fn fk(q: &[f64; 6]) -> Isometry3<f64> {
    frames(q)[6]
}

/// Geometric Jacobian of tool0 in base_link: rows 0..3 the linear velocity of
/// the tool0 origin, rows 3..6 the angular velocity, per unit joint rate.
pub fn jacobian(q: &[f64; 6]) -> Matrix6<f64> {
    let f = frames(q);
    let pe = f[6].translation.vector;
    let mut j = Matrix6::zeros();
    for (i, frame) in f.iter().take(6).enumerate() {
        // Joint i turns about z of DH frame i (frame i-1 in 1-based DH terms).
        let z = frame.rotation * Vector3::z();
        let lin = z.cross(&(pe - frame.translation.vector));
        j.fixed_view_mut::<3, 1>(0, i).copy_from(&lin);
        j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
    }
    j
}

/// How an IK solution was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IkMethod {
    /// The closed-form solver.
    Analytic,
    /// Damped least squares (near a singularity).
    Dls,
}

impl IkMethod {
    /// Lower-case name for reports.
    pub fn as_str(self) -> &'static str {
        match self {
            IkMethod::Analytic => "analytic",
            IkMethod::Dls => "dls",
        }
    }
}

/// A verified IK solution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkSolution {
    /// Joint positions inside [`LIMITS`].
    pub q: [f64; 6],
    /// How it was found.
    pub method: IkMethod,
    /// |FK(q) - target| position, m.
    pub position_error: f64,
    /// Rotation angle between FK(q) and the target, rad.
    pub rotation_error: f64,
}

/// Wraps `x` into (-pi, pi].
pub fn wrap_pi(x: f64) -> f64 {
    let mut y = x.rem_euclid(TAU);
    if y > PI {
        y -= TAU;
    }
    y
}

/// The 2pi-equivalent of `x` inside `[lo, hi]` nearest to `near`, if any.
pub fn wrap_near(x: f64, near: f64, (lo, hi): (f64, f64)) -> Option<f64> {
    // Slack for limits printed with 12 digits (e.g. 6.28318530718).
    const EPS: f64 = 1e-9;
    let base = x + TAU * ((near - x) / TAU).round();
    [
        base,
        base - TAU,
        base + TAU,
        base - 2.0 * TAU,
        base + 2.0 * TAU,
    ]
    .into_iter()
    .filter(|c| *c >= lo - EPS && *c <= hi + EPS)
    .map(|c| c.clamp(lo, hi))
    .min_by(|a, b| (a - near).abs().total_cmp(&(b - near).abs()))
}

/// Weighted squared joint distance `sum w_i (a_i - b_i)^2`.
pub fn weighted_distance(a: &[f64; 6], b: &[f64; 6], w: &[f64; 6]) -> f64 {
    (0..6).map(|i| w[i] * (a[i] - b[i]).powi(2)).sum()
}

fn check_finite_pose(pose: &Isometry3<f64>) -> Result<(), KinematicsError> {
    let ok = pose.translation.vector.iter().all(|v| v.is_finite())
        && pose.rotation.coords.iter().all(|v| v.is_finite());
    if ok {
        Ok(())
    } else {
        Err(KinematicsError::NonFinite("the target pose"))
    }
}

fn unreachable(pose: &Isometry3<f64>, reason: &'static str) -> KinematicsError {
    let distance = (pose.translation.vector - Vector3::from(SHOULDER)).norm();
    let reason = if distance > reach() {
        "beyond the arm's reach"
    } else {
        reason
    };
    KinematicsError::Unreachable {
        distance,
        reach: reach(),
        reason,
    }
}

fn clamp_unit(x: f64) -> Option<f64> {
    if x.abs() <= 1.0 + CLAMP_SLACK {
        Some(x.clamp(-1.0, 1.0))
    } else {
        None
    }
}

/// Raw closed-form candidates, angles in (-pi, pi], not yet verified. With the
/// wrist singular, q6 is set to `q6_hint` and q4 takes up the rest.
fn analytic(pose: &Isometry3<f64>, q6_hint: f64) -> Result<Vec<[f64; 6]>, &'static str> {
    let t06 = base_turn().inverse() * pose;
    let m = t06.rotation.to_rotation_matrix().into_inner();
    let p06 = t06.translation.vector;
    let p05 = p06 - D[5] * m.column(2);

    // q1: the wrist point must sit d4 off the plane of the arm.
    let rxy = p05.x.hypot(p05.y);
    if rxy < 1e-12 {
        return Err("wrist centre on the base axis");
    }
    let c1arg = clamp_unit(D[3] / rxy).ok_or("wrist centre too close to the base axis")?;
    let phi = p05.y.atan2(p05.x);
    let psi = c1arg.acos();

    let mut out = Vec::with_capacity(8);
    let mut reason = "beyond the arm's reach";
    for q1 in [phi + psi + FRAC_PI_2, phi - psi + FRAC_PI_2] {
        let (s1, c1) = q1.sin_cos();
        // z1 (the joint 2/3/4 axis) in frame 6 is (s5 c6, -s5 s6, c5); the rows
        // of R06 are frame 0's axes in frame 6. atan2 keeps q5 accurate near 0.
        let zx = s1 * m[(0, 0)] - c1 * m[(1, 0)];
        let zy = s1 * m[(0, 1)] - c1 * m[(1, 1)];
        let c5 = s1 * m[(0, 2)] - c1 * m[(1, 2)];
        let s5_abs = zx.hypot(zy);
        for sign in [1.0, -1.0] {
            let q5 = (sign * s5_abs).atan2(c5);
            if s5_abs >= WRIST_SINGULAR {
                let q6 = (-sign * zy).atan2(sign * zx);
                if !arm_plane(&t06, q1, q5, q6, &mut out) {
                    reason = "elbow cannot stretch or fold that far";
                }
                continue;
            }
            // Wrist singular: joints 2, 3, 4 and 6 are parallel and q6 is free
            // along a self-motion; take the q6 nearest the hint that closes the arm.
            let found = (0..32).any(|k| {
                let step = (k as f64 / 2.0).ceil() * if k % 2 == 1 { 1.0 } else { -1.0 };
                arm_plane(&t06, q1, q5, q6_hint + step * PI / 16.0, &mut out)
            });
            if !found {
                reason = "elbow cannot stretch or fold that far";
            }
        }
    }
    if out.is_empty() {
        Err(reason)
    } else {
        Ok(out)
    }
}

fn verify(q: &[f64; 6], pose: &Isometry3<f64>, method: IkMethod) -> Option<IkSolution> {
    let (dp, dr) = super::pose_error(&fk(q), pose);
    (dp < POSITION_TOLERANCE && dr < ROTATION_TOLERANCE).then_some(IkSolution {
        q: *q,
        method,
        position_error: dp,
        rotation_error: dr,
    })
}

/// Given q1, q5, q6: solves the planar q2, q3, q4 (both elbow branches) and
/// pushes the solutions; false if the elbow cannot reach.
fn arm_plane(t06: &Isometry3<f64>, q1: f64, q5: f64, q6: f64, out: &mut Vec<[f64; 6]>) -> bool {
    let t01 = dh(q1, D[0], A[0], ALPHA[0]);
    let t46 = dh(q5, D[4], A[4], ALPHA[4]) * dh(q6, D[5], A[5], ALPHA[5]);
    let t14 = t01.inverse() * t06 * t46.inverse();
    // Frame 3's origin in frame 1 (z3 = y4, frame 4 sits d4 along it).
    let p13 = t14 * Point3::new(0.0, -D[3], 0.0);
    let (px, py) = (p13.x, p13.y);
    let n2 = px * px + py * py;
    let Some(c3) = clamp_unit((n2 - A[1] * A[1] - A[2] * A[2]) / (2.0 * A[1] * A[2])) else {
        return false;
    };
    for q3 in [c3.acos(), -c3.acos()] {
        let s3 = q3.sin();
        let q2 = py.atan2(px) - (A[2] * s3).atan2(A[1] + A[2] * c3);
        let t13 = dh(q2, D[1], A[1], ALPHA[1]) * dh(q3, D[2], A[2], ALPHA[2]);
        let r34 = (t13.inverse() * t14)
            .rotation
            .to_rotation_matrix()
            .into_inner();
        let q4 = r34[(1, 0)].atan2(r34[(0, 0)]);
        out.push([q1, q2, q3, q4, q5, q6].map(wrap_pi));
    }
    true
}

/// Verified solutions of the closed form, each refined by DLS if it misses.
fn candidates(pose: &Isometry3<f64>, q6_hint: f64) -> Result<Vec<IkSolution>, &'static str> {
    let raw = analytic(pose, q6_hint)?;
    let mut out: Vec<IkSolution> = Vec::with_capacity(raw.len());
    for q in raw {
        let sol = verify(&q, pose, IkMethod::Analytic).or_else(|| {
            let r = ik_dls(pose, &q).ok()?;
            Some(IkSolution {
                q: r.q.map(wrap_pi),
                ..r
            })
        });
        if let Some(s) = sol {
            // Branches coincide at shoulder/elbow/wrist singularities.
            if !out
                .iter()
                .any(|o| (0..6).all(|i| wrap_pi(o.q[i] - s.q[i]).abs() < 1e-9))
            {
                out.push(s);
            }
        }
    }
    if out.is_empty() {
        Err("no closed-form branch reproduces the pose")
    } else {
        Ok(out)
    }
}

/// All IK solutions (up to 8) of a tool0 pose in base_link, each verified by
/// FK to [`POSITION_TOLERANCE`]/[`ROTATION_TOLERANCE`] and with every angle in
/// (-pi, pi] (inside [`LIMITS`]). With the wrist singular (q5 = 0 or pi) q6 is
/// free and set to 0. Use [`wrap_near`] for other 2pi-equivalents.
pub fn ik(pose: &Isometry3<f64>) -> Result<Vec<[f64; 6]>, KinematicsError> {
    check_finite_pose(pose)?;
    candidates(pose, 0.0)
        .map(|c| c.into_iter().map(|s| s.q).collect())
        .map_err(|reason| unreachable(pose, reason))
}

/// The IK solution nearest to `near` under [`DEFAULT_WEIGHTS`].
pub fn ik_nearest(pose: &Isometry3<f64>, near: &[f64; 6]) -> Result<[f64; 6], KinematicsError> {
    ik_nearest_weighted(pose, near, &DEFAULT_WEIGHTS).map(|s| s.q)
}

/// The IK solution within [`LIMITS`] minimising the weighted joint distance
/// to `near`, with how it was found and its residual. Each analytic solution
/// is moved to the 2pi-equivalents nearest `near`; if none reproduces the
/// pose (close to a singularity), damped least squares from `near` decides;
/// on the wrist singularity its result competes with the closed form's.
pub fn ik_nearest_weighted(
    pose: &Isometry3<f64>,
    near: &[f64; 6],
    weights: &[f64; 6],
) -> Result<IkSolution, KinematicsError> {
    check_finite_pose(pose)?;
    if near.iter().any(|v| !v.is_finite()) {
        return Err(KinematicsError::NonFinite("the reference configuration"));
    }
    let found = match candidates(pose, near[5]) {
        Ok(mut c) => {
            // On the wrist singularity the solutions form a continuum: DLS
            // from `near` finds the member closest to it.
            if c.iter().any(|s| s.q[4].sin().abs() < 1e-6) {
                if let Ok(s) = ik_dls(pose, near) {
                    c.push(s);
                }
            }
            c
        }
        Err(reason) => match ik_dls(pose, near) {
            Ok(s) => vec![s],
            Err(_) => return Err(unreachable(pose, reason)),
        },
    };
    found
        .into_iter()
        .filter_map(|s| {
            let mut q = [0.0; 6];
            for i in 0..6 {
                q[i] = wrap_near(s.q[i], near[i], LIMITS[i])?;
            }
            Some(IkSolution { q, ..s })
        })
        .min_by(|a, b| {
            weighted_distance(&a.q, near, weights)
                .total_cmp(&weighted_distance(&b.q, near, weights))
        })
        .ok_or_else(|| unreachable(pose, "no solution inside the joint limits"))
}

/// Damped least squares from `start` on the geometric Jacobian
/// (Levenberg–Marquardt damping). Accepts when the residual is below
/// [`POSITION_TOLERANCE`] and [`ROTATION_TOLERANCE`]; the result is moved
/// into [`LIMITS`] near `start`.
pub fn ik_dls(pose: &Isometry3<f64>, start: &[f64; 6]) -> Result<IkSolution, KinematicsError> {
    check_finite_pose(pose)?;
    const MAX_ITER: usize = 500;
    const MAX_STEP: f64 = 0.3;
    let err_of = |q: &[f64; 6]| -> Vector6<f64> {
        let t = fk(q);
        let ep = pose.translation.vector - t.translation.vector;
        let er = (pose.rotation * t.rotation.inverse()).scaled_axis();
        Vector6::new(ep.x, ep.y, ep.z, er.x, er.y, er.z)
    };
    let mut q = *start;
    let mut e = err_of(&q);
    let mut lambda = 1e-3;
    for _ in 0..MAX_ITER {
        let ep = e.fixed_rows::<3>(0).norm();
        let er = e.fixed_rows::<3>(3).norm();
        if ep < POSITION_TOLERANCE * 0.1 && er < ROTATION_TOLERANCE * 0.1 {
            break;
        }
        let j = jacobian(&q);
        let jjt = j * j.transpose() + Matrix6::identity() * (lambda * lambda);
        let Some(y) = jjt.cholesky().map(|c| c.solve(&e)) else {
            lambda *= 10.0;
            continue;
        };
        let mut dq = j.transpose() * y;
        let norm = dq.norm();
        if norm > MAX_STEP {
            dq *= MAX_STEP / norm;
        }
        let mut trial = q;
        for i in 0..6 {
            trial[i] += dq[i];
        }
        let e_trial = err_of(&trial);
        if e_trial.norm() < e.norm() {
            q = trial;
            e = e_trial;
            lambda = (lambda * 0.3).max(1e-9);
        } else {
            lambda = (lambda * 5.0).min(10.0);
        }
    }
    let mut wrapped = [0.0; 6];
    for i in 0..6 {
        wrapped[i] = wrap_near(q[i], start[i], LIMITS[i])
            .ok_or_else(|| unreachable(pose, "damped least squares left the joint limits"))?;
    }
    verify(&wrapped, pose, IkMethod::Dls)
        .ok_or_else(|| unreachable(pose, "damped least squares did not converge"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_configuration_matches_hand_computed_pose() {
        // At q = 0 in DH frame 0: x = a2 + a3, y = -(d4 + d6)... turned by pi about z.
        let t = fk(&[0.0; 6]);
        let p = t.translation.vector;
        let expect = Vector3::new(-(A[1] + A[2]), D[3] + D[5], D[0] - D[4]);
        assert!((p - expect).norm() < 1e-12, "{p:?} vs {expect:?}");
    }

    #[test]
    fn wrap_near_respects_limits() {
        assert!((wrap_near(-0.1, 6.0, LIMITS[0]).unwrap() - (TAU - 0.1)).abs() < 1e-12);
        assert!((wrap_near(0.1, -6.0, LIMITS[0]).unwrap() - (0.1 - TAU)).abs() < 1e-12);
        // 0.1 + 2pi is outside the limit; the elbow cannot take -0.1 + 2pi.
        assert!((wrap_near(0.1, 6.0, LIMITS[0]).unwrap() - 0.1).abs() < 1e-12);
        assert!((wrap_near(-0.1, 6.0, LIMITS[2]).unwrap() + 0.1).abs() < 1e-12);
        assert!((wrap_pi(3.0 * PI) - PI).abs() < 1e-12);
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let q = [0.3, -1.1, 1.4, -0.7, 0.9, 2.0];
        let j = jacobian(&q);
        let t0 = fk(&q);
        let h = 1e-7;
        for i in 0..6 {
            let mut qh = q;
            qh[i] += h;
            let t1 = fk(&qh);
            let v = (t1.translation.vector - t0.translation.vector) / h;
            let w = (t1.rotation * t0.rotation.inverse()).scaled_axis() / h;
            for r in 0..3 {
                assert!((j[(r, i)] - v[r]).abs() < 1e-5, "lin {r},{i}");
                assert!((j[(r + 3, i)] - w[r]).abs() < 1e-5, "ang {r},{i}");
            }
        }
    }
}
