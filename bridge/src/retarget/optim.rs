//! Fingertip-vector retargeting: the 13 finger joints that make the robot's
//! thumb-to-fingertip vectors match the operator's, found by a few damped
//! Gauss-Newton (Levenberg-Marquardt) iterations warm-started from the
//! previous frame, with a small pull towards the linear map's answer.
//!
//! It matches what matters for pinch grasps (how far each fingertip is from
//! the thumb's) when the robot's proportions differ from the operator's,
//! at the price of ~100 forward-kinematics evaluations per frame.

use nalgebra::{DMatrix, DVector, Vector3};

use super::config::{FINGER_DOF, FIRST_FINGER};
use super::hand::HandAngles;
use super::RetargetError;
use crate::tracking::{Hand, Side};
use dexbridge_robot::joints::{ACTION_DIM, ARM_DOF};
use dexbridge_robot::kinematics::RobotModel;

/// Thumb and finger tip joints in the tracking skeleton.
const HUMAN_TIPS: [usize; 5] = [4, 9, 14, 19, 24];

/// Weight of the pull towards the linear map (per rad²).
const REGULARISATION: f64 = 1e-4;

/// Gauss-Newton iterations per frame.
const ITERATIONS: usize = 6;

/// The optimiser's state.
pub struct FingertipRetargeter {
    model: RobotModel,
    limits: [(f64, f64); FINGER_DOF],
    q: [f64; FINGER_DOF],
}

/// Human palm-frame vector in the robot's tool0 frame: fingers along tool0
/// z, the palm normal (human z, back of the hand) along tool0 y.
fn to_tool(v: Vector3<f32>) -> Vector3<f64> {
    Vector3::new(v.y as f64, v.z as f64, v.x as f64)
}

impl FingertipRetargeter {
    /// An optimiser on `model` (its finger limits bound the answer).
    pub fn new(model: &RobotModel) -> Result<Self, RetargetError> {
        let all = model.action_limits();
        Ok(FingertipRetargeter {
            model: model.clone(),
            limits: std::array::from_fn(|k| all[ARM_DOF + FIRST_FINGER + k]),
            q: [0.0; FINGER_DOF],
        })
    }

    /// Robot thumb-to-fingertip vectors (tool0 frame) for finger joints `q`.
    fn robot_vectors(&self, q: &[f64; FINGER_DOF]) -> [Vector3<f64>; 4] {
        let mut a = [0.0; ACTION_DIM];
        a[ARM_DOF + FIRST_FINGER..].copy_from_slice(q);
        let base = dexbridge_robot::kinematics::ur5::fk(&[0.0; ARM_DOF]).inverse();
        let tips = self.model.fingertip_poses(&a);
        let thumb = (base * tips[0]).translation.vector;
        std::array::from_fn(|i| (base * tips[i + 1]).translation.vector - thumb)
    }

    fn residual(
        &self,
        q: &[f64; FINGER_DOF],
        target: &[Vector3<f64>; 4],
        prior: &[f64; FINGER_DOF],
    ) -> DVector<f64> {
        let v = self.robot_vectors(q);
        let mut r = DVector::zeros(12 + FINGER_DOF);
        for i in 0..4 {
            r.fixed_rows_mut::<3>(3 * i).copy_from(&(v[i] - target[i]));
        }
        let w = REGULARISATION.sqrt();
        for k in 0..FINGER_DOF {
            r[12 + k] = w * (q[k] - prior[k]);
        }
        r
    }

    /// The 13 finger targets for `hand` (the operator's `side` hand).
    pub fn solve(&mut self, hand: &Hand, side: Side) -> [f32; FINGER_DOF] {
        let p = |i: usize| hand.joints[i].fixed_view::<3, 1>(0, 3).into_owned();
        // Operator vectors in the palm frame, mirrored for a left hand the
        // way the angle reader mirrors it.
        let palm = match HandAngles::palm_rotation(hand, side) {
            Ok(r) => r,
            Err(_) => return self.q.map(|v| v as f32),
        };
        let thumb = palm.transpose() * p(HUMAN_TIPS[0]);
        let target: [Vector3<f64>; 4] =
            std::array::from_fn(|i| to_tool(palm.transpose() * p(HUMAN_TIPS[i + 1]) - thumb));
        let prior = self.q;
        let mut q = self.q;
        let mut lambda = 1e-3;
        let mut r = self.residual(&q, &target, &prior);
        let h = 1e-5;
        for _ in 0..ITERATIONS {
            let mut j = DMatrix::zeros(r.len(), FINGER_DOF);
            for k in 0..FINGER_DOF {
                let mut qk = q;
                qk[k] += h;
                let rk = self.residual(&qk, &target, &prior);
                j.set_column(k, &((rk - &r) / h));
            }
            let jt = j.transpose();
            let mut a = &jt * &j;
            for k in 0..FINGER_DOF {
                a[(k, k)] += lambda * (1.0 + a[(k, k)]);
            }
            let Some(step) = a.lu().solve(&(-(&jt * &r))) else {
                break;
            };
            let mut next = q;
            for k in 0..FINGER_DOF {
                let (lo, hi) = self.limits[k];
                next[k] = (q[k] + step[k]).clamp(lo, hi);
            }
            let rn = self.residual(&next, &target, &prior);
            if rn.norm_squared() < r.norm_squared() {
                q = next;
                r = rn;
                lambda *= 0.3;
            } else {
                lambda *= 10.0;
            }
        }
        self.q = q;
        q.map(|v| v as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closing_the_operator_hand_closes_the_robot_pinch() {
        let model = RobotModel::embedded().expect("model");
        let mut o = FingertipRetargeter::new(&model).expect("optim");
        let sk = super::super::HandSkeleton::default();
        let gap = |o: &FingertipRetargeter, q: &[f32; FINGER_DOF]| {
            let q = q.map(|v| v as f64);
            o.robot_vectors(&q)[0].norm()
        };
        let mut open = HandAngles::default();
        open.thumb.cmc_flex = 0.2;
        let mut closed = open;
        closed.thumb = super::super::hand::ThumbAngles {
            cmc_flex: 1.0,
            cmc_abd: 0.0,
            mcp: 0.5,
            ip: 0.4,
        };
        for f in closed.fingers.iter_mut() {
            f.mcp = 0.8;
            f.pip = 0.9;
            f.dip = 0.6;
        }
        let q_open = o.solve(
            &Hand::new(nalgebra::Matrix4::identity(), sk.joints(&open, Side::Right)),
            Side::Right,
        );
        let mut q_closed = q_open;
        for _ in 0..5 {
            q_closed = o.solve(
                &Hand::new(
                    nalgebra::Matrix4::identity(),
                    sk.joints(&closed, Side::Right),
                ),
                Side::Right,
            );
        }
        assert!(
            gap(&o, &q_closed) < gap(&o, &q_open) - 0.01,
            "{q_open:?} -> {q_closed:?}"
        );
    }
}
