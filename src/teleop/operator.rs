//! The virtual operator (`--source synthetic`): a simulated person wearing
//! the headset. It watches the simulator like an operator watches the scene
//! (episode resets and the cube's pose arrive as step messages), plans the
//! task with the scripted expert's Cartesian plan (the UR5 tasks) or, on
//! Franka reach with hand pose, moves the flange to the episode's target
//! pose and then pinches thumb and index, and *moves its own hand*:
//! the wrist pose comes from inverting the bridge's calibration, the finger
//! joints from inverting the linear retargeting map onto a human hand
//! skeleton. Frames are written as Vision Pro JSON and decoded by the same
//! code as frames from the network, so they take exactly the path real
//! frames take.
//!
//! Per episode it varies what people vary: speed, approach path, grasp
//! aperture and hesitation (the expert's style), where its hand rests, a few
//! millimetres of physiological tremor, and optionally tracking dropouts (the
//! headset freezes the hand's last pose while the head keeps moving). Like a
//! person, it waits while the robot holds or recovers.

use std::time::Duration;

use dexbridge_bridge::clock::now_ns;
use dexbridge_bridge::retarget::{
    ArmKinematics, Calibration, HandAngles, HandSkeleton, RetargetConfig, FIRST_FINGER,
    HUMAN_ANGLES,
};
use dexbridge_bridge::shm::{targets_from, StepKind, StepMsg, Targets};
use dexbridge_bridge::source::{decode_payload, FrameSource, Incoming, Poll, SourceError};
use dexbridge_bridge::tracking::{json, y_up_to_z_up, Hand, Side, TrackingFrame};
use dexbridge_robot::joints::HAND_DOF;
use nalgebra::{Isometry3, Matrix4, Quaternion, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::expert::ScriptedExpert;
use crate::sim::home::HAND_OPEN;
use crate::sim::{Observation, TaskKind, TaskSpec, CONTROL_DT};

/// When the operator's hand is back at its rest pose after a reset (s).
pub const RETURN_S: f64 = 0.15;
/// When the operator starts the task after a reset (s); between
/// [`RETURN_S`] and this it holds still for the bridge's calibration.
pub const START_S: f64 = 0.35;

/// Default tremor amplitude per axis (m): 0.2 mm at 8-11 Hz, an RMS of
/// 0.14 mm, within the 15-250 um RMS of physiological tremor at hand-held
/// instrument tips. Much larger amplitudes make the hand's velocity swing by
/// a large fraction of the motion itself (at 1.5 mm, +-0.09 m/s against a
/// 0.2-0.3 m/s motion), noise the recorded actions then carry.
pub const DEFAULT_TREMOR_M: f64 = 0.0002;

/// Franka reach: how long the operator takes to bring the flange from its
/// start to the target pose (s, after [`START_S`]).
pub const REACH_S: f64 = 1.5;
/// Franka reach: how long it then takes to close the hand into [`PINCH`] (s).
pub const PINCH_S: f64 = 0.5;

/// Franka reach: the Adapt Hand's 15 joint targets (rad) that touch the
/// thumb tip to the index tip (wrist, thumb, index, middle, ring, little),
/// found by a search over the hand's joint ranges.
pub const PINCH: [f32; HAND_DOF] = [
    0.0, 0.0, // wrist
    0.137, -0.441, 0.319, 0.978, // thumb
    -0.190, 0.834, 0.092, // index
    0.3, 1.1, // middle
    1.3, 0.4, // ring
    1.1, 0.4, // little
];

/// Settings of the virtual operator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatorConfig {
    /// Which hand operates.
    pub side: Side,
    /// Headset frame rate (Hz).
    pub rate_hz: f64,
    /// Tremor amplitude (m).
    pub tremor_m: f64,
    /// Probability that an episode has one tracking dropout (0..1).
    pub dropout_probability: f64,
    /// Seed of the operator's own variation.
    pub seed: u64,
}

impl Default for OperatorConfig {
    fn default() -> Self {
        OperatorConfig {
            side: Side::Right,
            rate_hz: 90.0,
            tremor_m: DEFAULT_TREMOR_M,
            dropout_probability: 0.0,
            seed: 0,
        }
    }
}

