//! The tasks: lift and pick-and-place (scene geometry, cube randomisation)
//! and the hand-configuration task of the thesis' Wd-GAIL (section 4.4.1),
//! with their success definitions and reward functions.
//!
//! World frame = UR5 `base_link`, z up. Geometry follows DESIGN.md and the
//! thesis (sections 3.2.2, 3.3.4, 4.4.1, 4.4.2).

use std::ops::Range;

use dexbridge_robot::joints::{ACTION_DIM, ARM_DOF, HAND_DOF};
use rand::Rng;
use rapier3d::math::Vector;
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
}

impl TaskKind {
    /// The task's name on the command line and in datasets.
    pub fn name(self) -> &'static str {
        match self {
            TaskKind::Lift => "lift",
            TaskKind::PickPlace => "pick-place",
            TaskKind::HandPose => "hand-pose",
        }
    }

    /// The reward the thesis used for this task (hand-pose: the joint-space
    /// closeness, the thesis trained it from demos alone).
    pub fn default_reward(self) -> RewardKind {
        match self {
            TaskKind::Lift => RewardKind::Dense,
            TaskKind::PickPlace => RewardKind::DistanceThenSuccess,
            TaskKind::HandPose => RewardKind::PoseCloseness,
        }
    }

    /// Whether the scene has the cube and its boxes (not hand-pose).
    pub fn has_object(self) -> bool {
        !matches!(self, TaskKind::HandPose)
    }

    /// The entries of the 21-value action this task commands: all of them,
    /// or hand-pose's 15 hand and wrist joints (the arm holds its home pose
    /// whatever the action says).
    pub fn commanded(self) -> Range<usize> {
        match self {
            TaskKind::Lift | TaskKind::PickPlace => 0..ACTION_DIM,
            TaskKind::HandPose => ARM_DOF..ACTION_DIM,
        }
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
    pub home: [f32; ACTION_DIM],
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
        let mut spec = match kind {
            TaskKind::Lift => TaskSpec {
                kind,
                boxes: vec![[0.6, 0.0, 0.125]],
                spawn_half_range: 0.06,
                max_steps: 400,
                reward: kind.default_reward(),
                lift_height: 0.04,
                hold_steps: 50,
                target_xy: [[0.0; 2]; 2],
                home: [0.0; ACTION_DIM],
                max_joint_speed: MAX_JOINT_SPEED,
                pose_target: HAND_POSE_TARGET,
                pose_tolerance: default_pose_tolerance(),
                start_jitter: 0.0,
            },
            TaskKind::PickPlace => TaskSpec {
                kind,
                boxes: vec![[0.65, 0.2, 0.125], [0.65, -0.2, 0.125]],
                spawn_half_range: 0.03,
                max_steps: 700,
                reward: kind.default_reward(),
                lift_height: 0.04,
                hold_steps: 10,
                target_xy: [[0.525, 0.775], [-0.325, -0.075]],
                home: [0.0; ACTION_DIM],
                max_joint_speed: MAX_JOINT_SPEED,
                pose_target: HAND_POSE_TARGET,
                pose_tolerance: default_pose_tolerance(),
                start_jitter: 0.0,
            },
            // 2 s (the thesis' horizon); success = in the pose for its last 0.5 s.
            TaskKind::HandPose => TaskSpec {
                kind,
                boxes: vec![],
                spawn_half_range: 0.0,
                max_steps: 200,
                reward: kind.default_reward(),
                lift_height: 0.0,
                hold_steps: 50,
                target_xy: [[0.0; 2]; 2],
                home: [0.0; ACTION_DIM],
                max_joint_speed: MAX_JOINT_SPEED,
                pose_target: HAND_POSE_TARGET,
                pose_tolerance: default_pose_tolerance(),
                start_jitter: 0.1,
            },
        };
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
            spec.home = home;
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
            TaskKind::HandPose => cube_start,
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
    /// Hand-pose: every hand joint is within the tolerance of the target now.
    pub in_pose: bool,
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

    /// Updates with the state after a step: the cube's centre and speed
    /// (cube tasks) or the hand's [`TaskSpec::pose_error`] (hand-pose).
    pub fn update(
        &mut self,
        spec: &TaskSpec,
        cube: Vector,
        cube_speed: f32,
        pose_error: f32,
    ) -> Progress {
        let p = &mut self.progress;
        self.steps += 1;
        if spec.kind == TaskKind::HandPose {
            // Reach and hold: judged on the episode's last step.
            p.in_pose = pose_error <= spec.pose_tolerance;
            self.streak = if p.in_pose { self.streak + 1 } else { 0 };
            p.success = self.steps >= spec.max_steps && self.streak >= self.hold_steps;
            return *p;
        }
        p.lifted = cube.z > self.rest_height + self.lift_height;
        p.ever_lifted |= p.lifted;
        p.fell = cube.z < self.rest_height - CUBE_SIDE;
        match spec.kind {
            TaskKind::Lift => {
                self.streak = if p.lifted { self.streak + 1 } else { 0 };
                p.dropped = p.ever_lifted && !p.lifted;
                p.success = self.streak >= self.hold_steps;
            }
            TaskKind::PickPlace => {
                let inside = spec.in_target_area(cube);
                p.reached_target |= inside && p.lifted;
                let resting = (cube.z - self.rest_height).abs() < 0.01 && cube_speed < 0.05;
                // Dropped in transport: back at rest height outside the target.
                p.dropped = p.ever_lifted && !p.lifted && !inside;
                self.streak = if inside && resting {
                    self.streak + 1
                } else {
                    0
                };
                p.success = self.streak >= self.hold_steps;
            }
            TaskKind::HandPose => {}
        }
        *p
    }
}

