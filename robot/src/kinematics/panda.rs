//! Franka Panda arm kinematics from Franka's published modified DH parameters.
//!
//! Frames follow `assets/gen/make_urdf.py`: `panda_link<i>` is DH frame `i`
//! in Craig's convention, so
//! `T_link0_link8(q) = prod_i Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(q_i) Tz(d_i) * Tz(0.107)`
//! with the flange `panda_link8` 0.107 m beyond joint 7.
//!
//! The arm is redundant (7 joints for a 6-D pose), so [`ik`] is differential
//! (seed thesis §3.1.2): damped least squares on the 6x7 geometric Jacobian
//! plus a null-space term pulling the joints toward a centre,
//! `dq = J+ e + (I - J+ J) k (q_centre - q)`, with `q_centre` the middle of
//! the limits by default. The iteration goes on after the pose is reached
//! until the centring settles, so the answer is the configuration nearest
//! the centre along the arm's self-motion (locally). Joint limits hold
//! throughout: a joint that would leave its range is frozen for that step
//! and the step is recomputed without it. When one start stalls (a local
//! minimum against the limits), the solver restarts from a fixed sequence of
//! seeds.

use nalgebra::{
    Isometry3, Matrix6, SMatrix, SVector, Translation3, UnitQuaternion, Vector3, Vector6,
};

use super::KinematicsError;
use crate::joints::{PANDA_ARM_DOF, PANDA_LIMITS, PANDA_READY};

/// Number of arm joints.
pub const DOF: usize = PANDA_ARM_DOF;
/// Joint position limits `(lower, upper)`, rad ([`crate::joints::PANDA_LIMITS`]).
pub const LIMITS: [(f64, f64); DOF] = PANDA_LIMITS;
/// The ready pose, rad ([`crate::joints::PANDA_READY`]): [`ik`]'s usual start.
pub const READY: [f64; DOF] = PANDA_READY;
/// Modified DH link lengths `a_{i-1}` of joints 1..7, m.
pub const A: [f64; DOF] = [0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088];
/// Modified DH link offsets `d_i` of joints 1..7, m.
pub const D: [f64; DOF] = [0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0];
/// Modified DH link twists `alpha_{i-1}` of joints 1..7, rad.
pub const ALPHA: [f64; DOF] = [
    0.0,
    -std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_2,
];
/// Flange (`panda_link8`) offset along joint 7's axis, m.
pub const FLANGE: f64 = 0.107;
/// The shoulder (joint 2's origin) in panda_link0, m.
pub const SHOULDER: [f64; 3] = [0.0, 0.0, D[0]];

/// The 6x7 geometric Jacobian: rows 0..3 linear, 3..6 angular velocity.
pub type Jacobian = SMatrix<f64, 6, DOF>;

/// Largest joint step of one iteration (2-norm), rad.
const MAX_STEP: f64 = 0.5;
/// A step that raises the residual is still taken below this residual.
const ACCEPT_BELOW: f64 = 1e-5;
/// A centring step shorter than this (rad) ends the centring.
const SETTLED_STEP: f64 = 1e-4;
/// Centring stops when its step has been halved below this fraction.
const MIN_SCALE: f64 = 1e-3;
/// Iterations allowed to reach the pose again after a centring step.
const REFIT_ITERATIONS: usize = 5;

/// One modified DH factor `Rx(alpha) Tx(a) Rz(q) Tz(d)`.
pub fn dh(alpha: f64, a: f64, q: f64, d: f64) -> Isometry3<f64> {
    let (s, c) = alpha.sin_cos();
    let rot = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), alpha)
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), q);
    Isometry3::from_parts(Translation3::new(a, -s * d, c * d), rot)
}

/// Frames of panda_link0..=panda_link7 in panda_link0 (`frames[0]` is the
/// identity; joint `i` turns about z of `frames[i]`).
pub fn frames(q: &[f64; DOF]) -> [Isometry3<f64>; DOF + 1] {
    let mut out = [Isometry3::identity(); DOF + 1];
    for i in 0..DOF {
        out[i + 1] = out[i] * dh(ALPHA[i], A[i], q[i], D[i]);
    }
    out
}

/// Pose of the flange (panda_link8) in panda_link0.
pub fn fk(q: &[f64; DOF]) -> Isometry3<f64> {
    frames(q)[DOF] * Isometry3::translation(0.0, 0.0, FLANGE)
}