/// What the operator does in an episode after [`START_S`].
enum Plan {
    /// The scripted expert's joint targets, one per control step (the UR5 tasks).
    Expert(Box<ScriptedExpert>),
    /// Franka reach: the flange from `from` to the target pose `to` over
    /// [`REACH_S`], then the pinch over [`PINCH_S`].
    Reach {
        /// The flange's pose at the reset (base frame).
        from: Isometry3<f64>,
        /// The episode's target pose of the flange (base frame).
        to: Isometry3<f64>,
    },
}

/// One episode as the operator performs it.
struct Performance {
    reset_s: f64,
    plan: Plan,
    arm: ArmKinematics,
    calibration: Calibration,
    /// Wrist pose (Z-up) when the episode was reset, to return from.
    from: Isometry3<f64>,
    /// Plan steps taken so far (expert steps, or control steps of the reach).
    steps: usize,
    /// The plan's joint targets of step `steps - 1` and `steps`: the hand
    /// moves between them, continuously in time, not in 10 ms jumps (the
    /// reach plan keeps the reset's).
    previous: Targets,
    targets: Targets,
    tremor_phase: [f64; 3],
    dropout: Option<(f64, f64)>,
    /// Time the operator spent waiting for the robot (s): while the robot
    /// holds or recovers, a person stops and waits for it.
    waited_s: f64,
    /// Session time of the last step message seen.
    last_step_s: f64,
}

/// The virtual operator.
pub struct VirtualOperator {
    spec: TaskSpec,
    config: OperatorConfig,
    map: RetargetConfig,
    skeleton: HandSkeleton,
    rng: ChaCha8Rng,
    rest: Isometry3<f64>,
    wrist: Isometry3<f64>,
    performance: Option<Performance>,
    next_frame_s: Option<f64>,
    seq: u64,
    frozen: Option<Hand>,
}

