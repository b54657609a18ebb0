//! Retargeting: the operator's tracked hand to the joint targets of a robot
//! with the Adapt Hand: the UR5's 21 or the Franka Panda's 22.
//!
//! Fingers: human angles ([`hand`]) through the linear map of
//! [`config::RetargetConfig`] (or, on the UR5, the fingertip-vector
//! optimisation of [`optim`]), clamped to the joint limits; the hand is the
//! same on both arms. Wrist: a calibration maps the operator's wrist pose at
//! calibration time to the robot's flange pose at that time; later wrist
//! motion (translation scaled, rotation in the world frame) moves the flange
//! target, which the arm's inverse kinematics ([`ArmKinematics`]) turns into
//! arm joints from the previous solution: the UR5's analytic IK (the
//! solution nearest it) or the Panda's differential IK with null-space joint
//! centring (seeded with it). The hand's two wrist joints follow the
//! forearm-to-wrist rotation when the frame has forearm joints (the arm then
//! follows the forearm's orientation). Every target is rate-limited and
//! optionally low-pass filtered.

pub mod config;
pub mod hand;
pub mod optim;

use nalgebra::{Isometry3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::shm::{Targets, ACTION_CAPACITY};
use crate::tracking::{y_up_to_z_up, Hand, Side};
pub use config::{RetargetConfig, FINGER_DOF, FIRST_FINGER};
use dexbridge_robot::joints::{RobotTable, ARM_JOINTS, HAND_DOF, HAND_JOINTS, PANDA_ARM_JOINTS};
use dexbridge_robot::kinematics::{panda, ur5, KinematicsError, RobotModel};
pub use hand::{AngleError, HandAngles, HandSkeleton, HUMAN_ANGLES};

/// Errors of retargeting.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RetargetError {
    /// The map file is unreadable or wrong.
    #[error("retarget map {source_name}: {message}")]
    Config {
        /// File name (or "embedded").
        source_name: String,
        /// What is wrong.
        message: String,
    },
    /// Finger angles could not be read.
    #[error(transparent)]
    Angles(#[from] AngleError),
    /// The robot model failed.
    #[error(transparent)]
    Kinematics(#[from] KinematicsError),
    /// Retargeting before the first calibration.
    #[error("not calibrated: no calibration frame yet")]
    NotCalibrated,
    /// The robot cannot be retargeted onto (no Adapt Hand, an arm without
    /// inverse kinematics here, or a finger method it lacks).
    #[error("cannot retarget onto the {robot}: {reason}")]
    Robot {
        /// The robot's name.
        robot: &'static str,
        /// Why not.
        reason: String,
    },
    /// A robot configuration with fewer values than the robot's action.
    #[error("a robot configuration of {got} values; the robot has {expected}")]
    Width {
        /// Values given.
        got: usize,
        /// The robot's action width.
        expected: usize,
    },
    /// A time, a pose or the resulting targets were NaN or infinite; the
    /// retargeter's state was left as it was.
    #[error("non-finite {0}")]
    NonFinite(&'static str),
}

/// How finger targets are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FingerMethod {
    /// Per-joint linear map of human angles (the default).
    #[default]
    Linear,
    /// Fingertip-vector optimisation ([`optim`]).
    Optim,
}

/// The arm the operator's wrist drives: its forward kinematics to the
/// flange and the inverse kinematics the retargeter runs on every frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArmKinematics {
    /// The UR5 (flange `tool0`): analytic IK, the solution nearest the previous one.
    Ur5,
    /// The Franka Panda (flange `panda_link8`): differential IK with
    /// null-space joint centring, seeded with the previous solution.
    Panda,
}

impl ArmKinematics {
    /// The kinematics of `robot`'s arm, if it is one of the two.
    pub fn of(robot: &RobotTable) -> Option<Self> {
        if robot.arm_joints == ARM_JOINTS {
            Some(ArmKinematics::Ur5)
        } else if robot.arm_joints == PANDA_ARM_JOINTS {
            Some(ArmKinematics::Panda)
        } else {
            None
        }
    }

    /// Number of arm joints.
    pub fn dof(self) -> usize {
        match self {
            ArmKinematics::Ur5 => ARM_JOINTS.len(),
            ArmKinematics::Panda => panda::DOF,
        }
    }

    /// The flange pose in the robot's base frame for the arm joints `arm`
    /// (rad; missing ones count as 0, extra ones are ignored).
    pub fn flange(self, arm: &[f64]) -> Isometry3<f64> {
        let q = |i: usize| arm.get(i).copied().unwrap_or(0.0);
        match self {
            ArmKinematics::Ur5 => ur5::fk(&std::array::from_fn(q)),
            ArmKinematics::Panda => panda::fk(&std::array::from_fn(q)),
        }
    }

    /// Arm joints (rad, [`ArmKinematics::dof`] of them) that put the flange
    /// at `target`, from the previous solution `seed`: the UR5's nearest
    /// analytic solution, or the Panda's differential IK with null-space
    /// centring from `seed` alone (no restarts, so the arm never jumps to
    /// another branch). When the centred solve stalls short of the
    /// tolerance (the centring pull and the damping can hold it there), the
    /// Panda solves once more from `seed` without centring. When that stalls
    /// too the frame fails and the arm keeps its targets.
    pub fn solve(self, target: &Isometry3<f64>, seed: &[f64]) -> Result<Vec<f64>, KinematicsError> {
        let q = |i: usize| seed.get(i).copied().unwrap_or(0.0);
        match self {
            ArmKinematics::Ur5 => ur5::ik_nearest(target, &std::array::from_fn(q)).map(Vec::from),
            ArmKinematics::Panda => {
                let seed: [f64; panda::DOF] = std::array::from_fn(q);
                let mut opts = panda::IkOptions {
                    restarts: 0,
                    ..panda::IkOptions::default()
                };
                let solved = match panda::ik(target, &seed, &opts) {
                    Ok(s) => Ok(s),
                    Err(_) => {
                        opts.gain = 0.0;
                        panda::ik(target, &seed, &opts)
                    }
                };
                solved.map(|s| Vec::from(s.q))
            }
        }
    }
}

/// Operator-to-robot wrist calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    /// The operator's (arm-driving) wrist pose at calibration, Z-up world.
    pub operator: Isometry3<f64>,
    /// The robot's flange pose (tool0, panda_link8) at calibration, base frame.
    pub tool: Isometry3<f64>,
    /// Operator translation to tool translation.
    pub scale: f64,
}