/// Geometric Jacobian of the flange in panda_link0, per unit joint rate.
pub fn jacobian(q: &[f64; DOF]) -> Jacobian {
    let f = frames(q);
    let pe = (f[DOF] * Isometry3::translation(0.0, 0.0, FLANGE))
        .translation
        .vector;
    let mut j = Jacobian::zeros();
    for i in 0..DOF {
        let frame = &f[i + 1];
        let z = frame.rotation * Vector3::z();
        let lin = z.cross(&(pe - frame.translation.vector));
        j.fixed_view_mut::<3, 1>(0, i).copy_from(&lin);
        j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
    }
    j
}

/// The middle of each joint's range, rad: the thesis' null-space target.
pub fn mid_range() -> [f64; DOF] {
    LIMITS.map(|(lo, hi)| 0.5 * (lo + hi))
}

/// Upper bound of |flange - shoulder| over all configurations, m.
pub fn reach() -> f64 {
    D[2].hypot(A[3]) + A[4].hypot(D[4]) + A[6].hypot(FLANGE)
}

/// Whether every joint is inside [`LIMITS`].
pub fn within_limits(q: &[f64; DOF]) -> bool {
    q.iter()
        .zip(LIMITS)
        .all(|(v, (lo, hi))| (lo..=hi).contains(v))
}

/// Settings of [`ik`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkOptions {
    /// Null-space target, rad [default: [`mid_range`]].
    pub centre: [f64; DOF],
    /// Null-space gain `k` per iteration [default: 0.5; 0 turns centring off].
    pub gain: f64,
    /// Iterations from one start before the next start [default: 150].
    pub max_iterations: usize,
    /// Starts tried after the given one [default: 64].
    pub restarts: usize,
    /// Position residual accepted, m [default: 1e-6].
    pub position_tolerance: f64,
    /// Rotation residual accepted, rad [default: 1e-6].
    pub rotation_tolerance: f64,
}

impl Default for IkOptions {
    fn default() -> Self {
        Self {
            centre: mid_range(),
            gain: 0.5,
            max_iterations: 150,
            restarts: 64,
            position_tolerance: 1e-6,
            rotation_tolerance: 1e-6,
        }
    }
}

/// A verified IK solution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkSolution {
    /// Joint positions inside [`LIMITS`], rad.
    pub q: [f64; DOF],
    /// Iterations over all starts.
    pub iterations: usize,
    /// Starts tried (1 when the given start converged).
    pub starts: usize,
    /// |FK(q) - target| position, m.
    pub position_error: f64,
    /// Rotation angle between FK(q) and the target, rad.
    pub rotation_error: f64,
}

fn finite_pose(pose: &Isometry3<f64>) -> bool {
    pose.translation.vector.iter().all(|v| v.is_finite())
        && pose.rotation.coords.iter().all(|v| v.is_finite())
}

fn clamp_to_limits(q: &[f64; DOF]) -> [f64; DOF] {
    std::array::from_fn(|i| q[i].clamp(LIMITS[i].0, LIMITS[i].1))
}

/// Target minus current: position, then the rotation vector (panda_link0 axes).
fn residual(target: &Isometry3<f64>, q: &[f64; DOF]) -> Vector6<f64> {
    let t = fk(q);
    let ep = target.translation.vector - t.translation.vector;
    let er = (target.rotation * t.rotation.inverse()).scaled_axis();
    Vector6::new(ep.x, ep.y, ep.z, er.x, er.y, er.z)
}

/// Element `i` of the Halton sequence in `base`, in [0, 1).
fn halton(mut i: usize, base: usize) -> f64 {
    let (mut f, mut r) = (1.0, 0.0);
    while i > 0 {
        f /= base as f64;
        r += f * (i % base) as f64;
        i /= base;
    }
    r
}

/// The seeds after the given start: the ready pose turned toward the target,
/// the middle of the limits, then Halton points filling the joint box.
fn seed(k: usize, target: &Isometry3<f64>) -> [f64; DOF] {
    const BASES: [usize; DOF] = [2, 3, 5, 7, 11, 13, 17];
    match k {
        0 => {
            let p = target.translation.vector;
            let mut q = READY;
            q[0] = p.y.atan2(p.x).clamp(LIMITS[0].0, LIMITS[0].1);
            q
        }
        1 => mid_range(),
        _ => std::array::from_fn(|i| {
            let (lo, hi) = LIMITS[i];
            lo + halton(k - 1, BASES[i]) * (hi - lo)
        }),
    }
}

#[derive(Clone, Copy)]
struct Local {
    q: [f64; DOF],
    e: Vector6<f64>,
    iterations: usize,
}

