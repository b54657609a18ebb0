//! What a policy's arm actions command ([`ArmAction`]): the arm's joint
//! targets, or the flange's twist over one control period, which one step
//! of differential IK with null-space joint centring turns into the
//! Panda's joint targets (seed §3.1.2: the thesis moves the Franka reach
//! task's arm through an operational-space controller with null-space
//! projection). The hand's actions are joint targets either way.

use dexbridge_robot::kinematics::panda;
use nalgebra::Vector6;
use serde::{Deserialize, Serialize};

use super::error::{Result, TrainError};

/// The twist's components, in the policy's action order.
pub const TWIST_NAMES: [&str; 6] = [
    "flange_x",
    "flange_y",
    "flange_z",
    "flange_rx",
    "flange_ry",
    "flange_rz",
];
/// The largest flange translation a twist action commands in one control
/// period, m (0.5 m/s).
pub const MAX_LINEAR_STEP: f32 = 0.005;
/// The largest flange rotation a twist action commands in one control
/// period, rad (2 rad/s).
pub const MAX_ANGULAR_STEP: f32 = 0.02;
/// Damping of the least-squares solve (m, rad).
const DAMPING: f64 = 1e-2;
/// Null-space centring gain per control period: 1/s x 10 ms, so a joint
/// left alone moves 1% of its way to mid-range each step.
const CENTRING_GAIN: f64 = 0.01;

/// What the arm's part of a policy's action commands.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ArmAction {
    /// One joint target per arm joint, as the environment takes them.
    #[default]
    Joints,
    /// The flange's motion over one control period in its own axes:
    /// translation (m), then rotation vector (rad), +-1 mapping to
    /// +-[`MAX_LINEAR_STEP`] and +-[`MAX_ANGULAR_STEP`]; zero holds the
    /// flange. The Panda tasks only (its 7 joints from 6 values).
    Twist,
}

impl ArmAction {
    /// The number of joint targets a policy action `width` values wide
    /// drives: a twist's six values drive the Panda's 7 joints.
    pub fn env_width(self, width: usize) -> usize {
        match self {
            ArmAction::Joints => width,
            ArmAction::Twist => width + panda::DOF - TWIST_NAMES.len(),
        }
    }

    /// The policy's values for an arm of `arm_dof` joints: its joint
    /// targets, or the twist's six.
    pub fn policy_width(self, arm_dof: usize) -> usize {
        match self {
            ArmAction::Joints => arm_dof,
            ArmAction::Twist => TWIST_NAMES.len(),
        }
    }

    /// The policy's action names and ranges for environment action joints
    /// `names` with `limits`, the first `arm_dof` of them the arm's: the
    /// twist's six replace those. An error for a twist on an arm other than
    /// the Panda's.
    pub fn layout(
        self,
        names: &[String],
        limits: &[[f32; 2]],
        arm_dof: usize,
    ) -> Result<(Vec<String>, Vec<[f32; 2]>)> {
        match self {
            ArmAction::Joints => Ok((names.to_vec(), limits.to_vec())),
            ArmAction::Twist => {
                if arm_dof != panda::DOF || names.len() < arm_dof || limits.len() != names.len() {
                    return Err(TrainError::Config(format!(
                        "arm_action = \"twist\" drives the Panda's {} arm joints; this robot's arm has {arm_dof}",
                        panda::DOF
                    )));
                }
                let mut n: Vec<String> = TWIST_NAMES.iter().map(|s| s.to_string()).collect();
                n.extend_from_slice(&names[arm_dof..]);
                let (lin, ang) = (MAX_LINEAR_STEP, MAX_ANGULAR_STEP);
                let mut l = vec![[-lin, lin]; 3];
                l.extend([[-ang, ang]; 3]);
                l.extend_from_slice(&limits[arm_dof..]);
                Ok((n, l))
            }
        }
    }

