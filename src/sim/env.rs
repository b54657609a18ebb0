//! The environment API over the rapier3d scene: `reset(seed)`,
//! `step(action)`, observations per key and exact state snapshots.
//!
//! One environment is one world: the kinematic UR5 arm with the Adapt Hand's
//! finger multibodies, the support boxes and the cube (hand-pose: neither).
//! Control runs at 100 Hz; actions are the 21 joint targets (radians),
//! clamped to the joint limits and rate-limited to the joint velocity limit
//! before the kinematic arm and the finger motors follow them; the joints a
//! task does not command ([`super::TaskKind::commanded`]) hold their targets.

use dexbridge_robot::joints::{action_joints, ACTION_DIM, ARM_DOF, HAND_DOF};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;
use serde::Serialize;

use super::robot::{insert_robot, RobotHandles, RobotModel};
use super::task::{
    reward, Progress, RewardInputs, SuccessTracker, TaskSpec, BOX_SIDE, CONTROL_DT, CUBE_MASS,
    CUBE_SIDE,
};
use super::SimError;

/// Joint velocity limit applied to every commanded target (rad/s).
pub const VELOCITY_LIMIT: f32 = std::f32::consts::PI;

/// [`SimError::Diverged`] if a commanded joint's velocity (rad/s) is not
/// finite or above `bound`.
fn check_joint_speeds(qd: &[f32], step: usize, bound: f32) -> Result<(), SimError> {
    match qd.iter().position(|v| !v.is_finite() || v.abs() > bound) {
        Some(j) => Err(SimError::Diverged {
            step,
            what: format!(
                "joint {} moves at {} rad/s (bound {bound})",
                action_joints().nth(j).unwrap_or("?"),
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

/// Observation keys and their sizes, in the order of [`Observation::flat`].
pub const OBS_KEYS: [(&str, usize); 7] = [
    ("arm_joint_pos", ARM_DOF),
    ("arm_joint_vel", ARM_DOF),
    ("hand_joint_pos", HAND_DOF),
    ("eef_pose", 7),
    ("object_pos", 3),
    ("prev_action", ACTION_DIM),
    ("object_in_eef", 3),
];

/// What a policy sees after a step, one field per observation key.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Observation {
    /// UR5 joint positions (rad).
    pub arm_joint_pos: [f32; ARM_DOF],
    /// UR5 joint velocities (rad/s): the kinematic arm's, which are the rate
    /// of change of its rate-limited targets.
    pub arm_joint_vel: [f32; ARM_DOF],
    /// The 15 actuated hand and wrist joint positions (rad).
    pub hand_joint_pos: [f32; HAND_DOF],
    /// tool0 position (m) and orientation quaternion (w, x, y, z) in base_link.
    pub eef_pose: [f32; 7],
    /// Cube centre (m).
    pub object_pos: [f32; 3],
    /// The previous (clamped) action.
    pub prev_action: [f32; ACTION_DIM],
    /// Cube centre in the tool0 frame (m): where the cube is relative to
    /// the hand, which a policy would otherwise have to compute from
    /// `eef_pose` and `object_pos`.
    pub object_in_eef: [f32; 3],
}

impl Observation {
    /// The values of one observation key.
    pub fn key(&self, name: &str) -> Option<&[f32]> {
        Some(match name {
            "arm_joint_pos" => &self.arm_joint_pos,
            "arm_joint_vel" => &self.arm_joint_vel,
            "hand_joint_pos" => &self.hand_joint_pos,
            "eef_pose" => &self.eef_pose,
            "object_pos" => &self.object_pos,
            "prev_action" => &self.prev_action,
            "object_in_eef" => &self.object_in_eef,
            _ => return None,
        })
    }

    /// Concatenates the given keys (an unknown key is an error).
    pub fn flat(&self, keys: &[String]) -> Result<Vec<f32>, SimError> {
        let mut out = Vec::new();
        for k in keys {
            out.extend_from_slice(self.key(k).ok_or_else(|| SimError::UnknownKey(k.clone()))?);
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
}

/// Result of [`Env::step`].
#[derive(Debug, Clone)]
pub struct Step {
    /// Observation after the step.
    pub obs: Observation,
    /// Reward of the step.
    pub reward: f32,
    /// The episode is over (success, failure or time-out).
    pub done: bool,
    /// Details.
    pub info: StepInfo,
    /// The action actually commanded after clamping and rate limiting.
    pub applied: [f32; ACTION_DIM],
}

/// One simulated UR5 + Adapt Hand environment.
pub struct Env {
    spec: TaskSpec,
    robot_model: RobotModel,
    world: PhysicsWorld,
    robot: RobotHandles,
    /// The cube (`None` in a scene without one).
    cube: Option<RigidBodyHandle>,
    limits: [[f32; 2]; ACTION_DIM],
    target: [f32; ACTION_DIM],
    cube_start: Vector,
    tracker: SuccessTracker,
    steps: usize,
    curriculum_step: u64,
    done: bool,
}

impl Env {
    /// Builds an environment for `spec` from a URDF, placed at the task's home
    /// configuration with the cube at the centre of its box. Call
    /// [`Env::reset`] to start a seeded episode.
    pub fn new(spec: TaskSpec, urdf: &'static str) -> Result<Self, SimError> {
        let cube = spec.boxes.first().map_or(Vector::ZERO, |b| {
            Vector::new(b[0], b[1], spec.rest_height())
        });
        let robot_model = RobotModel::parse(urdf)?;
        let (world, robot, cube_handle) = build_world(&spec, &robot_model, cube, &spec.home)?;
        let limits = robot.action_limits();
        Ok(Env {
            tracker: SuccessTracker::new(&spec),
            target: spec.home,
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

    /// Joint limits of the 21 action joints (rad).
    pub fn action_limits(&self) -> &[[f32; 2]; ACTION_DIM] {
        &self.limits
    }

    /// Starts a new episode: robot at home (hand-pose: the hand perturbed
    /// by [`TaskSpec::start_jitter`]), cube placed from `seed`.
    pub fn reset(&mut self, seed: u64) -> Result<Observation, SimError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let cube = self.spec.sample_cube(&mut rng);
        let mut start = self.spec.home;
        let jitter = self.spec.start_jitter;
        if jitter > 0.0 {
            for (q, [lo, hi]) in start[ARM_DOF..].iter_mut().zip(&self.limits[ARM_DOF..]) {
                *q = (*q + rng.random_range(-jitter..=jitter)).clamp(*lo, *hi);
            }
        }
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

    /// Advances one 10 ms control step towards the joint targets `action`.
    ///
    /// Non-finite actions are refused; others are clamped to the joint limits
    /// and to what the velocity limit allows in one step.
    pub fn step(&mut self, action: &[f32]) -> Result<Step, SimError> {
        if action.len() != ACTION_DIM {
            return Err(SimError::ActionLength(action.len()));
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
        let prev = self.target;
        let applied = self.command_for(action);
        self.target = applied;
        let mut rate = [0.0; ACTION_DIM];
        for i in 0..ACTION_DIM {
            rate[i] = (applied[i] - prev[i]) / CONTROL_DT;
        }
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
        let pose_error = self.spec.pose_error(&q[ARM_DOF..]);
        let progress = self.tracker.update(&self.spec, cube, speed, pose_error);
        check_joint_speeds(&qd, self.steps, self.spec.max_joint_speed)?;
        let r = reward(
            self.spec.reward,
            &RewardInputs {
                grasp_point: self.grasp_point(),
                cube,
                goal: self.spec.goal(self.cube_start),
                action: &applied,
                prev_action: &prev,
                joint_vel: &qd,
                progress,
                curriculum_step: self.curriculum_step,
                pose_error,
            },
        );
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
            done: self.done,
            info: StepInfo {
                progress,
                timed_out,
                failed,
                cube_height: cube.z - self.spec.rest_height(),
                step: self.steps,
            },
            applied,
        })
    }

    /// The joint targets [`Env::step`] would command for `action` now: clamped
    /// to the joint limits and to what the velocity limit allows from the
    /// previous target. Entries past the action width are ignored, missing
    /// ones and those the task does not command hold the previous target.
    pub fn command_for(&self, action: &[f32]) -> [f32; ACTION_DIM] {
        let prev = self.target;
        let max_delta = VELOCITY_LIMIT * CONTROL_DT;
        let mut applied = prev;
        let commanded = self.spec.kind.commanded();
        for (i, a) in action
            .iter()
            .enumerate()
            .take(ACTION_DIM)
            .filter(|(i, _)| commanded.contains(i))
        {
            let [lo, hi] = self.limits[i];
            applied[i] = a
                .clamp(lo, hi)
                .clamp(prev[i] - max_delta, prev[i] + max_delta);
        }
        applied
    }

    /// The observation of the current state.
    pub fn observe(&self) -> Observation {
        let (q, qd) = self.robot.joint_state(&self.world);
        let tool = self.robot.tool0_pose(&self.world);
        let cube = self
            .cube
            .map_or(Vector::ZERO, |h| self.world.bodies[h].translation());
        let mut arm_joint_pos = [0.0; ARM_DOF];
        let mut arm_joint_vel = [0.0; ARM_DOF];
        let mut hand_joint_pos = [0.0; HAND_DOF];
        arm_joint_pos.copy_from_slice(&q[..ARM_DOF]);
        arm_joint_vel.copy_from_slice(&qd[..ARM_DOF]);
        hand_joint_pos.copy_from_slice(&q[ARM_DOF..]);
        let (t, r) = (tool.translation, tool.rotation);
        let rel = r.inverse() * (cube - t);
        Observation {
            arm_joint_pos,
            arm_joint_vel,
            hand_joint_pos,
            eef_pose: [t.x, t.y, t.z, r.w, r.x, r.y, r.z],
            object_pos: [cube.x, cube.y, cube.z],
            prev_action: self.target,
            object_in_eef: [rel.x, rel.y, rel.z],
        }
    }

    /// The grasp centre: midway between the thumb tip and the mean of the finger tips.
    pub fn grasp_point(&self) -> Vector {
        let tips = self.robot.fingertips(&self.world);
        let fingers = (tips[1] + tips[2] + tips[3] + tips[4]) / 4.0;
        (tips[0] + fingers) / 2.0
    }

    /// World positions of the five fingertips (thumb first).
    pub fn fingertips(&self) -> [Vector; 5] {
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
    pub fn target(&self) -> &[f32; ACTION_DIM] {
        &self.target
    }

    /// A snapshot of the simulator state, see [`STATE_LAYOUT`]:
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
        s.extend(self.target);
        s
    }
}

/// Layout of [`Env::state`], for dataset attributes.
pub const STATE_LAYOUT: &str = "robot joint positions (28: the 8 kinematic arm and wrist joints, then the 20 finger joints \
finger by finger in URDF order: index, middle, ring, little, thumb, each base to tip), robot joint velocities (28, same order), \
cube position (3), cube quaternion w x y z (4), cube linear velocity (3), cube angular velocity (3), \
commanded targets (21)";

impl Observation {
    /// Every key in [`OBS_KEYS`] order (61 values).
    pub fn flat_all(&self) -> Vec<f32> {
        let mut v = Vec::with_capacity(64);
        for (k, _) in OBS_KEYS {
            v.extend_from_slice(self.key(k).unwrap_or(&[]));
        }
        v
    }

    /// The 21 joint positions, arm then hand (the action layout).
    pub fn joint_positions(&self) -> [f32; ACTION_DIM] {
        let mut q = [0.0; ACTION_DIM];
        q[..ARM_DOF].copy_from_slice(&self.arm_joint_pos);
        q[ARM_DOF..].copy_from_slice(&self.hand_joint_pos);
        q
    }

    /// The inverse of [`Observation::flat_all`]; `None` if `v` has the wrong length.
    pub fn from_flat_all(v: &[f32]) -> Option<Observation> {
        let total: usize = OBS_KEYS.iter().map(|(_, n)| n).sum();
        if v.len() != total {
            return None;
        }
        let mut o = Observation {
            arm_joint_pos: [0.0; ARM_DOF],
            arm_joint_vel: [0.0; ARM_DOF],
            hand_joint_pos: [0.0; HAND_DOF],
            eef_pose: [0.0; 7],
            object_pos: [0.0; 3],
            prev_action: [0.0; ACTION_DIM],
            object_in_eef: [0.0; 3],
        };
        let mut at = 0;
        for (k, n) in OBS_KEYS {
            let dst: &mut [f32] = match k {
                "arm_joint_pos" => &mut o.arm_joint_pos,
                "arm_joint_vel" => &mut o.arm_joint_vel,
                "hand_joint_pos" => &mut o.hand_joint_pos,
                "eef_pose" => &mut o.eef_pose,
                "object_pos" => &mut o.object_pos,
                "object_in_eef" => &mut o.object_in_eef,
                _ => &mut o.prev_action,
            };
            dst.copy_from_slice(&v[at..at + n]);
            at += n;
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
    start: &[f32; ACTION_DIM],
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
    // A floor, so a dropped cube lands somewhere. Only the cube meets it:
    // the robot is bolted to it and its shoulder collider reaches below z = 0.
    let floor = world.bodies.insert(RigidBodyBuilder::fixed());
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
    use dexbridge_robot::joints::HAND_JOINTS;

    #[test]
    fn a_joint_past_the_speed_bound_or_not_finite_is_divergence() {
        let mut qd = [1.0f32; ACTION_DIM];
        assert!(check_joint_speeds(&qd, 3, MAX_JOINT_SPEED).is_ok());
        qd[ARM_DOF + 1] = -MAX_JOINT_SPEED * 2.0;
        let e = check_joint_speeds(&qd, 3, MAX_JOINT_SPEED)
            .unwrap_err()
            .to_string();
        assert!(e.contains("step 3") && e.contains(HAND_JOINTS[1]), "{e}");
        qd[ARM_DOF + 1] = f32::NAN;
        assert!(check_joint_speeds(&qd, 3, MAX_JOINT_SPEED).is_err());
        qd[ARM_DOF + 1] = MAX_JOINT_SPEED;
        assert!(check_joint_speeds(&qd, 3, MAX_JOINT_SPEED).is_ok());
    }
}