fn converged(e: &Vector6<f64>, opts: &IkOptions) -> bool {
    e.fixed_rows::<3>(0).norm() < opts.position_tolerance
        && e.fixed_rows::<3>(3).norm() < opts.rotation_tolerance
}

/// One differential IK run from `start` (clamped into the limits): the pose
/// reached with the centring term on, then [`centre`]d.
fn solve_from(target: &Isometry3<f64>, start: &[f64; DOF], opts: &IkOptions) -> Local {
    let run = approach(
        target,
        &clamp_to_limits(start),
        opts.gain,
        opts,
        opts.max_iterations,
    );
    if converged(&run.e, opts) && opts.gain > 0.0 {
        centre(target, run, opts)
    } else {
        run
    }
}

/// Damped least squares with the null-space term `gain (centre - q)` from
/// `start` until the pose is reached or `budget` iterations are spent.
fn approach(
    target: &Isometry3<f64>,
    start: &[f64; DOF],
    gain: f64,
    opts: &IkOptions,
    budget: usize,
) -> Local {
    let mut q = *start;
    let mut e = residual(target, &q);
    let mut lambda: f64 = 1e-2;
    let mut iterations = 0;
    while iterations < budget && !converged(&e, opts) {
        iterations += 1;
        let dq = dls_step(&q, &e, lambda, gain, &opts.centre);
        let trial = clamp_to_limits(&std::array::from_fn(|i| q[i] + dq[i]));
        let e_trial = residual(target, &trial);
        if e_trial.norm() < e.norm() || e_trial.norm() < ACCEPT_BELOW {
            q = trial;
            e = e_trial;
            lambda = (lambda * 0.5).max(1e-6);
        } else {
            lambda = (lambda * 4.0).min(1.0);
        }
    }
    Local { q, e, iterations }
}

/// One damped-least-squares step of differential IK at `q`: the joint step
/// `dq = J+ e + (I - J+ J) gain (centre - q)` toward the pose change `e`
/// (position, then the rotation vector, panda_link0 axes), with damping
/// `lambda`, at most 0.5 rad long (2-norm). A joint the step would take
/// past its limit is frozen and the step recomputed without it.
pub fn dls_step(
    q: &[f64; DOF],
    e: &Vector6<f64>,
    lambda: f64,
    gain: f64,
    centre: &[f64; DOF],
) -> SVector<f64, DOF> {
    let j = jacobian(q);
    let mut free = [true; DOF];
    let mut dq = SVector::<f64, DOF>::zeros();
    // At most DOF passes: each one freezes at least one more joint.
    for _ in 0..DOF {
        let mut jf = j;
        for (c, f) in free.iter().enumerate() {
            if !f {
                jf.column_mut(c).fill(0.0);
            }
        }
        let jjt = jf * jf.transpose() + Matrix6::identity() * (lambda * lambda);
        // Positive definite for lambda > 0.
        let Some(inv) = jjt.cholesky().map(|c| c.inverse()) else {
            break;
        };
        let pinv = jf.transpose() * inv;
        let centring = SVector::<f64, DOF>::from_fn(|i, _| {
            if free[i] {
                gain * (centre[i] - q[i])
            } else {
                0.0
            }
        });
        let null = SMatrix::<f64, DOF, DOF>::identity() - pinv * jf;
        dq = pinv * e + null * centring;
        let norm = dq.norm();
        if norm > MAX_STEP {
            dq *= MAX_STEP / norm;
        }
        let mut hit = false;
        for i in 0..DOF {
            let v = q[i] + dq[i];
            if free[i] && (v < LIMITS[i].0 || v > LIMITS[i].1) {
                free[i] = false;
                hit = true;
            }
        }
        if !hit {
            break;
        }
    }
    dq
}

/// The joint positions after moving the flange by `twist` from `q`: its
/// translation (m), then its rotation vector (rad), both in the flange's
/// own axes, as one [`dls_step`] with damping `lambda` and null-space
/// centring `gain` toward [`mid_range`], clamped into [`LIMITS`]. Exact to
/// first order in the twist.
pub fn twist_step(q: &[f64; DOF], twist: &Vector6<f64>, lambda: f64, gain: f64) -> [f64; DOF] {
    let r = fk(q).rotation;
    let v = r * twist.fixed_rows::<3>(0).into_owned();
    let w = r * twist.fixed_rows::<3>(3).into_owned();
    let e = Vector6::new(v.x, v.y, v.z, w.x, w.y, w.z);
    let dq = dls_step(q, &e, lambda, gain, &mid_range());
    clamp_to_limits(&std::array::from_fn(|i| q[i] + dq[i]))
}

