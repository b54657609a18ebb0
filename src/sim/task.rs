//! The tasks: the UR5 + Adapt Hand's lift and pick-and-place (scene
//! geometry, cube randomisation), the hand-configuration task of the
//! thesis' Wd-GAIL (section 4.4.1), and the Franka Panda's lift with its
//! gripper and reach with hand pose (sections 3.2.2, 3.2.3), with their
//! success definitions and reward functions.
//!
//! World frame = the robot's base link, z up. Geometry follows DESIGN.md and
//! the thesis (sections 3.2.2, 3.2.3, 3.3.4, 4.1.1, 4.4.1, 4.4.2).

use std::ops::Range;

use std::f32::consts::{FRAC_PI_2, PI};

use dexbridge_robot::joints::{
    RobotTable, FRANKA, FRANKA_ADAPT_HAND, HAND_DOF, PANDA_READY, UR5_ADAPT_HAND,
};
use rand::Rng;
use rapier3d::math::{Rotation, Vector};
use serde::{Deserialize, Serialize};

/// Side of the cube (m).
pub const CUBE_SIDE: f32 = 0.06;
/// Mass of the cube (kg).
pub const CUBE_MASS: f32 = 0.1;
/// Side of each support box (m).
pub const BOX_SIDE: f32 = 0.25;
/// Control period (s): the environment runs at 100 Hz.
pub const CONTROL_DT: f32 = 0.01;
/// Control rate (Hz).
pub const CONTROL_RATE_HZ: f64 = 100.0;

/// The default of [`TaskSpec::max_joint_speed`] (rad/s, 50): a
/// commanded joint moving faster than this ends the episode as diverged.
/// Every step saturates the joints at [`super::SERVO_SPEED_LIMIT`]
/// (2 pi rad/s), so in practice this catches non-finite velocities; it is
/// there because wound-up joint velocities can grow without bound while
/// every observed value stays finite, until a reward term overflows (see
/// docs/notes/joint-speeds.md).
pub const MAX_JOINT_SPEED: f32 = 50.0;

/// Which task an environment runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum TaskKind {
    /// Lift the cube more than 4 cm above its rest height and hold it 0.5 s.
    Lift,
    /// Carry the cube from the first box and leave it on the second.
    PickPlace,
    /// The hand configuration task (thesis section 4.4.1, Figure 3.7): the
    /// Adapt Hand and its wrist alone go from an open hand to
    /// [`HAND_POSE_TARGET`] and hold it to the end of the episode; the arm
    /// holds its home pose and there is no object.
    HandPose,
    /// Franka Lift (thesis section 3.2.2): the Panda with the Franka Hand
    /// lifts the cube from the table towards a sampled goal; success = the
    /// cube more than 4 cm above its rest height for 0.5 s.
    FrankaLift,
    /// Franka Reach with Hand Pose (thesis section 3.2.3): the Panda with
    /// the Adapt Hand brings its flange to a sampled pose and touches the
    /// thumb tip to the index tip, and holds both to the end of the episode.
    FrankaReachPose,
}

impl TaskKind {
    /// The task's name on the command line and in datasets.
    pub fn name(self) -> &'static str {
        match self {
            TaskKind::Lift => "lift",
            TaskKind::PickPlace => "pick-place",
            TaskKind::HandPose => "hand-pose",
            TaskKind::FrankaLift => "franka-lift",
            TaskKind::FrankaReachPose => "franka-reach-pose",
        }
    }

    /// Whether the task runs on the UR5 + Adapt Hand, the robot teleop,
    /// the scripted expert and the live view are built for.
    pub fn on_ur5(self) -> bool {
        self.robot().name == UR5_ADAPT_HAND.name
    }

    /// The robot the task runs on.
    pub fn robot(self) -> &'static RobotTable {
        match self {
            TaskKind::Lift | TaskKind::PickPlace | TaskKind::HandPose => &UR5_ADAPT_HAND,
            TaskKind::FrankaLift => &FRANKA,
            TaskKind::FrankaReachPose => &FRANKA_ADAPT_HAND,
        }
    }

    /// The reward the thesis used for this task (hand-pose: the joint-space
    /// closeness, the thesis trained it from demos alone).
    pub fn default_reward(self) -> RewardKind {
        match self {
            TaskKind::Lift | TaskKind::FrankaLift => RewardKind::Dense,
            TaskKind::PickPlace => RewardKind::DistanceThenSuccess,
            TaskKind::HandPose => RewardKind::PoseCloseness,
            TaskKind::FrankaReachPose => RewardKind::ReachPinch,
        }
    }

    /// Whether the scene has the cube (and its boxes): not the two pose tasks.
    pub fn has_object(self) -> bool {
        !matches!(self, TaskKind::HandPose | TaskKind::FrankaReachPose)
    }

    /// The entries of the robot's action this task commands: all of them,
    /// or hand-pose's 15 hand and wrist joints (the arm holds its home pose
    /// whatever the action says).
    pub fn commanded(self) -> Range<usize> {
        let robot = self.robot();
        match self {
            TaskKind::HandPose => robot.arm_dof()..robot.action_dim(),
            _ => 0..robot.action_dim(),
        }
    }

    /// Whether success is judged on the episode's last step (a pose reached
    /// and held to the end) rather than the first step it holds.
    pub fn judged_at_end(self) -> bool {
        matches!(self, TaskKind::HandPose | TaskKind::FrankaReachPose)
    }
}