impl Calibration {
    /// The tool pose for an operator pose: translation offsets scaled,
    /// rotation offsets applied in the world frame.
    pub fn tool_for(&self, operator: &Isometry3<f64>) -> Isometry3<f64> {
        let dp = operator.translation.vector - self.operator.translation.vector;
        let dr = operator.rotation * self.operator.rotation.inverse();
        Isometry3::from_parts(
            Translation3::from(self.tool.translation.vector + dp * self.scale),
            dr * self.tool.rotation,
        )
    }

    /// The operator pose that [`Calibration::tool_for`] maps to `tool` (the
    /// inverse, used by the virtual operator).
    pub fn operator_for(&self, tool: &Isometry3<f64>) -> Isometry3<f64> {
        let dp = (tool.translation.vector - self.tool.translation.vector) / self.scale;
        let dr = tool.rotation * self.tool.rotation.inverse();
        Isometry3::from_parts(
            Translation3::from(self.operator.translation.vector + dp),
            dr * self.operator.rotation,
        )
    }
}

/// A 4x4 pose as an isometry (rotation re-orthonormalised).
pub fn isometry(m: &Matrix4<f32>) -> Isometry3<f64> {
    let m = m.cast::<f64>();
    let r = Rotation3::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
    Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// Whether every entry of `pose` is finite.
fn finite_pose(pose: &Isometry3<f64>) -> bool {
    pose.to_homogeneous().iter().all(|v| v.is_finite())
}

/// The operator's arm-driving pose of `hand` in the Z-up world and the
/// hand-wrist angles (pitch, yaw): with forearm joints, the pose has the
/// wrist's position and the forearm's orientation and the angles are the
/// forearm-to-wrist rotation; without, the pose is the wrist and the angles 0.
pub fn arm_pose(hand: &Hand, use_forearm: bool) -> (Isometry3<f64>, [f32; 2]) {
    let wrist = isometry(&(y_up_to_z_up() * hand.wrist));
    match (&hand.forearm, use_forearm) {
        (Some(f), true) => {
            // forearmWrist in wrist-local coordinates: its rotation maps
            // forearm axes into the wrist frame.
            let local = isometry(&f[0]).rotation;
            let forearm = wrist.rotation * local;
            // Wrist relative to forearm: Ry(pitch) * Rz(yaw).
            let rel = (local.inverse() * Vector3::x()).normalize();
            let yaw = rel.y.clamp(-1.0, 1.0).asin();
            let pitch = (-rel.z).atan2(rel.x);
            (
                Isometry3::from_parts(wrist.translation, forearm),
                [pitch as f32, yaw as f32],
            )
        }
        _ => (wrist, [0.0, 0.0]),
    }
}

/// Counters of one retargeter.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct RetargetStats {
    /// Frames retargeted.
    pub frames: u64,
    /// Frames whose tool pose had no IK solution (the arm kept its targets).
    pub ik_failures: u64,
    /// Frames whose finger angles could not be read (fingers kept their targets).
    pub angle_failures: u64,
    /// Calibrations taken.
    pub calibrations: u64,
}

