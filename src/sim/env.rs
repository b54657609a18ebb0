//! The environment API over the rapier3d scene: `reset(seed)`,
//! `step(action)`, observations per key and exact state snapshots.
//!
//! One environment is one world: the task's robot (the kinematic UR5 or
//! Panda arm, with the Adapt Hand's finger multibodies or the Franka Hand's
//! jaws), the support boxes and the cube (the pose tasks: neither).
//! Control runs at 100 Hz; actions are the robot's joint targets (radians,
//! metres for a gripper jaw), clamped to the joint limits and rate-limited
//! to the joint velocity limit before the kinematic arm and the finger
//! motors follow them; the joints a task does not command
//! ([`super::TaskKind::commanded`]) hold their targets.

use dexbridge_robot::joints::RobotTable;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;
use serde::Serialize;

use super::robot::{insert_robot, RobotHandles, RobotModel};
use super::task::{
    reward, reward_split, Measured, Progress, RewardInputs, RewardKind, SuccessTracker, TaskKind,
    TaskSpec, BOX_SIDE, CONTROL_DT, CUBE_MASS, CUBE_SIDE,
};
use super::SimError;

/// Joint velocity limit applied to every commanded target (rad/s).
pub const VELOCITY_LIMIT: f32 = std::f32::consts::PI;

/// [`SimError::Diverged`] if a commanded joint's velocity (rad/s) is not
/// finite or above `bound`.
fn check_joint_speeds(
    robot: &RobotTable,
    qd: &[f32],
    step: usize,
    bound: f32,
) -> Result<(), SimError> {
    match qd.iter().position(|v| !v.is_finite() || v.abs() > bound) {
        Some(j) => Err(SimError::Diverged {
            step,
            what: format!(
                "joint {} moves at {} rad/s (bound {bound})",
                robot.action_joints().nth(j).unwrap_or("?"),
                qd[j]
            ),
        }),
        None => Ok(()),
    }
}
/// Physics substeps (solver iterations) per 10 ms control step, 1: each
/// substep rebuilds the finger multibodies' mass matrices, and with the
/// kinematic arm one is enough for the scripted expert (see
/// docs/notes/sim-kinematic-arm.md).
pub const SOLVER_ITERATIONS: usize = 1;
/// Speculative contact margin (m).
pub const PREDICTION_DISTANCE: f32 = 0.005;
/// Friction of the cube, boxes and robot links.
pub const FRICTION: f32 = 1.0;

/// Contact points closer than this count as touching (m); rapier also
/// reports speculative contacts a few millimetres apart.
const TOUCH_DISTANCE: f32 = 1e-3;

const BOX_GROUP: Group = Group::GROUP_2;
const CUBE_GROUP: Group = Group::GROUP_3;
const FLOOR_GROUP: Group = Group::GROUP_4;

/// Observation keys and their sizes on the UR5 + Adapt Hand tasks, in the
/// order of [`Observation::flat_all`] (61 values).
pub const OBS_KEYS: [(&str, usize); 7] = [
    ("arm_joint_pos", 6),
    ("arm_joint_vel", 6),
    ("hand_joint_pos", 15),
    ("eef_pose", 7),
    ("object_pos", 3),
    ("prev_action", 21),
    ("object_in_eef", 3),
];

/// Observation keys of Franka lift: the thesis' 40 values (arm 7 + 7,
/// gripper 1, flange pose 7, cube 3, goal 7, previous action 8) and the cube
/// in the flange frame.
pub const FRANKA_LIFT_OBS_KEYS: [(&str, usize); 8] = [
    ("arm_joint_pos", 7),
    ("arm_joint_vel", 7),
    ("hand_joint_pos", 1),
    ("eef_pose", 7),
    ("object_pos", 3),
    ("goal_pose", 7),
    ("prev_action", 8),
    ("object_in_eef", 3),
];