/// The hand-pose task's target (rad, the 15 hand entries of an action): the
/// "task completion" grasp shape of the thesis' Figure 3.7, wrist pitched
/// and yawed a little, thumb opposed and flexed, fingers curled.
pub const HAND_POSE_TARGET: [f32; HAND_DOF] = [
    0.2, -0.1, // wrist pitch, yaw
    0.8, 0.2, 0.5, 0.3, // thumb CMC1, CMC2, MCP, IP
    -0.1, 0.9, 0.6, // index spread, MCP, PIP
    0.9, 0.6, // middle
    0.9, 0.6, // ring
    0.9, 0.6, // little
];

impl std::fmt::Display for TaskKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Reward functions (thesis section 3.2.2 and 4.4.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum RewardKind {
    /// Reach + lift + goal tracking + curriculum-weighted action-rate and joint-velocity penalties.
    Dense,
    /// 1 on success, else 0.
    Sparse,
    /// Hand-to-cube closeness until the cube reaches the target area, then success feedback.
    DistanceThenSuccess,
    /// Hand-pose: `1 - tanh(e / 0.2)` of the largest hand joint error `e`
    /// (rad) from the target configuration, 10 on success.
    PoseCloseness,
    /// Reach with hand pose (thesis equation 3.18): 1 for being alive, minus
    /// the flange's position error (m) and orientation error (rad), minus 3
    /// times the thumb-index tip distance (m), 10 while that distance is
    /// within the pinch tolerance, minus 0.001 times the squared joint speeds.
    ReachPinch,
}

impl RewardKind {
    /// Whether [`reward_split`] separates this reward into the arm's terms
    /// and the hand's.
    pub fn splits(self) -> bool {
        self == RewardKind::ReachPinch
    }
}

/// Geometry and limits of a task.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TaskSpec {
    /// The task.
    pub kind: TaskKind,
    /// Centres of the support boxes (the cube starts on the first).
    pub boxes: Vec<[f32; 3]>,
    /// Half-range of the uniform cube placement around the first box's centre (m).
    pub spawn_half_range: f32,
    /// Steps before an episode times out.
    pub max_steps: usize,
    /// Reward function.
    pub reward: RewardKind,
    /// Height above rest that counts as lifted (m).
    pub lift_height: f32,
    /// Consecutive lifted steps that make a lift a success (hand-pose: the
    /// steps in the pose that end an episode of `max_steps` in success).
    pub hold_steps: usize,
    /// Target area of pick-and-place: x range then y range (m).
    pub target_xy: [[f32; 2]; 2],
    /// Joint configuration at the start of every episode (rad).
    pub home: Vec<f32>,
    /// A commanded joint moving faster than this (rad/s) ends the episode
    /// as diverged ([`MAX_JOINT_SPEED`] unless set).
    #[serde(default = "default_max_joint_speed")]
    pub max_joint_speed: f32,
    /// Hand-pose: the hand configuration to reach and hold (rad, the 15
    /// hand entries of an action); [`HAND_POSE_TARGET`].
    #[serde(default = "default_pose_target")]
    pub pose_target: [f32; HAND_DOF],
    /// Hand-pose: every hand joint within this of [`TaskSpec::pose_target`]
    /// (rad) counts as in the pose. Default 0.1.
    #[serde(default = "default_pose_tolerance")]
    pub pose_tolerance: f32,
    /// Half-range of the uniform per-joint perturbation of the hand's start
    /// configuration around `home` (rad, clamped to the joint limits; 0 on
    /// the cube tasks, 0.1 on hand-pose).
    #[serde(default)]
    pub start_jitter: f32,
    /// Franka lift: the box the cube's goal is sampled from, x, y and z
    /// ranges (m); all zero on the other tasks.
    #[serde(default)]
    pub goal_range: [[f32; 2]; 3],
    /// Franka reach with hand pose: the target sampling and success tolerances.
    #[serde(default)]
    pub reach: ReachSpec,
    /// Steps of each environment over which the dense reward's penalty
    /// weights rise from 1e-4 to 1e-1 ([`PENALTY_RAMP_STEPS`] unless set).
    #[serde(default = "default_penalty_ramp_steps")]
    pub penalty_ramp_steps: u64,
}

/// The target poses and tolerances of the reach-with-hand-pose task
/// (thesis sections 3.2.3, 4.1.1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReachSpec {
    /// Inner and outer radius of the cylinder targets are sampled in (m).
    pub radius: [f32; 2],
    /// Height range of the targets (m).
    pub height: [f32; 2],
    /// Half-range of the targets' azimuth about the base's z axis from +x (rad, 90 deg).
    pub azimuth: f32,
    /// Half-range of the targets' roll and pitch about the downward flange (rad, 20 deg).
    pub tilt: f32,
    /// Half-range of the targets' yaw (rad, 90 deg).
    pub yaw: f32,
    /// Flange position error that counts as reached (m).
    pub position_tolerance: f32,
    /// Flange orientation error that counts as reached (rad).
    pub rotation_tolerance: f32,
    /// Thumb-index tip distance that counts as a pinch (m).
    pub pinch_tolerance: f32,
}