/// Squared joint distance to the null-space centre.
fn centre_distance(q: &[f64; DOF], opts: &IkOptions) -> f64 {
    (0..DOF).map(|i| (q[i] - opts.centre[i]).powi(2)).sum()
}

/// Moves a configuration that reaches the pose along the arm's self-motion
/// toward the centre: a step `(I - J+ J) gain (centre - q)`, then the pose
/// reached again without centring ([`REFIT_ITERATIONS`] at most); the step
/// is kept when that lands nearer the centre and halved otherwise, until the
/// full step is shorter than [`SETTLED_STEP`], it has been halved below
/// [`MIN_SCALE`] or the iterations run out. The result always reaches the
/// pose.
fn centre(target: &Isometry3<f64>, mut at: Local, opts: &IkOptions) -> Local {
    let mut scale = 1.0;
    let mut iterations = at.iterations;
    while iterations < opts.max_iterations {
        let j = jacobian(&at.q);
        let jjt = j * j.transpose() + Matrix6::identity() * 1e-12;
        let Some(inv) = jjt.cholesky().map(|c| c.inverse()) else {
            break;
        };
        let null = SMatrix::<f64, DOF, DOF>::identity() - j.transpose() * inv * j;
        let pull = SVector::<f64, DOF>::from_fn(|i, _| opts.gain * (opts.centre[i] - at.q[i]));
        let full = null * pull;
        if full.norm() < SETTLED_STEP || scale < MIN_SCALE {
            break;
        }
        let mut dq = full * scale;
        let norm = dq.norm();
        if norm > MAX_STEP {
            dq *= MAX_STEP / norm;
        }
        let trial = clamp_to_limits(&std::array::from_fn(|i| at.q[i] + dq[i]));
        let refit = approach(target, &trial, 0.0, opts, REFIT_ITERATIONS);
        iterations += 1 + refit.iterations;
        if converged(&refit.e, opts)
            && centre_distance(&refit.q, opts) < centre_distance(&at.q, opts)
        {
            at = refit;
            scale = (scale * 2.0).min(1.0);
        } else {
            scale *= 0.5;
        }
    }
    Local { iterations, ..at }
}