/// Observation keys of Franka reach with hand pose: the thesis' 71 values
/// (arm 7 + 7, hand 15, flange pose 7, target pose 7, thumb and index tips
/// 6, previous action 22), then the target in the flange frame and the
/// tips' gap (80 in all).
pub const FRANKA_REACH_OBS_KEYS: [(&str, usize); 9] = [
    ("arm_joint_pos", 7),
    ("arm_joint_vel", 7),
    ("hand_joint_pos", 15),
    ("eef_pose", 7),
    ("goal_pose", 7),
    ("fingertip_pos", 6),
    ("prev_action", 22),
    ("goal_in_eef", 6),
    ("tip_gap", 3),
];

impl TaskKind {
    /// The task's observation keys and sizes, in [`Observation::flat_all`] order.
    pub fn obs_keys(self) -> &'static [(&'static str, usize)] {
        match self {
            TaskKind::Lift | TaskKind::PickPlace | TaskKind::HandPose => &OBS_KEYS,
            TaskKind::FrankaLift => &FRANKA_LIFT_OBS_KEYS,
            TaskKind::FrankaReachPose => &FRANKA_REACH_OBS_KEYS,
        }
    }
}

/// What a policy sees after a step, one field per observation key; a task
/// observes the keys of [`TaskKind::obs_keys`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Observation {
    /// The task's keys and sizes.
    #[serde(skip)]
    pub keys: &'static [(&'static str, usize)],
    /// Arm joint positions (rad).
    pub arm_joint_pos: Vec<f32>,
    /// Arm joint velocities (rad/s): the kinematic arm's, which are the rate
    /// of change of its rate-limited targets.
    pub arm_joint_vel: Vec<f32>,
    /// The actuated hand (and wrist) joint positions (rad; the gripper's jaw in m).
    pub hand_joint_pos: Vec<f32>,
    /// Flange (tool0, panda_link8) position (m) and orientation quaternion
    /// (w, x, y, z) in the base frame.
    pub eef_pose: [f32; 7],
    /// Cube centre (m).
    pub object_pos: [f32; 3],
    /// The previous (clamped) action.
    pub prev_action: Vec<f32>,
    /// Cube centre in the flange frame (m): where the cube is relative to
    /// the hand, which a policy would otherwise have to compute from
    /// `eef_pose` and `object_pos`.
    pub object_in_eef: [f32; 3],
    /// The episode's goal: position (m) and quaternion (w, x, y, z); the
    /// cube's goal for lift, the flange's target pose for reach.
    pub goal_pose: [f32; 7],
    /// Thumb and index fingertip positions (m; zero without fingertips).
    pub fingertip_pos: [f32; 6],
    /// The goal pose in the flange frame: its position (m) and the rotation
    /// from the flange to it as a rotation vector (rad), the errors reach's
    /// reward measures, which a policy would otherwise have to compute from
    /// `eef_pose` and `goal_pose`.
    pub goal_in_eef: [f32; 6],
    /// Index tip minus thumb tip (m): the pinch's gap.
    pub tip_gap: [f32; 3],
}

impl Observation {
    /// The values of one observation key (`None` for a key the task does not observe).
    pub fn key(&self, name: &str) -> Option<&[f32]> {
        if !self.keys.iter().any(|(k, _)| *k == name) {
            return None;
        }
        Some(match name {
            "arm_joint_pos" => &self.arm_joint_pos,
            "arm_joint_vel" => &self.arm_joint_vel,
            "hand_joint_pos" => &self.hand_joint_pos,
            "eef_pose" => &self.eef_pose,
            "object_pos" => &self.object_pos,
            "prev_action" => &self.prev_action,
            "object_in_eef" => &self.object_in_eef,
            "goal_pose" => &self.goal_pose,
            "fingertip_pos" => &self.fingertip_pos,
            "goal_in_eef" => &self.goal_in_eef,
            "tip_gap" => &self.tip_gap,
            _ => return None,
        })
    }