impl VirtualOperator {
    /// An operator for `spec`'s task whose hand maps through `map`.
    pub fn new(spec: TaskSpec, config: OperatorConfig, map: RetargetConfig) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x0be7_a70e);
        let skeleton = HandSkeleton::default().scaled(rng.random_range(0.9..1.1));
        // Standing in front of the table, hand at chest height, palm down.
        let rest = Isometry3::from_parts(
            Translation3::new(
                rng.random_range(0.25..0.4),
                rng.random_range(-0.3..-0.15),
                rng.random_range(1.0..1.15),
            ),
            UnitQuaternion::from_euler_angles(
                rng.random_range(-0.1..0.1),
                rng.random_range(-0.1..0.1),
                rng.random_range(-0.3..0.3),
            ),
        );
        VirtualOperator {
            spec,
            config,
            map,
            skeleton,
            rng,
            rest,
            wrist: rest,
            performance: None,
            next_frame_s: None,
            seq: 0,
            frozen: None,
        }
    }

    /// Human angles that the linear map turns into the finger part of the
    /// hand's joint targets `hand` (its wrist joints first).
    fn finger_angles(&self, hand: &[f32]) -> HandAngles {
        let mut a = [0.0f32; HUMAN_ANGLES.len()];
        for (k, m) in self.map.fingers.iter().enumerate() {
            if m.multiplier != 0.0 {
                let q = hand.get(FIRST_FINGER + k).copied().unwrap_or(0.0);
                a[m.human] = (q - m.offset) / m.multiplier;
            }
        }
        let mut angles = HandAngles::from_array(&a);
        // Joints the robot does not have still move on a person: DIPs follow
        // PIPs, the other fingers spread with the index.
        let spread = angles.fingers[0].spread;
        for (f, g) in angles.fingers.iter_mut().enumerate() {
            g.dip = 0.7 * g.pip;
            if f > 0 {
                g.spread = -spread * f as f32 * 0.5;
            }
        }
        angles
    }

    fn start(&mut self, step: &StepMsg) {
        let Some(obs) = Observation::from_flat(self.spec.kind.obs_keys(), step.obs()) else {
            tracing::warn!(
                "virtual operator: reset message with {} observation values",
                step.obs_len
            );
            return;
        };
        let Some(kinematics) = ArmKinematics::of(self.spec.kind.robot()) else {
            tracing::warn!(
                "virtual operator: no arm kinematics for the {}",
                self.spec.kind.robot().name
            );
            return;
        };
        let arm: Vec<f64> = obs.arm_joint_pos.iter().map(|q| *q as f64).collect();
        let flange = kinematics.flange(&arm);
        let targets = targets_from(&obs.joint_positions());
        let plan = match self.spec.kind {
            TaskKind::FrankaReachPose => {
                let g = obs.goal_pose.map(f64::from);
                Plan::Reach {
                    from: flange,
                    to: Isometry3::from_parts(
                        Translation3::new(g[0], g[1], g[2]),
                        UnitQuaternion::from_quaternion(Quaternion::new(g[3], g[4], g[5], g[6])),
                    ),
                }
            }
            _ => Plan::Expert(Box::new(ScriptedExpert::new(
                &self.spec,
                &obs,
                step.episode_seed ^ 0x09e7_a70e,
            ))),
        };
        let rng = &mut self.rng;
        let mut jitter = |r: f64| rng.random_range(-r..=r);
        let rest = Isometry3::from_parts(
            Translation3::from(
                self.rest.translation.vector
                    + Vector3::new(jitter(0.03), jitter(0.03), jitter(0.03)),
            ),
            UnitQuaternion::from_euler_angles(jitter(0.05), jitter(0.05), jitter(0.1))
                * self.rest.rotation,
        );
        let dropout =
            (self.rng.random_range(0.0..1.0) < self.config.dropout_probability).then(|| {
                (
                    self.rng.random_range(0.8..2.5),
                    self.rng.random_range(0.12..0.3),
                )
            });
        let tremor_phase =
            std::array::from_fn(|_| self.rng.random_range(0.0..std::f64::consts::TAU));
        self.performance = Some(Performance {
            reset_s: step.session_time_s,
            plan,
            arm: kinematics,
            calibration: Calibration {
                operator: rest,
                tool: flange,
                scale: self.map.wrist.position_scale as f64,
            },
            from: self.wrist,
            steps: 0,
            previous: targets,
            targets,
            tremor_phase,
            dropout,
            waited_s: 0.0,
            last_step_s: step.session_time_s,
        });
        self.frozen = None;
    }

    /// The operator's hand at session time `t` (Z-up wrist pose, fingers).
    fn hand_at(&mut self, t: f64) -> Option<(Isometry3<f64>, HandAngles, bool)> {
        let p = self.performance.as_mut()?;
        let since = t - p.reset_s;
        let hand_at = p.arm.dof();
        let mut targets = p.targets;
        let wrist = if since < RETURN_S {
            // Bring the hand back to its rest pose, smoothly.
            let to = p.calibration.operator;
            p.from
                .try_lerp_slerp(&to, smoothstep(since / RETURN_S), 1e-9)
                .unwrap_or(to)
        } else {
            // The plan's time in control steps: between steps k and k + 1.
            let tau = ((since - START_S - p.waited_s) / CONTROL_DT as f64).max(0.0);
            match &mut p.plan {
                Plan::Expert(expert) => {
                    let k = tau.floor();
                    while p.steps < k as usize + 1 {
                        p.previous = p.targets;
                        p.targets = targets_from(&expert.act());
                        p.steps += 1;
                    }
                    let frac = (tau - k) as f32;
                    targets = std::array::from_fn(|i| {
                        p.previous[i] + (p.targets[i] - p.previous[i]) * frac
                    });
                    let arm: Vec<f64> = targets[..hand_at].iter().map(|q| *q as f64).collect();
                    p.calibration.operator_for(&p.arm.flange(&arm))
                }
                Plan::Reach { from, to } => {
                    p.steps = p.steps.max(tau.floor() as usize + 1);
                    let plan_s = tau * CONTROL_DT as f64;
                    let reach = smoothstep(plan_s / REACH_S);
                    let close = smoothstep((plan_s - REACH_S) / PINCH_S) as f32;
                    for (k, q) in targets[hand_at..hand_at + HAND_DOF].iter_mut().enumerate() {
                        *q = HAND_OPEN[k] + (PINCH[k] - HAND_OPEN[k]) * close;
                    }
                    let flange = from.try_lerp_slerp(to, reach, 1e-9).unwrap_or(*to);
                    p.calibration.operator_for(&flange)
                }
            }
        };
        let amp = self.config.tremor_m;
        let ph = p.tremor_phase;
        let w = std::f64::consts::TAU;
        let tremor = Vector3::new(
            amp * (w * 8.3 * t + ph[0]).sin(),
            amp * (w * 9.7 * t + ph[1]).sin(),
            amp * (w * 10.9 * t + ph[2]).sin(),
        );
        let frozen = p
            .dropout
            .is_some_and(|(at, len)| since >= at && since < at + len);
        let wrist = Isometry3::from_parts(
            Translation3::from(wrist.translation.vector + tremor),
            wrist.rotation,
        );
        self.wrist = wrist;
        Some((wrist, self.finger_angles(&targets[hand_at..]), frozen))
    }

    fn frame_at(&mut self, t: f64) -> Option<TrackingFrame> {
        let (wrist, angles, frozen) = self.hand_at(t)?;
        let native = |m: Matrix4<f64>| y_up_to_z_up().transpose() * m.cast::<f32>();
        let hand = match (&self.frozen, frozen) {
            (Some(h), true) => h.clone(),
            _ => {
                let h = Hand::new(
                    native(wrist.to_homogeneous()),
                    self.skeleton.joints(&angles, self.config.side),
                );
                self.frozen = frozen.then(|| h.clone());
                h
            }
        };
        self.seq += 1;
        let mut frame = TrackingFrame::empty(self.seq, t);
        // The head sways a little, so a frozen hand is not a duplicate frame.
        let sway = 0.003 * (std::f64::consts::TAU * 0.3 * t).sin();
        frame.head = native(Isometry3::translation(0.0, sway - 0.1, 1.6).to_homogeneous());
        *frame.hand_mut(self.config.side) = Some(hand);
        Some(frame)
    }
}