/// The stateful retargeter of one operator hand.
pub struct Retargeter {
    config: RetargetConfig,
    method: FingerMethod,
    side: Side,
    arm: ArmKinematics,
    /// The robot's action limits (rad), one per action value.
    limits: Vec<(f32, f32)>,
    optim: Option<optim::FingertipRetargeter>,
    calibration: Option<Calibration>,
    /// Targets of the last frame (the rate limiter's and filter's state).
    last: Option<(Targets, f64)>,
    /// The previous arm solution (the IK's seed).
    arm_seed: Vec<f64>,
    stats: RetargetStats,
}

impl Retargeter {
    /// A retargeter for the operator's `side` hand onto `model`'s robot: an
    /// arm of [`ArmKinematics`] with the Adapt Hand (the fingertip method
    /// on the UR5 only).
    pub fn new(
        config: RetargetConfig,
        method: FingerMethod,
        side: Side,
        model: &RobotModel,
    ) -> Result<Self, RetargetError> {
        let robot = model.table();
        let refuse = |reason: &str| RetargetError::Robot {
            robot: robot.name,
            reason: reason.to_string(),
        };
        let arm = ArmKinematics::of(robot)
            .ok_or_else(|| refuse("no inverse kinematics for its arm here"))?;
        if robot.hand_joints != HAND_JOINTS {
            return Err(refuse("it has no Adapt Hand to retarget the fingers onto"));
        }
        let limits: Vec<(f32, f32)> = model
            .action_ranges()
            .iter()
            .map(|&(l, u)| (l as f32, u as f32))
            .collect();
        if limits.len() > ACTION_CAPACITY {
            return Err(refuse("its action is wider than the messages carry"));
        }
        let optim = match (method, arm) {
            (FingerMethod::Linear, _) => None,
            (FingerMethod::Optim, ArmKinematics::Ur5) => {
                Some(optim::FingertipRetargeter::new(model)?)
            }
            (FingerMethod::Optim, ArmKinematics::Panda) => return Err(refuse(
                "the fingertip optimisation is built for the UR5's hand mount (use the linear map)",
            )),
        };
        Ok(Retargeter {
            config,
            method,
            side,
            arm,
            limits,
            optim,
            calibration: None,
            last: None,
            arm_seed: vec![0.0; arm.dof()],
            stats: RetargetStats::default(),
        })
    }

    /// The arm the wrist drives.
    pub fn arm(&self) -> ArmKinematics {
        self.arm
    }

    /// The map in use.
    pub fn config(&self) -> &RetargetConfig {
        &self.config
    }