    /// Concatenates the given keys (an unknown key is an error).
    pub fn flat(&self, keys: &[String]) -> Result<Vec<f32>, SimError> {
        let mut out = Vec::new();
        for k in keys {
            out.extend_from_slice(self.key(k).ok_or_else(|| {
                SimError::UnknownKey {
                    key: k.clone(),
                    known: self
                        .keys
                        .iter()
                        .map(|(k, _)| *k)
                        .collect::<Vec<_>>()
                        .join(", "),
                }
            })?);
        }
        Ok(out)
    }
}

/// Extra facts about a step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepInfo {
    /// Success tracking (success, lifted, dropped, ...).
    pub progress: Progress,
    /// The episode ran out of time (truncation, not failure: bootstrap from it).
    pub timed_out: bool,
    /// The episode ended on a failure (the cube fell off).
    pub failed: bool,
    /// Cube height above its rest height (m).
    pub cube_height: f32,
    /// Step index within the episode (1 after the first step).
    pub step: usize,
    /// Reach with hand pose: [`Env::reach_error`] after the step (zero on
    /// the other tasks, which have no target pose, unless their reward is
    /// [`RewardKind::ReachPinch`]).
    pub reach_error: [f32; 3],
}

/// Result of [`Env::step`].
#[derive(Debug, Clone)]
pub struct Step {
    /// Observation after the step.
    pub obs: Observation,
    /// Reward of the step.
    pub reward: f32,
    /// The reward as the arm's terms and the hand's, where its terms
    /// separate so ([`reward_split`]).
    pub reward_split: Option<[f32; 2]>,
    /// The episode is over (success, failure or time-out).
    pub done: bool,
    /// Details.
    pub info: StepInfo,
    /// The action actually commanded after clamping and rate limiting.
    pub applied: Vec<f32>,
}

/// One simulated environment: a task's robot and scene.
pub struct Env {
    spec: TaskSpec,
    robot_model: RobotModel,
    world: PhysicsWorld,
    robot: RobotHandles,
    /// The cube (`None` in a scene without one).
    cube: Option<RigidBodyHandle>,
    limits: Vec<[f32; 2]>,
    target: Vec<f32>,
    cube_start: Vector,
    /// The episode's goal (see [`TaskSpec::sample_goal`]).
    goal: (Vector, Rotation),
    tracker: SuccessTracker,
    steps: usize,
    curriculum_step: u64,
    done: bool,
}

impl Env {
    /// Builds an environment for `spec` on its task's robot (the URDF
    /// compiled in), placed at the task's home configuration with the cube at
    /// the centre of its box. Call [`Env::reset`] to start a seeded episode.
    pub fn new(spec: TaskSpec) -> Result<Self, SimError> {
        let robot_model = RobotModel::embedded(spec.kind.robot())?;
        let robot = spec.kind.robot();
        if spec.home.len() != robot.action_dim() {
            return Err(SimError::ActionLength {
                got: spec.home.len(),
                expected: robot.action_dim(),
            });
        }
        let cube = spec.boxes.first().map_or(Vector::ZERO, |b| {
            Vector::new(b[0], b[1], spec.rest_height())
        });
        let (world, robot, cube_handle) = build_world(&spec, &robot_model, cube, &spec.home)?;
        let limits = robot.action_limits();
        Ok(Env {
            tracker: SuccessTracker::new(&spec),
            target: spec.home.clone(),
            goal: (spec.goal(cube), Rotation::IDENTITY),
            spec,
            robot_model,
            world,
            robot,
            cube: cube_handle,
            limits,
            cube_start: cube,
            steps: 0,
            curriculum_step: 0,
            done: false,
        })
    }