impl Default for ReachSpec {
    fn default() -> Self {
        ReachSpec {
            radius: [0.2, 0.6],
            height: [0.3, 0.6],
            azimuth: FRAC_PI_2,
            tilt: 20f32.to_radians(),
            yaw: FRAC_PI_2,
            position_tolerance: 0.01,
            rotation_tolerance: 0.15,
            pinch_tolerance: 0.005,
        }
    }
}

fn default_pose_target() -> [f32; HAND_DOF] {
    HAND_POSE_TARGET
}

fn default_pose_tolerance() -> f32 {
    0.1
}

fn default_max_joint_speed() -> f32 {
    MAX_JOINT_SPEED
}

impl TaskSpec {
    /// The task with the thesis' geometry and defaults.
    pub fn new(kind: TaskKind) -> Self {
        let robot = kind.robot();
        let base = TaskSpec {
            kind,
            boxes: vec![],
            spawn_half_range: 0.0,
            max_steps: 400,
            reward: kind.default_reward(),
            lift_height: 0.04,
            hold_steps: 50,
            target_xy: [[0.0; 2]; 2],
            home: vec![0.0; robot.action_dim()],
            max_joint_speed: MAX_JOINT_SPEED,
            pose_target: HAND_POSE_TARGET,
            pose_tolerance: default_pose_tolerance(),
            start_jitter: 0.0,
            goal_range: [[0.0; 2]; 3],
            reach: ReachSpec::default(),
            penalty_ramp_steps: PENALTY_RAMP_STEPS,
        };
        let mut spec = match kind {
            TaskKind::Lift => TaskSpec {
                boxes: vec![[0.6, 0.0, 0.125]],
                spawn_half_range: 0.06,
                ..base
            },
            TaskKind::PickPlace => TaskSpec {
                boxes: vec![[0.65, 0.2, 0.125], [0.65, -0.2, 0.125]],
                spawn_half_range: 0.03,
                max_steps: 700,
                hold_steps: 10,
                target_xy: [[0.525, 0.775], [-0.325, -0.075]],
                ..base
            },
            // 2 s (the thesis' horizon); success = in the pose for its last 0.5 s.
            TaskKind::HandPose => TaskSpec {
                max_steps: 200,
                lift_height: 0.0,
                start_jitter: 0.1,
                ..base
            },
            // The table is a box whose top is the robot's base plane; the
            // cube starts in a 6 cm square (thesis section 4.2.1), its goal
            // in Isaac Lab's lift command ranges; 5 s episodes.
            TaskKind::FrankaLift => TaskSpec {
                boxes: vec![[0.5, 0.0, -BOX_SIDE / 2.0]],
                spawn_half_range: 0.03,
                max_steps: 500,
                goal_range: [[0.4, 0.6], [-0.25, 0.25], [0.25, 0.5]],
                ..base
            },
            // 3 s (the thesis' 300 steps); success = reached and pinched for its last 0.5 s.
            TaskKind::FrankaReachPose => TaskSpec {
                max_steps: 300,
                lift_height: 0.0,
                ..base
            },
        };
        if !kind.on_ur5() {
            // The Panda starts at its ready pose, gripper or hand open.
            for (h, q) in spec.home.iter_mut().zip(PANDA_READY) {
                *h = q as f32;
            }
            if kind == TaskKind::FrankaLift {
                if let Some(g) = spec.home.last_mut() {
                    *g = dexbridge_robot::joints::PANDA_FINGER_TRAVEL.1 as f32;
                }
            }
            return spec;
        }
        // The home pose is reachable by construction (checked in tests); a
        // failed IK would leave the all-zero configuration. Hand-pose holds
        // the arm where lift starts, the hand in the air before its box.
        let c = match spec.boxes.first() {
            Some(b) => *b,
            None => TaskSpec::new(TaskKind::Lift).boxes[0],
        };
        let cube = [
            c[0] as f64,
            c[1] as f64,
            (c[2] + BOX_SIDE / 2.0 + CUBE_SIDE / 2.0) as f64,
        ];
        if let Ok(home) = super::home::home_configuration(cube) {
            spec.home = home.to_vec();
        }
        spec
    }

    /// Height of the cube's centre when it rests on a box (0 without boxes).
    pub fn rest_height(&self) -> f32 {
        self.boxes
            .first()
            .map_or(0.0, |b| b[2] + BOX_SIDE / 2.0 + CUBE_SIDE / 2.0)
    }

    /// Samples the cube's initial centre (the origin without boxes).
    pub fn sample_cube(&self, rng: &mut impl Rng) -> Vector {
        let Some(&c) = self.boxes.first() else {
            return Vector::ZERO;
        };
        let r = self.spawn_half_range;
        Vector::new(
            c[0] + rng.random_range(-r..=r),
            c[1] + rng.random_range(-r..=r),
            self.rest_height(),
        )
    }