/// Joint positions inside [`LIMITS`] that put the flange (panda_link8) at
/// `target` in panda_link0, by differential IK with null-space centring
/// from `start` (clamped into the limits), then from up to
/// [`IkOptions::restarts`] fixed seeds while a start stalls; once the pose
/// is reached the configuration moves along the self-motion toward
/// [`IkOptions::centre`] (with a positive [`IkOptions::gain`]). Errors when
/// no start reaches [`IkOptions::position_tolerance`] and
/// [`IkOptions::rotation_tolerance`], or at once when the target is beyond
/// [`reach`].
pub fn ik(
    target: &Isometry3<f64>,
    start: &[f64; DOF],
    opts: &IkOptions,
) -> Result<IkSolution, KinematicsError> {
    if !finite_pose(target) {
        return Err(KinematicsError::NonFinite("the target pose"));
    }
    if start.iter().any(|v| !v.is_finite()) {
        return Err(KinematicsError::NonFinite("the start configuration"));
    }
    if opts.centre.iter().any(|v| !v.is_finite()) || !opts.gain.is_finite() {
        return Err(KinematicsError::NonFinite("the null-space centre and gain"));
    }
    let distance = (target.translation.vector - Vector3::from(SHOULDER)).norm();
    if distance > reach() {
        return Err(KinematicsError::NotConverged {
            robot: "franka",
            reason: format!(
                "beyond the arm's reach: the flange target is {distance:.3} m from the shoulder, \
                 the Panda reaches at most {:.3} m",
                reach()
            ),
            position_error: distance - reach(),
            rotation_error: 0.0,
        });
    }
    let mut iterations = 0;
    let mut best: Option<Local> = None;
    for k in 0..=opts.restarts {
        let from = if k == 0 { *start } else { seed(k - 1, target) };
        let run = solve_from(target, &from, opts);
        iterations += run.iterations;
        if converged(&run.e, opts) {
            return Ok(IkSolution {
                q: run.q,
                iterations,
                starts: k + 1,
                position_error: run.e.fixed_rows::<3>(0).norm(),
                rotation_error: run.e.fixed_rows::<3>(3).norm(),
            });
        }
        if best.as_ref().is_none_or(|b| run.e.norm() < b.e.norm()) {
            best = Some(run);
        }
    }
    let (position_error, rotation_error) = best.map_or((f64::INFINITY, f64::INFINITY), |b| {
        (b.e.fixed_rows::<3>(0).norm(), b.e.fixed_rows::<3>(3).norm())
    });
    Err(KinematicsError::NotConverged {
        robot: "franka",
        reason: format!(
            "no configuration within the joint limits found from {} starts; the best ends \
             {position_error:.3e} m, {rotation_error:.3e} rad from it",
            opts.restarts + 1
        ),
        position_error,
        rotation_error,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_configuration_matches_hand_computed_pose() {
        // q = 0: the arm stands straight up, the elbow offsets a3 and a4
        // cancel, a6 sticks out along x and the flange points down (-z).
        let t = fk(&[0.0; DOF]);
        let p = t.translation.vector;
        let expect = Vector3::new(A[3] + A[4] + A[6], 0.0, D[0] + D[2] + D[4] - FLANGE);
        assert!((p - expect).norm() < 1e-12, "{p:?} vs {expect:?}");
        let down = t.rotation * Vector3::z();
        assert!((down + Vector3::z()).norm() < 1e-12, "{down:?}");
    }

    #[test]
    fn a_twist_step_moves_the_flange_by_the_twist_in_its_own_axes() {
        let configs = [
            READY,
            [0.3, -0.6, 0.4, -2.0, 0.7, 1.9, -0.5],
            [-1.0, 0.4, -0.8, -1.2, -1.1, 2.6, 1.3],
        ];
        // 4 mm and 0.015 rad: the largest step of the policy's twist action.
        let twist = Vector6::new(0.003, -0.002, 0.0015, 0.01, -0.008, 0.006);
        let lin = twist.fixed_rows::<3>(0).into_owned();
        let ang = twist.fixed_rows::<3>(3).into_owned();
        for q in configs {
            let before = fk(&q);
            let want = before
                * Isometry3::from_parts(
                    Translation3::from(lin),
                    UnitQuaternion::from_scaled_axis(ang),
                );
            for gain in [0.0, 0.01] {
                let after = fk(&twist_step(&q, &twist, 1e-3, gain));
                let (dp, dr) = super::super::pose_error(&after, &want);
                // Second order in the twist: a few percent of it.
                assert!(dp < 0.05 * lin.norm(), "{q:?} gain {gain}: {dp} m off");
                assert!(dr < 0.05 * ang.norm(), "{q:?} gain {gain}: {dr} rad off");
            }
        }
    }

    #[test]
    fn a_zero_twist_holds_the_flange_and_centres_the_joints() {
        let q = READY;
        assert_eq!(twist_step(&q, &Vector6::zeros(), 1e-3, 0.0), q);
        let mid = mid_range();
        let dist = |q: &[f64; DOF]| (0..DOF).map(|i| (q[i] - mid[i]).powi(2)).sum::<f64>();
        let mut at = q;
        for _ in 0..100 {
            at = twist_step(&at, &Vector6::zeros(), 1e-3, 0.01);
        }
        let (dp, dr) = super::super::pose_error(&fk(&at), &fk(&q));
        assert!(
            dp < 1e-3 && dr < 5e-3,
            "the flange drifted {dp} m, {dr} rad"
        );
        assert!(dist(&at) < dist(&q) - 1e-3, "{} -> {}", dist(&q), dist(&at));
        assert!(within_limits(&at));
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let q = [0.3, -0.6, 0.4, -2.0, 0.7, 1.9, -0.5];
        let j = jacobian(&q);
        let h = 1e-6;
        for i in 0..DOF {
            let (mut qp, mut qm) = (q, q);
            qp[i] += h;
            qm[i] -= h;
            let (tp, tm) = (fk(&qp), fk(&qm));
            let v = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
            let w = (tp.rotation * tm.rotation.inverse()).scaled_axis() / (2.0 * h);
            for r in 0..3 {
                assert!((j[(r, i)] - v[r]).abs() < 1e-7, "lin {r},{i}");
                assert!((j[(r + 3, i)] - w[r]).abs() < 1e-7, "ang {r},{i}");
            }
        }
    }

    #[test]
    fn halton_fills_the_unit_interval() {
        assert_eq!(halton(1, 2), 0.5);
        assert_eq!(halton(3, 2), 0.75);
        assert!((halton(2, 3) - 2.0 / 3.0).abs() < 1e-15);
    }
}