    /// The task.
    pub fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    /// The robot's joint layout.
    pub fn robot(&self) -> &'static RobotTable {
        self.robot.table()
    }

    /// Joint limits of the action joints (rad, m for a gripper jaw).
    pub fn action_limits(&self) -> &[[f32; 2]] {
        &self.limits
    }

    /// Starts a new episode: robot at home (hand-pose: the hand perturbed
    /// by [`TaskSpec::start_jitter`]), cube placed and goal sampled from `seed`.
    pub fn reset(&mut self, seed: u64) -> Result<Observation, SimError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let cube = self.spec.sample_cube(&mut rng);
        let mut start = self.spec.home.clone();
        let jitter = self.spec.start_jitter;
        let arm = self.robot().arm_dof();
        if jitter > 0.0 {
            for (q, [lo, hi]) in start[arm..].iter_mut().zip(&self.limits[arm..]) {
                *q = (*q + rng.random_range(-jitter..=jitter)).clamp(*lo, *hi);
            }
        }
        self.goal = self.spec.sample_goal(&mut rng, cube);
        let (world, robot, cube_handle) = build_world(&self.spec, &self.robot_model, cube, &start)?;
        self.world = world;
        self.robot = robot;
        self.cube = cube_handle;
        self.cube_start = cube;
        self.target = start;
        self.tracker = SuccessTracker::new(&self.spec);
        self.steps = 0;
        self.done = false;
        Ok(self.observe())
    }

    /// Where the cube started this episode.
    pub fn cube_start(&self) -> Vector {
        self.cube_start
    }

    /// The episode's goal: the cube's (lift, pick-and-place) or the flange's
    /// target pose (reach with hand pose).
    pub fn goal(&self) -> (Vector, Rotation) {
        self.goal
    }

    /// Advances one 10 ms control step towards the joint targets `action`.
    ///
    /// Non-finite actions are refused; others are clamped to the joint limits
    /// and to what the velocity limit allows in one step.
    pub fn step(&mut self, action: &[f32]) -> Result<Step, SimError> {
        let ad = self.limits.len();
        if action.len() != ad {
            return Err(SimError::ActionLength {
                got: action.len(),
                expected: ad,
            });
        }
        if let Some(i) = action.iter().position(|a| !a.is_finite()) {
            return Err(SimError::NonFiniteAction {
                index: i,
                value: action[i],
            });
        }
        if self.done {
            return Err(SimError::EpisodeOver);
        }
        let prev = std::mem::take(&mut self.target);
        let applied = command(&self.spec, &self.limits, &prev, action);
        let rate: Vec<f32> = applied
            .iter()
            .zip(&prev)
            .map(|(a, p)| (a - p) / CONTROL_DT)
            .collect();
        self.target = applied.clone();
        self.robot.set_targets(&mut self.world, &applied, &rate);
        self.world.step();
        self.robot.saturate_speeds(&mut self.world);
        self.steps += 1;
        self.curriculum_step += 1;

        let (cube, speed) = match self.cube {
            Some(h) => {
                let b = &self.world.bodies[h];
                (b.translation(), b.linvel().length())
            }
            None => (Vector::ZERO, 0.0),
        };
        let (q, qd) = self.robot.joint_state(&self.world);
        let measured = Measured {
            cube,
            cube_speed: speed,
            pose_error: self.spec.pose_error(&q[self.robot().arm_dof()..]),
            // Only the reach task's success and reward read it.
            reach: if self.spec.kind == TaskKind::FrankaReachPose
                || self.spec.reward == RewardKind::ReachPinch
            {
                self.reach_error()
            } else {
                [0.0; 3]
            },
        };
        let progress = self.tracker.update(&self.spec, &measured);
        check_joint_speeds(self.robot(), &qd, self.steps, self.spec.max_joint_speed)?;
        let inputs = RewardInputs {
            grasp_point: self.grasp_point(),
            cube,
            goal: self.goal.0,
            action: &applied,
            prev_action: &prev,
            joint_vel: &qd,
            arm_dof: self.robot().arm_dof(),
            progress,
            curriculum_step: self.curriculum_step,
            penalty_ramp_steps: self.spec.penalty_ramp_steps,
            measured,
        };
        let r = reward(self.spec.reward, &inputs);
        let split = reward_split(self.spec.reward, &inputs);
        let timed_out = self.steps >= self.spec.max_steps && !progress.success;
        let failed = progress.fell;
        self.done = progress.success || timed_out || failed;
        let obs = self.observe();
        if let Some(i) = obs.flat_all().iter().position(|v| !v.is_finite()) {
            return Err(SimError::Diverged {
                step: self.steps,
                what: format!("observation value {i} is not finite"),
            });
        }
        Ok(Step {
            obs,
            reward: r,
            reward_split: split,
            done: self.done,
            info: StepInfo {
                progress,
                timed_out,
                failed,
                cube_height: cube.z - self.spec.rest_height(),
                step: self.steps,
                reach_error: measured.reach,
            },
            applied,
        })
    }

    /// The flange's position error (m) and orientation error (rad) from the
    /// episode's target pose, and the thumb-index tip distance (m; 0
    /// without fingertips).
    pub fn reach_error(&self) -> [f32; 3] {
        let flange = self.robot.flange_pose(&self.world);
        let (p, r) = self.goal;
        let pos = (flange.translation - p).length();
        let rot = (flange.rotation.inverse() * r).to_axis_angle().1;
        let rot = if rot > std::f32::consts::PI {
            2.0 * std::f32::consts::PI - rot
        } else {
            rot
        };
        let tips = self.robot.fingertips(&self.world);
        let pinch = match tips.as_slice() {
            [thumb, index, ..] => (*thumb - *index).length(),
            _ => 0.0,
        };
        [pos, rot, pinch]
    }

    /// The joint targets [`Env::step`] would command for `action` now: clamped
    /// to the joint limits and to what the velocity limit allows from the
    /// previous target. Entries past the action width are ignored, missing
    /// ones and those the task does not command hold the previous target.
    pub fn command_for(&self, action: &[f32]) -> Vec<f32> {
        command(&self.spec, &self.limits, &self.target, action)
    }

    /// The observation of the current state.
    pub fn observe(&self) -> Observation {
        let (q, qd) = self.robot.joint_state(&self.world);
        let arm = self.robot().arm_dof();
        let tool = self.robot.flange_pose(&self.world);
        let cube = self
            .cube
            .map_or(Vector::ZERO, |h| self.world.bodies[h].translation());
        let (t, r) = (tool.translation, tool.rotation);
        let rel = r.inverse() * (cube - t);
        let (gp, gr) = self.goal;
        // The shorter way round (w >= 0), so the angle is at most pi.
        let dq = r.inverse() * gr;
        let ga = if dq.w < 0.0 { -dq } else { dq }.to_scaled_axis();
        let gt = r.inverse() * (gp - t);
        let mut fingertip_pos = [0.0; 6];
        for (o, tip) in fingertip_pos
            .chunks_mut(3)
            .zip(self.robot.fingertips(&self.world))
        {
            o.copy_from_slice(&[tip.x, tip.y, tip.z]);
        }
        Observation {
            keys: self.spec.kind.obs_keys(),
            arm_joint_pos: q[..arm].to_vec(),
            arm_joint_vel: qd[..arm].to_vec(),
            hand_joint_pos: q[arm..].to_vec(),
            eef_pose: [t.x, t.y, t.z, r.w, r.x, r.y, r.z],
            object_pos: [cube.x, cube.y, cube.z],
            prev_action: self.target.clone(),
            object_in_eef: [rel.x, rel.y, rel.z],
            goal_pose: [gp.x, gp.y, gp.z, gr.w, gr.x, gr.y, gr.z],
            fingertip_pos,
            goal_in_eef: [gt.x, gt.y, gt.z, ga.x, ga.y, ga.z],
            tip_gap: [
                fingertip_pos[3] - fingertip_pos[0],
                fingertip_pos[4] - fingertip_pos[1],
                fingertip_pos[5] - fingertip_pos[2],
            ],
        }
    }

    /// The grasp centre: the gripper's tool centre point, or midway between
    /// the thumb tip and the mean of the finger tips.
    pub fn grasp_point(&self) -> Vector {
        if let Some(tcp) = self.robot.tcp(&self.world) {
            return tcp;
        }
        let tips = self.robot.fingertips(&self.world);
        match tips.split_first() {
            Some((thumb, fingers)) if !fingers.is_empty() => {
                let mean = fingers.iter().fold(Vector::ZERO, |a, b| a + *b) / fingers.len() as f32;
                (*thumb + mean) / 2.0
            }
            _ => self.robot.flange_pose(&self.world).translation,
        }
    }

    /// World positions of the fingertips (thumb first; none for a gripper).
    pub fn fingertips(&self) -> Vec<Vector> {
        self.robot.fingertips(&self.world)
    }

    /// Names of what touches the cube now: robot link names, `box` or `floor`.
    pub fn cube_contacts(&self) -> Vec<String> {
        let mut out = Vec::new();
        let Some(cube) = self.cube else {
            return out;
        };
        for c in self.world.bodies[cube].colliders() {
            for pair in self.world.narrow_phase.contact_pairs_with(*c) {
                let touching = pair
                    .manifolds()
                    .iter()
                    .flat_map(|m| m.points.iter())
                    .any(|p| p.dist < TOUCH_DISTANCE);
                if !touching {
                    continue;
                }
                let other = if pair.collider1 == *c {
                    pair.collider2
                } else {
                    pair.collider1
                };
                let Some(other_body) = self.world.colliders.get(other).and_then(|c| c.parent())
                else {
                    continue;
                };
                let name = self
                    .robot
                    .link_bodies
                    .iter()
                    .find(|(_, h)| **h == other_body)
                    .map(|(n, _)| n.clone())
                    .unwrap_or_else(|| "scene".to_string());
                out.push(name);
            }
        }
        out.sort();
        out.dedup();
        out
    }

    /// The commanded joint targets.
    pub fn target(&self) -> &[f32] {
        &self.target
    }

    /// A snapshot of the simulator state, see [`Env::state_layout`]:
    /// every generalised joint position and velocity of the robot, the cube's
    /// pose and velocity (at rest at the origin without a cube), and the
    /// commanded targets.
    pub fn state(&self) -> Vec<f32> {
        let (q, qd) = self.robot.full_state(&self.world);
        let mut s = q;
        s.extend(qd);
        match self.cube {
            Some(h) => {
                let b = &self.world.bodies[h];
                let p = b.position();
                let (v, w) = (b.linvel(), b.angvel());
                s.extend([p.translation.x, p.translation.y, p.translation.z]);
                s.extend([p.rotation.w, p.rotation.x, p.rotation.y, p.rotation.z]);
                s.extend([v.x, v.y, v.z, w.x, w.y, w.z]);
            }
            None => s.extend([
                0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            ]),
        }
        s.extend(&self.target);
        s
    }

    /// Layout of [`Env::state`], for dataset attributes.
    pub fn state_layout(&self) -> String {
        let (q, _) = self.robot.full_state(&self.world);
        let k = self.robot.kinematic_dof();
        format!(
            "robot joint positions ({n}: the {k} kinematic arm and wrist joints, then the {f} finger \
             joints finger by finger in URDF order, each base to tip), robot joint velocities ({n}, \
             same order), cube position (3), cube quaternion w x y z (4), cube linear velocity (3), \
             cube angular velocity (3), commanded targets ({a})",
            n = q.len(),
            f = q.len() - k,
            a = self.limits.len()
        )
    }
}