    /// Where the cube should end up: pick-and-place's second box, or 10 cm
    /// above the rest position for lift (the goal of the tracking reward).
    pub fn goal(&self, cube_start: Vector) -> Vector {
        match self.kind {
            TaskKind::Lift => cube_start + Vector::new(0.0, 0.0, 0.1),
            TaskKind::PickPlace => {
                let b = self.boxes[1];
                Vector::new(b[0], b[1], self.rest_height())
            }
            TaskKind::HandPose | TaskKind::FrankaLift | TaskKind::FrankaReachPose => cube_start,
        }
    }

    /// Samples the episode's goal after the cube was placed at `cube_start`:
    /// franka lift's cube goal in [`TaskSpec::goal_range`], franka reach's
    /// flange target pose in [`TaskSpec::reach`]'s cylinder (orientation:
    /// the flange pointing down, tilted by roll and pitch, turned by yaw);
    /// the other tasks' fixed [`TaskSpec::goal`] with no rotation, drawing
    /// nothing from `rng`.
    pub fn sample_goal(&self, rng: &mut impl Rng, cube_start: Vector) -> (Vector, Rotation) {
        let mut uniform = |r: [f32; 2]| {
            if r[1] > r[0] {
                rng.random_range(r[0]..=r[1])
            } else {
                r[0]
            }
        };
        match self.kind {
            TaskKind::FrankaLift => {
                let [x, y, z] = self.goal_range;
                (
                    Vector::new(uniform(x), uniform(y), uniform(z)),
                    Rotation::IDENTITY,
                )
            }
            TaskKind::FrankaReachPose => {
                let c = &self.reach;
                let [ri, ro] = c.radius;
                let s = uniform([0.0, 1.0]);
                let r = (ri * ri + s * (ro * ro - ri * ri)).sqrt();
                let theta = uniform([-c.azimuth, c.azimuth]);
                let z = uniform(c.height);
                let roll = uniform([-c.tilt, c.tilt]);
                let pitch = uniform([-c.tilt, c.tilt]);
                let yaw = uniform([-c.yaw, c.yaw]);
                let rot = Rotation::from_rotation_z(yaw)
                    * Rotation::from_rotation_x(PI)
                    * Rotation::from_rotation_x(roll)
                    * Rotation::from_rotation_y(pitch);
                (Vector::new(r * theta.cos(), r * theta.sin(), z), rot)
            }
            _ => (self.goal(cube_start), Rotation::IDENTITY),
        }
    }

    /// The largest absolute error (rad) of the hand joint positions `hand`
    /// (the 15 hand entries) from [`TaskSpec::pose_target`].
    pub fn pose_error(&self, hand: &[f32]) -> f32 {
        hand.iter()
            .zip(&self.pose_target)
            .map(|(q, t)| (q - t).abs())
            .fold(0.0, f32::max)
    }

    /// Whether the cube centre is inside pick-and-place's target area.
    pub fn in_target_area(&self, cube: Vector) -> bool {
        let [xr, yr] = self.target_xy;
        cube.x >= xr[0] && cube.x <= xr[1] && cube.y >= yr[0] && cube.y <= yr[1]
    }
}

/// What the success tracker saw in one step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Progress {
    /// The task is achieved (the episode ends).
    pub success: bool,
    /// The cube is above the lift threshold now.
    pub lifted: bool,
    /// The cube was above the lift threshold at some step.
    pub ever_lifted: bool,
    /// The cube was lifted, then fell back or off.
    pub dropped: bool,
    /// The cube left the boxes (fell to the floor).
    pub fell: bool,
    /// Pick-and-place: the cube was inside the target area while lifted.
    pub reached_target: bool,
    /// Hand-pose: every hand joint is within the tolerance of the target
    /// now; reach with hand pose: the flange is at its target and the hand pinches.
    pub in_pose: bool,
    /// Reach with hand pose: the thumb and index tips are within the pinch tolerance.
    pub pinched: bool,
}

/// What the success tracker and the reward measure after a step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Measured {
    /// Cube centre (the origin without a cube).
    pub cube: Vector,
    /// Cube speed (m/s).
    pub cube_speed: f32,
    /// Hand-pose: the hand's [`TaskSpec::pose_error`] (rad).
    pub pose_error: f32,
    /// Reach with hand pose: the flange's position error (m) and
    /// orientation error (rad) from the target, and the thumb-index tip distance (m).
    pub reach: [f32; 3],
}

/// Tracks success over an episode.
#[derive(Debug, Clone)]
pub struct SuccessTracker {
    /// Updates so far (steps of the episode).
    steps: usize,
    rest_height: f32,
    lift_height: f32,
    hold_steps: usize,
    streak: usize,
    progress: Progress,
}

impl SuccessTracker {
    /// A tracker for a new episode.
    pub fn new(spec: &TaskSpec) -> Self {
        SuccessTracker {
            steps: 0,
            rest_height: spec.rest_height(),
            lift_height: spec.lift_height,
            hold_steps: spec.hold_steps,
            streak: 0,
            progress: Progress::default(),
        }
    }