    /// The finger method in use.
    pub fn method(&self) -> FingerMethod {
        self.method
    }

    /// The calibration, once taken.
    pub fn calibration(&self) -> Option<&Calibration> {
        self.calibration.as_ref()
    }

    /// Counters so far.
    pub fn stats(&self) -> RetargetStats {
        self.stats
    }

    /// Calibrates: the operator's current pose of `hand` maps to the robot's
    /// flange pose at `robot` (its joint positions in action order, at least
    /// the robot's action width; the arm part seeds the IK). Rate limits
    /// restart from `robot`.
    /// A non-finite time, robot configuration or hand pose is refused.
    pub fn calibrate(
        &mut self,
        hand: &Hand,
        robot: &[f32],
        time_s: f64,
    ) -> Result<(), RetargetError> {
        if !time_s.is_finite() {
            return Err(RetargetError::NonFinite("capture time"));
        }
        let dim = self.limits.len();
        let Some(robot) = robot.get(..dim) else {
            return Err(RetargetError::Width {
                got: robot.len(),
                expected: dim,
            });
        };
        if !robot.iter().all(|q| q.is_finite()) {
            return Err(RetargetError::NonFinite("robot configuration"));
        }
        let arm: Vec<f64> = robot[..self.arm.dof()].iter().map(|q| *q as f64).collect();
        let (operator, _) = arm_pose(hand, self.config.wrist.use_forearm);
        if !finite_pose(&operator) {
            return Err(RetargetError::NonFinite("hand pose"));
        }
        self.calibration = Some(Calibration {
            operator,
            tool: self.arm.flange(&arm),
            scale: self.config.wrist.position_scale as f64,
        });
        self.arm_seed = arm;
        self.last = Some((crate::shm::targets_from(robot), time_s));
        self.stats.calibrations += 1;
        Ok(())
    }

    /// Forgets the calibration (the next frame must be calibrated first).
    pub fn reset(&mut self) {
        self.calibration = None;
        self.last = None;
    }

    /// The 13 finger targets of `hand` before limits and filters.
    pub fn finger_targets(&mut self, hand: &Hand) -> Result<[f32; FINGER_DOF], RetargetError> {
        let angles = HandAngles::from_hand(hand, self.side)?;
        match &mut self.optim {
            Some(o) => Ok(o.solve(hand, self.side)),
            None => {
                let a = angles.to_array();
                Ok(std::array::from_fn(|k| {
                    let m = self.config.fingers[k];
                    m.multiplier * a[m.human] + m.offset
                }))
            }
        }
    }