    /// The environment's joint targets for a policy action `raw` already
    /// mapped to its ranges (m and rad for a twist), given the previous
    /// joint targets `prev` (the arm's first): the twist moves the arm from
    /// `prev`, the joints pass through. An error when the widths disagree.
    pub fn env_targets(self, raw: &[f32], prev: &[f32]) -> Result<Vec<f32>> {
        match self {
            ArmAction::Joints => Ok(raw.to_vec()),
            ArmAction::Twist => {
                let tw = TWIST_NAMES.len();
                if raw.len() < tw || prev.len() != raw.len() - tw + panda::DOF {
                    return Err(TrainError::Dimension(format!(
                        "a twist action of {} values does not fit {} joint targets",
                        raw.len(),
                        prev.len()
                    )));
                }
                let q: [f64; panda::DOF] = std::array::from_fn(|i| f64::from(prev[i]));
                let twist = Vector6::from_fn(|i, _| f64::from(raw[i]));
                let arm = panda::twist_step(&q, &twist, DAMPING, CENTRING_GAIN);
                let mut out: Vec<f32> = arm.iter().map(|v| *v as f32).collect();
                out.extend_from_slice(&raw[tw..]);
                Ok(out)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_twist_replaces_the_panda_arm_and_keeps_the_hand() {
        let names: Vec<String> = (0..9).map(|i| format!("j{i}")).collect();
        let limits: Vec<[f32; 2]> = (0..9).map(|i| [-1.0 - i as f32, 1.0]).collect();
        let (n, l) = ArmAction::Twist.layout(&names, &limits, 7).unwrap();
        assert_eq!(n[..6], TWIST_NAMES.map(String::from));
        assert_eq!(n[6..], names[7..]);
        assert_eq!(l[0], [-MAX_LINEAR_STEP, MAX_LINEAR_STEP]);
        assert_eq!(l[5], [-MAX_ANGULAR_STEP, MAX_ANGULAR_STEP]);
        assert_eq!(l[6..], limits[7..]);
        let (n, l) = ArmAction::Joints.layout(&names, &limits, 7).unwrap();
        assert_eq!((n, l), (names.clone(), limits.clone()));
        // The UR5's six joints cannot take it.
        let e = ArmAction::Twist.layout(&names, &limits, 6).unwrap_err();
        assert!(e.to_string().contains("Panda's 7 arm joints"), "{e}");
    }

    #[test]
    fn a_zero_twist_holds_the_arm_near_its_target_and_passes_the_hand() {
        let mut prev: Vec<f32> = panda::READY.iter().map(|v| *v as f32).collect();
        prev.extend([0.1, 0.2]);
        let raw = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3, -0.4];
        let out = ArmAction::Twist.env_targets(&raw, &prev).unwrap();
        assert_eq!(out.len(), 9);
        assert_eq!(out[7..], [0.3, -0.4]);
        // Only the null-space centring moves the arm: a small step.
        for (a, b) in out[..7].iter().zip(&prev) {
            assert!((a - b).abs() < 0.02, "{a} vs {b}");
        }
        // A +5 mm x twist moves the flange 5 mm along its own x axis.
        let raw = [MAX_LINEAR_STEP, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3, -0.4];
        let out = ArmAction::Twist.env_targets(&raw, &prev).unwrap();
        let fk = |v: &[f32]| panda::fk(&std::array::from_fn(|i| f64::from(v[i])));
        let (before, after) = (fk(&prev), fk(&out));
        let moved = before.inverse_transform_point(&after.translation.vector.into());
        assert!(
            (moved.x - f64::from(MAX_LINEAR_STEP)).abs() < 2e-4
                && moved.y.abs() < 2e-4
                && moved.z.abs() < 2e-4,
            "{moved:?}"
        );
        assert!(ArmAction::Twist.env_targets(&raw[..7], &prev).is_err());
        assert_eq!(
            ArmAction::Joints.env_targets(&raw, &prev).unwrap(),
            raw.to_vec()
        );
    }
}