    /// Updates with what was measured after a step.
    pub fn update(&mut self, spec: &TaskSpec, m: &Measured) -> Progress {
        let p = &mut self.progress;
        let cube = m.cube;
        self.steps += 1;
        if spec.kind.judged_at_end() {
            if spec.kind == TaskKind::HandPose {
                p.in_pose = m.pose_error <= spec.pose_tolerance;
            } else {
                let c = &spec.reach;
                let [pos, rot, pinch] = m.reach;
                p.pinched = pinch <= c.pinch_tolerance;
                p.in_pose = pos <= c.position_tolerance && rot <= c.rotation_tolerance && p.pinched;
            }
            // Reach and hold: judged on the episode's last step.
            self.streak = if p.in_pose { self.streak + 1 } else { 0 };
            p.success = self.steps >= spec.max_steps && self.streak >= self.hold_steps;
            return *p;
        }
        p.lifted = cube.z > self.rest_height + self.lift_height;
        p.ever_lifted |= p.lifted;
        p.fell = cube.z < self.rest_height - CUBE_SIDE;
        match spec.kind {
            TaskKind::Lift | TaskKind::FrankaLift => {
                self.streak = if p.lifted { self.streak + 1 } else { 0 };
                p.dropped = p.ever_lifted && !p.lifted;
                p.success = self.streak >= self.hold_steps;
            }
            TaskKind::PickPlace => {
                let inside = spec.in_target_area(cube);
                p.reached_target |= inside && p.lifted;
                let resting = (cube.z - self.rest_height).abs() < 0.01 && m.cube_speed < 0.05;
                // Dropped in transport: back at rest height outside the target.
                p.dropped = p.ever_lifted && !p.lifted && !inside;
                self.streak = if inside && resting {
                    self.streak + 1
                } else {
                    0
                };
                p.success = self.streak >= self.hold_steps;
            }
            TaskKind::HandPose | TaskKind::FrankaReachPose => {}
        }
        *p
    }
}

/// Inputs of a reward evaluation.
#[derive(Debug, Clone, Copy)]
pub struct RewardInputs<'a> {
    /// Grasp centre of the hand (between thumb and fingers, or the
    /// gripper's tool centre point), world frame.
    pub grasp_point: Vector,
    /// Cube centre.
    pub cube: Vector,
    /// Goal of the cube (see [`TaskSpec::goal`]).
    pub goal: Vector,
    /// This and the previous action (raw joint targets).
    pub action: &'a [f32],
    /// Previous action.
    pub prev_action: &'a [f32],
    /// Joint velocities of the action joints, arm first.
    pub joint_vel: &'a [f32],
    /// How many of `joint_vel` are the arm's.
    pub arm_dof: usize,
    /// Success tracking after the step.
    pub progress: Progress,
    /// Environment steps taken since the environment was made (curriculum clock).
    pub curriculum_step: u64,
    /// Steps over which the penalty weights rise ([`TaskSpec::penalty_ramp_steps`]).
    pub penalty_ramp_steps: u64,
    /// What was measured after the step.
    pub measured: Measured,
}

/// Steps of each environment over which the penalty weights rise (the
/// thesis' 10,000, section 3.2.2).
pub const PENALTY_RAMP_STEPS: u64 = 10_000;

/// Curriculum of the penalty weights: 1e-4 rising linearly to 1e-1 over
/// `ramp` steps.
pub fn penalty_weight(step: u64, ramp: u64) -> f32 {
    const W0: f32 = 1e-4;
    const W1: f32 = 1e-1;
    W0 + (step as f32 / ramp.max(1) as f32).min(1.0) * (W1 - W0)
}

fn default_penalty_ramp_steps() -> u64 {
    PENALTY_RAMP_STEPS
}

fn closeness(d: f32, sigma: f32) -> f32 {
    1.0 - (d / sigma).tanh()
}

/// The reward of one step, split into the terms the arm's joints answer
/// to and those the hand's answer to, where its terms separate so
/// ([`RewardKind::ReachPinch`]: the flange's pose errors and the arm's
/// speeds; the tips' distance, the pinch and the hand's speeds); `None`
/// for the others, whose terms all follow the cube. The parts sum to
/// [`reward`] up to rounding ([`reward`] keeps the thesis' order of terms,
/// so seeded runs without the split are unchanged).
pub fn reward_split(kind: RewardKind, r: &RewardInputs<'_>) -> Option<[f32; 2]> {
    if !kind.splits() {
        return None;
    }
    let [pos, rot, pinch] = r.measured.reach;
    let arm = r.arm_dof.min(r.joint_vel.len());
    let speed = |v: &[f32]| 1e-3 * v.iter().map(|v| v * v).sum::<f32>();
    let pinched = f32::from(u8::from(r.progress.pinched));
    Some([
        1.0 - pos - rot - speed(&r.joint_vel[..arm]),
        -3.0 * pinch + 10.0 * pinched - speed(&r.joint_vel[arm..]),
    ])
}