/// The joint targets for `action` from the previous targets `prev`: clamped
/// to `limits` and to what the velocity limit allows in one step; entries
/// past the action width are ignored, missing ones and those `spec`'s task
/// does not command hold `prev`.
fn command(spec: &TaskSpec, limits: &[[f32; 2]], prev: &[f32], action: &[f32]) -> Vec<f32> {
    let max_delta = VELOCITY_LIMIT * CONTROL_DT;
    let mut applied = prev.to_vec();
    let commanded = spec.kind.commanded();
    for (i, a) in action
        .iter()
        .enumerate()
        .take(limits.len())
        .filter(|(i, _)| commanded.contains(i))
    {
        let [lo, hi] = limits[i];
        applied[i] = a
            .clamp(lo, hi)
            .clamp(prev[i] - max_delta, prev[i] + max_delta);
    }
    applied
}

impl Observation {
    /// Every key of [`Observation::keys`], in order (61 values on the UR5 tasks).
    pub fn flat_all(&self) -> Vec<f32> {
        let mut v = Vec::with_capacity(80);
        for (k, _) in self.keys {
            v.extend_from_slice(self.key(k).unwrap_or(&[]));
        }
        v
    }

    /// The joint positions, arm then hand (the action layout).
    pub fn joint_positions(&self) -> Vec<f32> {
        let mut q = self.arm_joint_pos.clone();
        q.extend_from_slice(&self.hand_joint_pos);
        q
    }