/// Inputs of a reward evaluation.
#[derive(Debug, Clone, Copy)]
pub struct RewardInputs<'a> {
    /// Grasp centre of the hand (between thumb and fingers), world frame.
    pub grasp_point: Vector,
    /// Cube centre.
    pub cube: Vector,
    /// Goal of the cube (see [`TaskSpec::goal`]).
    pub goal: Vector,
    /// This and the previous action (raw joint targets).
    pub action: &'a [f32],
    /// Previous action.
    pub prev_action: &'a [f32],
    /// Joint velocities of the 21 action joints.
    pub joint_vel: &'a [f32],
    /// Success tracking after the step.
    pub progress: Progress,
    /// Environment steps taken since the environment was made (curriculum clock).
    pub curriculum_step: u64,
    /// Hand-pose: the hand's [`TaskSpec::pose_error`] after the step (rad).
    pub pose_error: f32,
}

/// Curriculum of the penalty weights: 1e-4 rising linearly to 1e-1 over 10,000 steps.
pub fn penalty_weight(step: u64) -> f32 {
    const W0: f32 = 1e-4;
    const W1: f32 = 1e-1;
    const T: f32 = 10_000.0;
    W0 + (step as f32 / T).min(1.0) * (W1 - W0)
}

fn closeness(d: f32, sigma: f32) -> f32 {
    1.0 - (d / sigma).tanh()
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
            let w = penalty_weight(r.curriculum_step);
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
                closeness(r.pose_error, 0.2)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn penalty_curriculum_runs_from_1e4_to_1e1() {
        assert!((penalty_weight(0) - 1e-4).abs() < 1e-9);
        assert!((penalty_weight(10_000) - 1e-1).abs() < 1e-7);
        assert!((penalty_weight(1_000_000) - 1e-1).abs() < 1e-7);
        assert!(penalty_weight(5_000) > penalty_weight(4_000));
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
            progress,
            curriculum_step: 0,
            pose_error: 0.0,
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
            let p = t.update(&spec, up, 0.0, 0.0);
            assert_eq!(p.success, i + 1 == spec.hold_steps, "step {i}");
        }
    }

    #[test]
    fn pick_place_needs_the_cube_resting_in_the_target() {
        let spec = TaskSpec::new(TaskKind::PickPlace);
        let mut t = SuccessTracker::new(&spec);
        let held = Vector::new(0.65, -0.2, spec.rest_height() + 0.1);
        for _ in 0..20 {
            assert!(!t.update(&spec, held, 0.0, 0.0).success);
        }
        let placed = Vector::new(0.65, -0.2, spec.rest_height());
        let mut ok = false;
        for _ in 0..spec.hold_steps {
            ok = t.update(&spec, placed, 0.0, 0.0).success;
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
            let p = t.update(&spec, Vector::ZERO, 0.0, near);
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
            assert!(!t.update(&spec, Vector::ZERO, 0.0, e).success, "step {i}");
        }
        // The home arm is lift's, the hand open.
        assert_eq!(
            spec.home[..ARM_DOF],
            TaskSpec::new(TaskKind::Lift).home[..ARM_DOF]
        );
    }
}