/// The reward of one step.
pub fn reward(kind: RewardKind, r: &RewardInputs<'_>) -> f32 {
    let reach = closeness((r.grasp_point - r.cube).length(), 0.1);
    match kind {
        RewardKind::Sparse => f32::from(u8::from(r.progress.success)),
        RewardKind::Dense => {
            let lifted = f32::from(u8::from(r.progress.lifted));
            let d_goal = (r.goal - r.cube).length();
            let track = lifted * (16.0 * closeness(d_goal, 0.3) + 5.0 * closeness(d_goal, 0.05));
            let w = penalty_weight(r.curriculum_step, r.penalty_ramp_steps);
            let rate: f32 = r
                .action
                .iter()
                .zip(r.prev_action)
                .map(|(a, b)| (a - b).powi(2))
                .sum();
            let vel: f32 = r.joint_vel.iter().map(|v| v * v).sum();
            reach + 15.0 * lifted + track - w * (rate + vel)
        }
        RewardKind::DistanceThenSuccess => {
            if r.progress.success {
                10.0
            } else if r.progress.reached_target {
                // In the target area: only releasing there pays from now on.
                0.0
            } else {
                let carry = if r.progress.lifted {
                    closeness((r.goal - r.cube).length(), 0.3)
                } else {
                    0.0
                };
                reach + carry
            }
        }
        RewardKind::PoseCloseness => {
            if r.progress.success {
                10.0
            } else {
                closeness(r.measured.pose_error, 0.2)
            }
        }
        // The thesis' termination penalty (-10) has nothing to punish
        // here: actions are clamped to the joint limits and speeds
        // saturate, so no episode leaves its bounds. [`reward_split`]'s
        // parts sum to it up to rounding.
        RewardKind::ReachPinch => {
            let [pos, rot, pinch] = r.measured.reach;
            let vel: f32 = r.joint_vel.iter().map(|v| v * v).sum();
            let pinched = f32::from(u8::from(r.progress.pinched));
            1.0 - pos - rot - 3.0 * pinch + 10.0 * pinched - 1e-3 * vel
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dexbridge_robot::joints::{ACTION_DIM, ARM_DOF};

    fn at(cube: Vector) -> Measured {
        Measured {
            cube,
            ..Measured::default()
        }
    }

    fn posed(pose_error: f32) -> Measured {
        Measured {
            pose_error,
            ..Measured::default()
        }
    }

    #[test]
    fn penalty_curriculum_runs_from_1e4_to_1e1() {
        let t = PENALTY_RAMP_STEPS;
        assert!((penalty_weight(0, t) - 1e-4).abs() < 1e-9);
        assert!((penalty_weight(10_000, t) - 1e-1).abs() < 1e-7);
        assert!((penalty_weight(1_000_000, t) - 1e-1).abs() < 1e-7);
        assert!(penalty_weight(5_000, t) > penalty_weight(4_000, t));
        // A longer ramp is halfway at its middle.
        assert!((penalty_weight(50_000, 100_000) - 0.05005).abs() < 1e-6);
    }

    fn inputs<'a>(
        cube: Vector,
        progress: Progress,
        a: &'a [f32],
        b: &'a [f32],
    ) -> RewardInputs<'a> {
        RewardInputs {
            grasp_point: Vector::new(0.6, 0.0, 0.3),
            cube,
            goal: Vector::new(0.6, 0.0, 0.4),
            action: a,
            prev_action: b,
            joint_vel: &[0.0; 21],
            arm_dof: 6,
            progress,
            curriculum_step: 0,
            penalty_ramp_steps: PENALTY_RAMP_STEPS,
            measured: Measured::default(),
        }
    }

    #[test]
    fn rewards_follow_the_thesis_terms() {
        let still = [0.0f32; 21];
        let near = Vector::new(0.6, 0.0, 0.3);
        let rest = Progress::default();
        let lifted = Progress {
            lifted: true,
            ever_lifted: true,
            ..Progress::default()
        };
        // Dense: reach is 1 at the cube; lifting adds 15 plus goal tracking.
        let r0 = reward(RewardKind::Dense, &inputs(near, rest, &still, &still));
        assert!((r0 - 1.0).abs() < 1e-5, "{r0}");
        let r1 = reward(RewardKind::Dense, &inputs(near, lifted, &still, &still));
        assert!(r1 > r0 + 15.0, "{r1}");
        // The action-rate penalty lowers it.
        let jerk = [0.5f32; 21];
        assert!(reward(RewardKind::Dense, &inputs(near, rest, &jerk, &still)) < r0);
        // Sparse pays only on success.
        assert_eq!(
            reward(RewardKind::Sparse, &inputs(near, lifted, &still, &still)),
            0.0
        );
        let done = Progress {
            success: true,
            ..lifted
        };
        assert_eq!(
            reward(RewardKind::Sparse, &inputs(near, done, &still, &still)),
            1.0
        );
        // Distance-then-success: closeness first, nothing once in the target area, 10 on success.
        let far = Vector::new(0.9, 0.0, 0.3);
        let d_near = reward(
            RewardKind::DistanceThenSuccess,
            &inputs(near, rest, &still, &still),
        );
        let d_far = reward(
            RewardKind::DistanceThenSuccess,
            &inputs(far, rest, &still, &still),
        );
        assert!(d_near > d_far);
        let there = Progress {
            reached_target: true,
            ..lifted
        };
        assert_eq!(
            reward(
                RewardKind::DistanceThenSuccess,
                &inputs(near, there, &still, &still)
            ),
            0.0
        );
        assert_eq!(
            reward(
                RewardKind::DistanceThenSuccess,
                &inputs(near, done, &still, &still)
            ),
            10.0
        );
    }

    #[test]
    fn lift_succeeds_only_after_holding() {
        let spec = TaskSpec::new(TaskKind::Lift);
        let mut t = SuccessTracker::new(&spec);
        let up = Vector::new(0.6, 0.0, spec.rest_height() + 0.05);
        for i in 0..spec.hold_steps {
            let p = t.update(&spec, &at(up));
            assert_eq!(p.success, i + 1 == spec.hold_steps, "step {i}");
        }
    }

    #[test]
    fn pick_place_needs_the_cube_resting_in_the_target() {
        let spec = TaskSpec::new(TaskKind::PickPlace);
        let mut t = SuccessTracker::new(&spec);
        let held = Vector::new(0.65, -0.2, spec.rest_height() + 0.1);
        for _ in 0..20 {
            assert!(!t.update(&spec, &at(held)).success);
        }
        let placed = Vector::new(0.65, -0.2, spec.rest_height());
        let mut ok = false;
        for _ in 0..spec.hold_steps {
            ok = t.update(&spec, &at(placed)).success;
        }
        assert!(ok);
    }

    #[test]
    fn hand_pose_succeeds_when_its_last_steps_hold_the_pose() {
        let mut spec = TaskSpec::new(TaskKind::HandPose);
        spec.max_steps = 2 * spec.hold_steps + 1;
        assert!(!spec.kind.has_object() && spec.boxes.is_empty());
        assert_eq!(spec.kind.commanded(), ARM_DOF..ACTION_DIM);
        assert_eq!(spec.pose_error(&spec.pose_target), 0.0);
        let mut off = spec.pose_target;
        off[3] += 0.3;
        assert!((spec.pose_error(&off) - 0.3).abs() < 1e-6);
        let near = spec.pose_tolerance * 0.5;
        let mut t = SuccessTracker::new(&spec);
        // In the pose from the start: not a success before the last step.
        for i in 0..spec.max_steps {
            let p = t.update(&spec, &posed(near));
            assert_eq!(p.success, i + 1 == spec.max_steps, "step {i}");
            assert!(p.in_pose && !p.lifted && !p.fell);
        }
        // Leaving the pose within the last hold_steps: no success.
        let mut t = SuccessTracker::new(&spec);
        for i in 0..spec.max_steps {
            let e = if i == spec.max_steps - spec.hold_steps {
                0.3
            } else {
                near
            };
            assert!(!t.update(&spec, &posed(e)).success, "step {i}");
        }
        // The home arm is lift's, the hand open.
        assert_eq!(
            spec.home[..ARM_DOF],
            TaskSpec::new(TaskKind::Lift).home[..ARM_DOF]
        );
    }

    #[test]
    fn franka_tasks_run_on_the_panda_with_the_thesis_widths() {
        let lift = TaskSpec::new(TaskKind::FrankaLift);
        assert_eq!(lift.kind.robot().name, "franka");
        assert_eq!((lift.home.len(), lift.kind.commanded()), (8, 0..8));
        assert!(lift.kind.has_object() && !lift.kind.judged_at_end());
        assert_eq!(lift.home[7], 0.04, "the gripper starts open");
        // The table's top is the base plane: the cube rests on it.
        assert!((lift.rest_height() - CUBE_SIDE / 2.0).abs() < 1e-6);
        let reach = TaskSpec::new(TaskKind::FrankaReachPose);
        assert_eq!(reach.kind.robot().name, "franka-adapt-hand");
        assert_eq!((reach.home.len(), reach.kind.commanded()), (22, 0..22));
        assert!(!reach.kind.has_object() && reach.kind.judged_at_end());
        for spec in [&lift, &reach] {
            for (h, q) in spec.home.iter().zip(PANDA_READY) {
                assert_eq!(*h, q as f32);
            }
        }
    }

    #[test]
    fn franka_goals_are_sampled_in_the_thesis_ranges() {
        use rand::SeedableRng;
        let lift = TaskSpec::new(TaskKind::FrankaLift);
        let reach = TaskSpec::new(TaskKind::FrankaReachPose);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (mut yaws_low, mut yaws_high) = (false, false);
        for _ in 0..2000 {
            let cube = lift.sample_cube(&mut rng);
            assert!(
                (cube.x - 0.5).abs() <= 0.03 && cube.y.abs() <= 0.03,
                "{cube:?}"
            );
            let (g, rot) = lift.sample_goal(&mut rng, cube);
            assert!((0.4..=0.6).contains(&g.x) && (-0.25..=0.25).contains(&g.y));
            assert!((0.25..=0.5).contains(&g.z) && rot == Rotation::IDENTITY);
            let (p, rot) = reach.sample_goal(&mut rng, Vector::ZERO);
            let r = (p.x * p.x + p.y * p.y).sqrt();
            assert!(
                (0.2 - 1e-5..=0.6 + 1e-5).contains(&r) && p.x >= -1e-6,
                "{p:?}"
            );
            assert!((0.3..=0.6).contains(&p.z));
            // The flange's z axis points down, within the tilt of the vertical.
            let z = rot * Vector::Z;
            let tilt = (-z.z).clamp(-1.0, 1.0).acos();
            assert!(tilt <= 2f32.sqrt() * reach.reach.tilt + 1e-4, "tilt {tilt}");
            let x = rot * Vector::X;
            let yaw = x.y.atan2(x.x);
            yaws_low |= yaw < -1.0;
            yaws_high |= yaw > 1.0;
        }
        assert!(yaws_low && yaws_high, "yaw spans its range");
        // The UR5 tasks draw nothing for their goal.
        let spec = TaskSpec::new(TaskKind::Lift);
        let mut a = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let b = a.clone();
        let c = Vector::new(0.6, 0.0, spec.rest_height());
        assert_eq!(
            spec.sample_goal(&mut a, c).0,
            c + Vector::new(0.0, 0.0, 0.1)
        );
        assert_eq!(a, b);
    }

    #[test]
    fn franka_successes_follow_section_4_1_1() {
        // Lift: the cube above 4 cm for 50 steps.
        let spec = TaskSpec::new(TaskKind::FrankaLift);
        let mut t = SuccessTracker::new(&spec);
        let up = Vector::new(0.5, 0.0, spec.rest_height() + 0.041);
        for i in 0..spec.hold_steps {
            assert_eq!(t.update(&spec, &at(up)).success, i + 1 == spec.hold_steps);
        }
        // Reach: 1 cm, 0.15 rad, 5 mm, held for the last hold_steps steps.
        let mut spec = TaskSpec::new(TaskKind::FrankaReachPose);
        spec.max_steps = 60;
        let good = Measured {
            reach: [0.009, 0.14, 0.004],
            ..Measured::default()
        };
        for bad in [
            [0.011, 0.1, 0.001],
            [0.005, 0.16, 0.001],
            [0.005, 0.1, 0.006],
        ] {
            let mut t = SuccessTracker::new(&spec);
            let m = Measured {
                reach: bad,
                ..Measured::default()
            };
            for _ in 0..spec.max_steps {
                assert!(!t.update(&spec, &m).success, "{bad:?}");
            }
        }
        let mut t = SuccessTracker::new(&spec);
        for i in 0..spec.max_steps {
            let p = t.update(&spec, &good);
            assert!(p.in_pose && p.pinched);
            assert_eq!(p.success, i + 1 == spec.max_steps, "step {i}");
        }
    }

    /// The reach reward's inputs: the Panda's 7 arm joints first.
    fn reach_inputs(m: Measured, progress: Progress, joint_vel: &[f32]) -> RewardInputs<'_> {
        RewardInputs {
            grasp_point: Vector::ZERO,
            cube: Vector::ZERO,
            goal: Vector::ZERO,
            action: &[],
            prev_action: &[],
            joint_vel,
            arm_dof: 7,
            progress,
            curriculum_step: 0,
            penalty_ramp_steps: PENALTY_RAMP_STEPS,
            measured: m,
        }
    }

    #[test]
    fn reach_pinch_reward_has_the_thesis_terms() {
        let input = |m: Measured, progress: Progress, joint_vel: &'static [f32]| {
            reward(
                RewardKind::ReachPinch,
                &reach_inputs(m, progress, joint_vel),
            )
        };
        static ZERO: [f32; 22] = [0.0; 22];
        static VEL: [f32; 22] = {
            let mut v = [0.0; 22];
            v[3] = 2.0;
            v
        };
        let m = Measured {
            reach: [0.2, 0.3, 0.05],
            ..Measured::default()
        };
        // 1 - 0.2 - 0.3 - 3 * 0.05 = 0.35.
        let r = input(m, Progress::default(), &ZERO);
        assert!((r - 0.35).abs() < 1e-6, "{r}");
        let pinched = Progress {
            pinched: true,
            ..Progress::default()
        };
        let r2 = input(m, pinched, &ZERO);
        assert!((r2 - 10.35).abs() < 1e-5, "{r2}");
        // 0.001 * 2^2 off for a joint moving at 2 rad/s.
        let r3 = input(m, Progress::default(), &VEL);
        assert!((r - r3 - 0.004).abs() < 1e-6, "{r3}");
    }

    #[test]
    fn reach_pinch_reward_splits_into_the_arm_terms_and_the_hand_terms() {
        // An arm joint (index 3) at 2 rad/s and a hand joint (index 10) at 1 rad/s.
        let mut vel = [0.0f32; 22];
        vel[3] = 2.0;
        vel[10] = 1.0;
        let pinched = Progress {
            pinched: true,
            ..Progress::default()
        };
        let m = Measured {
            reach: [0.2, 0.3, 0.004],
            ..Measured::default()
        };
        let r = reach_inputs(m, pinched, &vel);
        let Some([arm, hand]) = reward_split(RewardKind::ReachPinch, &r) else {
            panic!("the reach reward splits");
        };
        // Arm: 1 - 0.2 - 0.3 - 0.001 * 4; hand: -3 * 0.004 + 10 - 0.001 * 1.
        assert!((arm - 0.496).abs() < 1e-6, "{arm}");
        assert!((hand - 9.987).abs() < 1e-5, "{hand}");
        assert!((arm + hand - reward(RewardKind::ReachPinch, &r)).abs() < 1e-6);
        for kind in [
            RewardKind::Dense,
            RewardKind::Sparse,
            RewardKind::PoseCloseness,
        ] {
            assert!(reward_split(kind, &r).is_none(), "{kind:?}");
        }
    }
}