    /// The inverse of [`Observation::flat_all`] for a task observing `keys`;
    /// `None` if `v` has the wrong length.
    pub fn from_flat(keys: &'static [(&'static str, usize)], v: &[f32]) -> Option<Observation> {
        let total: usize = keys.iter().map(|(_, n)| n).sum();
        if v.len() != total {
            return None;
        }
        let mut o = Observation {
            keys,
            arm_joint_pos: vec![],
            arm_joint_vel: vec![],
            hand_joint_pos: vec![],
            eef_pose: [0.0; 7],
            object_pos: [0.0; 3],
            prev_action: vec![],
            object_in_eef: [0.0; 3],
            goal_pose: [0.0; 7],
            fingertip_pos: [0.0; 6],
            goal_in_eef: [0.0; 6],
            tip_gap: [0.0; 3],
        };
        let mut at = 0;
        for (k, n) in keys {
            let src = &v[at..at + n];
            at += n;
            let fixed: &mut [f32] = match *k {
                "arm_joint_pos" => {
                    o.arm_joint_pos = src.to_vec();
                    continue;
                }
                "arm_joint_vel" => {
                    o.arm_joint_vel = src.to_vec();
                    continue;
                }
                "hand_joint_pos" => {
                    o.hand_joint_pos = src.to_vec();
                    continue;
                }
                "prev_action" => {
                    o.prev_action = src.to_vec();
                    continue;
                }
                "eef_pose" => &mut o.eef_pose,
                "object_pos" => &mut o.object_pos,
                "object_in_eef" => &mut o.object_in_eef,
                "goal_pose" => &mut o.goal_pose,
                "fingertip_pos" => &mut o.fingertip_pos,
                "goal_in_eef" => &mut o.goal_in_eef,
                "tip_gap" => &mut o.tip_gap,
                _ => return None,
            };
            if fixed.len() != src.len() {
                return None;
            }
            fixed.copy_from_slice(src);
        }
        Some(o)
    }
}