/// `3 s^2 - 2 s^3` of `s` clamped to 0..1: a start and stop without jerk.
fn smoothstep(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * (3.0 - 2.0 * s)
}

impl FrameSource for VirtualOperator {
    fn poll(&mut self, now_s: f64, _timeout: Duration) -> Result<Poll, SourceError> {
        if self.performance.is_none() {
            return Ok(Poll::Idle);
        }
        let mut t = *self.next_frame_s.get_or_insert(now_s);
        if t > now_s {
            return Ok(Poll::Idle);
        }
        if t < now_s - 0.05 {
            // Fell behind (a stalled machine): a headset drops, not bursts, frames.
            t = now_s;
        }
        self.next_frame_s = Some(t + 1.0 / self.config.rate_hz);
        let Some(frame) = self.frame_at(t) else {
            return Ok(Poll::Idle);
        };
        // The same bytes a headset forwarder would publish, decoded by the
        // same function as network frames.
        let text = json::write_frame(&frame);
        Ok(Poll::Frame(Box::new(Incoming {
            decoded: decode_payload(text.as_bytes(), self.seq),
            received_ns: now_ns(),
            due_s: Some(t),
        })))
    }

    fn on_step(&mut self, step: &StepMsg) {
        if step.kind() == Some(StepKind::Reset) {
            self.start(step);
            return;
        }
        if let Some(p) = self.performance.as_mut().filter(|p| p.steps > 0) {
            if step.flags().safety_engaged() {
                p.waited_s += (step.session_time_s - p.last_step_s).max(0.0);
            }
            p.last_step_s = step.session_time_s;
        }
        if let Some(p) = self.performance.as_mut() {
            p.last_step_s = step.session_time_s;
        }
    }

    fn describe(&self) -> String {
        format!(
            "synthetic ({} hand, {} Hz)",
            match self.config.side {
                Side::Left => "left",
                Side::Right => "right",
            },
            self.config.rate_hz
        )
    }
}