    /// Joint targets for `hand` captured at `time_s` (source clock): the
    /// robot's action values, then zeros.
    pub fn retarget(&mut self, hand: &Hand, time_s: f64) -> Result<Targets, RetargetError> {
        let cal = self.calibration.ok_or(RetargetError::NotCalibrated)?;
        if !time_s.is_finite() {
            return Err(RetargetError::NonFinite("capture time"));
        }
        let (last, last_t) = self.last.unwrap_or(([0.0; ACTION_CAPACITY], time_s));
        let mut raw = last;
        self.stats.frames += 1;

        let (pose, wrist_angles) = arm_pose(hand, self.config.wrist.use_forearm);
        if !finite_pose(&pose) || !wrist_angles.iter().all(|a| a.is_finite()) {
            return Err(RetargetError::NonFinite("hand pose"));
        }
        match self.arm.solve(&cal.tool_for(&pose), &self.arm_seed) {
            Ok(q) => {
                for (r, v) in raw.iter_mut().zip(&q) {
                    *r = *v as f32;
                }
                self.arm_seed = q;
            }
            Err(_) => self.stats.ik_failures += 1,
        }
        let hand_at = self.arm.dof();
        raw[hand_at] = wrist_angles[0];
        raw[hand_at + 1] = wrist_angles[1];
        match self.finger_targets(hand) {
            Ok(f) => raw[hand_at + FIRST_FINGER..hand_at + HAND_DOF].copy_from_slice(&f),
            Err(_) => self.stats.angle_failures += 1,
        }

        let dt = (time_s - last_t).clamp(0.0, 0.1) as f32;
        let f = self.config.filter;
        let alpha = if f.lowpass_hz > 0.0 {
            1.0 - (-2.0 * std::f32::consts::PI * f.lowpass_hz * dt).exp()
        } else {
            1.0
        };
        let mut out = [0.0; ACTION_CAPACITY];
        for (i, (lo, hi)) in self.limits.iter().copied().enumerate() {
            let target = raw[i].clamp(lo, hi);
            let filtered = last[i] + alpha * (target - last[i]);
            let step = f.max_rate(i, hand_at) * dt;
            out[i] = (last[i] + (filtered - last[i]).clamp(-step, step)).clamp(lo, hi);
        }
        if !out.iter().all(|v| v.is_finite()) {
            return Err(RetargetError::NonFinite("joint targets"));
        }
        self.last = Some((out, time_s));
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dexbridge_robot::joints::{
        ACTION_DIM, ARM_DOF, FRANKA_ADAPT_HAND, PANDA_LIMITS, PANDA_READY,
    };

    #[test]
    fn calibration_inverse_round_trips() {
        let cal = Calibration {
            operator: Isometry3::new(Vector3::new(0.2, -0.3, 1.1), Vector3::new(0.1, 0.5, -0.2)),
            tool: Isometry3::new(Vector3::new(0.5, 0.0, 0.3), Vector3::new(-1.0, 0.2, 0.3)),
            scale: 1.5,
        };
        let t = Isometry3::new(Vector3::new(0.55, 0.1, 0.2), Vector3::new(-0.9, 0.3, 0.1));
        let back = cal.tool_for(&cal.operator_for(&t));
        assert!((back.translation.vector - t.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&t.rotation) < 1e-12);
        assert!(
            (cal.tool_for(&cal.operator).translation.vector - cal.tool.translation.vector).norm()
                < 1e-12
        );
    }

    #[test]
    fn non_finite_input_is_refused_and_leaves_the_state_as_it_was() {
        let model = RobotModel::embedded().expect("robot model");
        let config = RetargetConfig::embedded().expect("retarget map");
        let mut rt =
            Retargeter::new(config, FingerMethod::Linear, Side::Right, &model).expect("retargeter");
        let h = std::f32::consts::FRAC_PI_2;
        let mut home = [0.0f32; ACTION_DIM];
        home[..ARM_DOF].copy_from_slice(&[0.0, -h, h, -h, -h, 0.0]);
        let hand = Hand::new(
            Matrix4::new_translation(&Vector3::new(0.1, 1.0, -0.3)),
            [Matrix4::identity(); 24],
        );
        assert!(matches!(
            rt.calibrate(&hand, &home, f64::NAN),
            Err(RetargetError::NonFinite("capture time"))
        ));
        let mut nan_hand = hand.clone();
        nan_hand.wrist[(0, 3)] = f32::NAN;
        assert!(matches!(
            rt.calibrate(&nan_hand, &home, 1.0),
            Err(RetargetError::NonFinite("hand pose"))
        ));
        assert!(rt.calibration().is_none());
        rt.calibrate(&hand, &home, 1.0).expect("calibrates");
        let before = rt.retarget(&hand, 1.01).expect("retargets");
        for t in [f64::NAN, f64::INFINITY] {
            assert!(matches!(
                rt.retarget(&hand, t),
                Err(RetargetError::NonFinite("capture time"))
            ));
        }
        assert!(rt.retarget(&nan_hand, 1.02).is_err());
        let after = rt.retarget(&hand, 1.03).expect("retargets");
        assert!(after.iter().all(|v| v.is_finite()));
        for (a, b) in before.iter().zip(after) {
            assert!((a - b).abs() < 0.1, "{before:?} -> {after:?}");
        }
    }

    #[test]
    fn forearm_rotation_becomes_wrist_angles() {
        let (pitch, yaw) = (0.3f64, -0.2f64);
        let rel = Rotation3::from_axis_angle(&Vector3::y_axis(), pitch)
            * Rotation3::from_axis_angle(&Vector3::z_axis(), yaw);
        // forearmWrist in wrist-local coordinates is the inverse of wrist-in-forearm.
        let local = rel.inverse().to_homogeneous().cast::<f32>();
        let mut hand = Hand::new(Matrix4::identity(), [Matrix4::identity(); 24]);
        hand.forearm = Some([local, local]);
        let (_, a) = arm_pose(&hand, true);
        assert!(
            (a[0] as f64 - pitch).abs() < 1e-5 && (a[1] as f64 - yaw).abs() < 1e-5,
            "{a:?}"
        );
        let (_, none) = arm_pose(&hand, false);
        assert_eq!(none, [0.0, 0.0]);
    }

    #[test]
    fn the_panda_flange_follows_the_wrist_within_its_joint_limits() {
        let model = RobotModel::embedded_robot(&FRANKA_ADAPT_HAND).expect("franka model");
        let mut config = RetargetConfig::embedded().expect("retarget map");
        // No rate limit: one frame reaches the IK's answer.
        config.filter.arm_max_rate = 1e3;
        let mut rt =
            Retargeter::new(config, FingerMethod::Linear, Side::Right, &model).expect("retargeter");
        assert_eq!(rt.arm(), ArmKinematics::Panda);
        let mut home = [0.0f32; 22];
        for (h, q) in home.iter_mut().zip(PANDA_READY) {
            *h = q as f32;
        }
        let wrist = Matrix4::new_translation(&Vector3::new(0.1, 1.0, -0.3));
        let hand = Hand::new(wrist, [Matrix4::identity(); 24]);
        rt.calibrate(&hand, &home, 1.0).expect("calibrates");
        let cal = *rt.calibration().expect("calibrated");
        let ready = panda::fk(&PANDA_READY);
        assert!((cal.tool.translation.vector - ready.translation.vector).norm() < 1e-6);
        let (start, _) = arm_pose(&hand, false);
        // Several wrist moves, each 0.1 s after the last, with a turn.
        let mut t = 1.0;
        for (k, d) in [[0.05, 0.0, 0.0], [0.05, -0.08, 0.03], [-0.04, 0.06, 0.1]]
            .iter()
            .enumerate()
        {
            t += 0.1;
            let turn = nalgebra::Rotation3::from_euler_angles(0.1 * k as f32, -0.05, 0.15);
            let mut moved = Hand::new(
                Matrix4::new_translation(&Vector3::new(d[0], d[1], d[2])) * wrist,
                [Matrix4::identity(); 24],
            );
            moved.wrist *= turn.to_homogeneous();
            let out = rt.retarget(&moved, t).expect("retargets");
            assert_eq!(rt.stats().ik_failures, 0, "move {k}");
            let q: [f64; 7] = std::array::from_fn(|i| out[i] as f64);
            for (i, (lo, hi)) in PANDA_LIMITS.iter().enumerate() {
                assert!((lo..=hi).contains(&&q[i]), "move {k}: joint {i} = {}", q[i]);
            }
            assert!(out[22..].iter().all(|v| *v == 0.0));
            let (pose, _) = arm_pose(&moved, false);
            let target = cal.tool_for(&pose);
            let (dp, dr) = dexbridge_robot::kinematics::pose_error(&panda::fk(&q), &target);
            assert!(dp < 1e-4 && dr < 1e-4, "move {k}: {dp} m, {dr} rad");
            // The flange moved as far as the wrist did (scale 1).
            let flange = panda::fk(&q).translation.vector - ready.translation.vector;
            let operator = pose.translation.vector - start.translation.vector;
            assert!((flange - operator).norm() < 1e-4, "move {k}");
        }
    }

    #[test]
    fn robots_without_the_adapt_hand_are_refused() {
        let model = RobotModel::embedded_robot(&dexbridge_robot::joints::FRANKA).expect("model");
        let config = RetargetConfig::embedded().expect("retarget map");
        let e = Retargeter::new(config, FingerMethod::Linear, Side::Right, &model)
            .err()
            .expect("refused");
        assert!(e.to_string().contains("no Adapt Hand"), "{e}");
    }
}