/// The scene of `spec`: the robot at joint configuration `start`, the boxes
/// and, when the task has one, the cube at `cube`.
fn build_world(
    spec: &TaskSpec,
    robot_model: &RobotModel,
    cube: Vector,
    start: &[f32],
) -> Result<(PhysicsWorld, RobotHandles, Option<RigidBodyHandle>), SimError> {
    let mut world = PhysicsWorld::new();
    world.gravity = Vector::new(0.0, 0.0, -9.81);
    world.integration_parameters.dt = CONTROL_DT;
    world.integration_parameters.num_solver_iterations = SOLVER_ITERATIONS;
    // rapier's default 2 cm speculative margin made contacts between the hand
    // and a box top 1.3 cm below it drag the whole arm; 5 mm is enough at our
    // speeds (a link moves at most ~3 mm per 10 ms step) and halves the pairs.
    world.integration_parameters.normalized_prediction_distance = PREDICTION_DISTANCE;
    let robot = insert_robot(&mut world, robot_model, start)?;
    let half = BOX_SIDE / 2.0;
    for c in &spec.boxes {
        let body = world
            .bodies
            .insert(RigidBodyBuilder::fixed().translation(Vector::new(c[0], c[1], c[2])));
        let collider = ColliderBuilder::cuboid(half, half, half)
            .friction(FRICTION)
            .collision_groups(InteractionGroups::new(
                BOX_GROUP,
                Group::ALL,
                InteractionTestMode::And,
            ));
        world
            .colliders
            .insert_with_parent(collider, body, &mut world.bodies);
    }
    // A floor under the lowest box, so a dropped cube lands somewhere. Only
    // the cube meets it: the robot is bolted to it and its shoulder collider
    // reaches below z = 0.
    let floor_z = spec
        .boxes
        .iter()
        .map(|c| c[2] - half)
        .fold(0.0f32, f32::min);
    let floor = world
        .bodies
        .insert(RigidBodyBuilder::fixed().translation(Vector::new(0.0, 0.0, floor_z)));
    world.colliders.insert_with_parent(
        ColliderBuilder::halfspace(rapier3d::na::Unit::new_unchecked(Vector::Z))
            .friction(FRICTION)
            .collision_groups(InteractionGroups::new(
                FLOOR_GROUP,
                CUBE_GROUP,
                InteractionTestMode::And,
            )),
        floor,
        &mut world.bodies,
    );
    if !spec.kind.has_object() {
        return Ok((world, robot, None));
    }
    let c = CUBE_SIDE / 2.0;
    let cube_body = world.bodies.insert(
        RigidBodyBuilder::dynamic()
            .translation(cube)
            .can_sleep(false),
    );
    let collider = ColliderBuilder::cuboid(c, c, c)
        .mass(CUBE_MASS)
        .friction(FRICTION)
        .collision_groups(InteractionGroups::new(
            CUBE_GROUP,
            Group::ALL,
            InteractionTestMode::And,
        ));
    world
        .colliders
        .insert_with_parent(collider, cube_body, &mut world.bodies);
    Ok((world, robot, Some(cube_body)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::MAX_JOINT_SPEED;
    use dexbridge_robot::joints::{ACTION_DIM, ARM_DOF, HAND_JOINTS, UR5_ADAPT_HAND};

    #[test]
    fn a_joint_past_the_speed_bound_or_not_finite_is_divergence() {
        let mut qd = [1.0f32; ACTION_DIM];
        assert!(check_joint_speeds(&UR5_ADAPT_HAND, &qd, 3, MAX_JOINT_SPEED).is_ok());
        qd[ARM_DOF + 1] = -MAX_JOINT_SPEED * 2.0;
        let e = check_joint_speeds(&UR5_ADAPT_HAND, &qd, 3, MAX_JOINT_SPEED)
            .unwrap_err()
            .to_string();
        assert!(e.contains("step 3") && e.contains(HAND_JOINTS[1]), "{e}");
        qd[ARM_DOF + 1] = f32::NAN;
        assert!(check_joint_speeds(&UR5_ADAPT_HAND, &qd, 3, MAX_JOINT_SPEED).is_err());
        qd[ARM_DOF + 1] = MAX_JOINT_SPEED;
        assert!(check_joint_speeds(&UR5_ADAPT_HAND, &qd, 3, MAX_JOINT_SPEED).is_ok());
    }
}
