//! The channels a session publishes, through Foxglove's SDK: the same calls
//! feed its MCAP log ([`crate::mcap_log`], every step) and its live view
//! (the binary's WebSocket server, the newest step at a bounded rate). They
//! show the session's robot, one of the joint tables of
//! [`dexbridge_robot::joints`] with its embedded URDF: its links, and its
//! [`RobotTable::action_dim`] joint targets (the first that many of a
//! message's [`crate::shm::Targets`]; 21 on the UR5 + Adapt Hand, 22 on the
//! Franka Panda + Adapt Hand).
//!
//! | topic | schema | content |
//! | --- | --- | --- |
//! | `/tracking/frames` | `dexbridge.TrackingFrame` (JSON) | the Vision Pro JSON frame object ([`crate::tracking::json`]) of each frame a step used: head and the operator hand, `seq` = the source's seq, `timestamp` = capture time; what `--source mcap:` replays |
//! | `/commands` | `dexbridge.Command` (JSON) | the retargeted joint targets, flags by name |
//! | `/sim/state` | `dexbridge.SimState` (JSON) | each simulator step or reset: reward, observation, action, flags by name |
//! | `/tf` | `foxglove.FrameTransforms` | each robot link in its URDF parent link (the root, the table's base link, in `world`), and `world` to `cube` |
//! | `/scene` | `foxglove.SceneUpdate` | the task boxes, the target region and the cube (locked to the `cube` frame) when due; the operator's hand on every step |
//! | `/status` | `dexbridge.Status` | episode, step, safety state and its reason, hand tracking, calibration, success |
//! | `/joints` | `dexbridge.Joints` | commanded, applied and measured joint positions (rad; m for a prismatic finger), in [`RobotTable::action_joints`] order |
//!
//! The `foxglove.*` and `dexbridge.Status`/`Joints` channels are protobuf,
//! with the SDK's schemas; the three raw channels are JSON with the JSON
//! Schemas of [`schemas`], unchanged since the first log format, so every
//! log replays.
//!
//! **Time.** A message's log time is its `published_ns` stamp (the
//! monotonic clock of [`crate::clock`]) shifted by one constant,
//! [`SessionChannels::monotonic_to_unix_ns`], so Foxglove shows wall-clock
//! times and all channels share one time base; timestamps inside messages
//! are the same log time.
//!
//! The operator's hand is drawn as a skeleton in the robot's frame: after
//! calibration its wrist sits on the flange pose its motion commands (the
//! retargeter maps the calibrated wrist onto the table's
//! [`RobotTable::flange`], `tool0` on the UR5, `panda_link8` on the Panda,
//! rotations in the world frame), [`HAND_OFFSET_M`] to the side so both
//! hands show; before calibration it is drawn grey beside the measured
//! flange.

use std::collections::BTreeMap;
use std::sync::Arc;

use dexbridge_robot::joints::RobotTable;
use dexbridge_robot::kinematics::{Chain, RobotModel};
use foxglove::messages::{
    line_primitive, scene_entity_deletion, Color, CubePrimitive, FrameTransform, FrameTransforms,
    LinePrimitive, Point3, Pose, Quaternion, SceneEntity, SceneEntityDeletion, SceneUpdate,
    SpherePrimitive, Timestamp, Vector3,
};
use foxglove::{Channel, ChannelBuilder, Context, PartialMetadata, RawChannel, Schema};
use nalgebra::{Isometry3, Matrix4};
use serde_json::{json, Value};

use crate::shm::payload::{CommandFlags, CommandMsg, FrameMsg, StepFlags, StepKind, StepMsg};
use crate::tracking::{json as frame_json, y_up_to_z_up, Side, TrackingFrame};

/// Topic of the tracking frames.
pub const FRAMES_TOPIC: &str = "/tracking/frames";
/// Topic of the retargeted commands.
pub const COMMANDS_TOPIC: &str = "/commands";
/// Topic of the simulator steps.
pub const SIM_STATE_TOPIC: &str = "/sim/state";
/// Topic of the link transforms.
pub const TF_TOPIC: &str = "/tf";
/// Topic of the scene (boxes, target region, cube, the operator's hand).
pub const SCENE_TOPIC: &str = "/scene";
/// Topic of the session's status.
pub const STATUS_TOPIC: &str = "/status";
/// Topic of the joint positions.
pub const JOINTS_TOPIC: &str = "/joints";
/// Every topic, in the order above.
pub const TOPICS: [&str; 7] = [
    FRAMES_TOPIC,
    COMMANDS_TOPIC,
    SIM_STATE_TOPIC,
    TF_TOPIC,
    SCENE_TOPIC,
    STATUS_TOPIC,
    JOINTS_TOPIC,
];
/// Schema name of the tracking frames.
pub const FRAME_SCHEMA: &str = "dexbridge.TrackingFrame";
/// Schema name of the commands.
pub const COMMAND_SCHEMA: &str = "dexbridge.Command";
/// Schema name of the simulator steps.
pub const SIM_STATE_SCHEMA: &str = "dexbridge.SimState";
/// The root frame of `/tf` and of the static scene entities.
pub const WORLD_FRAME: &str = "world";
/// The frame of the cube in `/tf`.
pub const CUBE_FRAME: &str = "cube";
/// Where the operator's hand is drawn, from the wrist pose it stands for
/// (m, world).
pub const HAND_OFFSET_M: [f64; 3] = [0.0, 0.25, 0.0];

/// The longest stretch of log time between two scene updates (ns).
const SCENE_EVERY_NS: u64 = 1_000_000_000;

/// The joints of each finger chain of a tracked hand, from the wrist (index
/// into the 24 finger joints of [`crate::shm::payload::HandMsg::joints`]).
const FINGER_CHAINS: [&[usize]; 5] = [
    &[0, 1, 2, 3],
    &[4, 5, 6, 7, 8],
    &[9, 10, 11, 12, 13],
    &[14, 15, 16, 17, 18],
    &[19, 20, 21, 22, 23],
];

/// A channel could not be set up.
#[derive(Debug, thiserror::Error)]
#[error("channel {topic}: {message}")]
pub struct ChannelError {
    /// The channel's topic.
    pub topic: &'static str,
    /// What went wrong.
    pub message: String,
}

/// The task's static geometry, for `/scene` (world frame, Z up, metres).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SceneSpec {
    /// The boxes the cube rests on or goes to: (centre, size).
    pub boxes: Vec<([f32; 3], [f32; 3])>,
    /// Edge length of the cube.
    pub cube_size: f32,
    /// Target region on a box top: (x range, y range), if the task has one.
    pub target_region: Option<([f32; 2], [f32; 2])>,
    /// Height of the target region (the box top).
    pub target_z: f32,
}

/// The robot and the cube after a step (the reset's start for a reset), as
/// the simulator's observation and state give them.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotView {
    /// World pose of each link, in [`RobotModel::links`] order.
    pub links: Vec<Isometry3<f64>>,
    /// World pose of the cube.
    pub cube: Isometry3<f64>,
    /// Measured positions of the action joints (rad; m for a prismatic
    /// finger), [`RobotTable::action_joints`] order.
    pub measured: Vec<f32>,
}

/// The live status of the session (`/status`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, foxglove::Encode)]
pub struct Status {
    /// Episode number.
    pub episode: u64,
    /// Step within the episode (0 = the reset).
    pub step: u64,
    /// `following`, `holding` or `recovering`.
    pub safety: String,
    /// Why the robot holds or recovers (empty while following).
    pub reason: String,
    /// `live`, `frozen` or `lost`.
    pub hand: String,
    /// Whether the retargeter was calibrated.
    pub calibrated: bool,
    /// Whether the episode ended with this step.
    pub done: bool,
    /// Whether the task counts as solved.
    pub success: bool,
    /// Simulated time (s).
    pub sim_time_s: f64,
}

/// Commanded, applied and measured joint positions (`/joints`, rad).
#[derive(Debug, Clone, PartialEq, serde::Serialize, foxglove::Encode)]
pub struct Joints {
    /// The retargeted targets of the newest command.
    pub commanded: Vec<f64>,
    /// The targets the simulator applied (after the safety gate).
    pub applied: Vec<f64>,
    /// The positions the simulator measured (empty without an observation).
    pub measured: Vec<f64>,
}

/// The channels of one session on one [`Context`] (one sink: a file or a
/// server), and what was logged on them.
pub struct SessionChannels {
    frames: Arc<RawChannel>,
    commands: Arc<RawChannel>,
    sim_state: Arc<RawChannel>,
    tf: Channel<FrameTransforms>,
    scene: Channel<SceneUpdate>,
    status: Channel<Status>,
    joints: Channel<Joints>,
    model: RobotModel,
    link_names: Vec<String>,
    /// Index of each link's parent link (none for the root).
    parents: Vec<Option<usize>>,
    /// Index of the flange among the links.
    flange: Option<usize>,
    /// The chain to the flange, for the commanded flange pose.
    flange_chain: Option<Chain>,
    spec: SceneSpec,
    side: Side,
    offset_ns: i128,
    last_frame: u64,
    last_command: u64,
    last_scene_ns: Option<u64>,
    hand_shown: bool,
    counts: BTreeMap<&'static str, u64>,
}

/// Unix time minus monotonic time, now (ns).
pub fn unix_minus_monotonic_ns() -> i128 {
    crate::clock::unix_ns() as i128 - crate::clock::now_ns() as i128
}

fn raw(
    ctx: &Arc<Context>,
    topic: &'static str,
    schema: &str,
    data: Value,
) -> Result<Arc<RawChannel>, ChannelError> {
    let text = serde_json::to_vec_pretty(&data).unwrap_or_default();
    ChannelBuilder::new(topic)
        .context(ctx)
        .message_encoding("json")
        .schema(Schema::new(schema, "jsonschema", text))
        .build_raw()
        .map_err(|e| ChannelError {
            topic,
            message: e.to_string(),
        })
}

impl SessionChannels {
    /// The channels on `ctx` for a session of `spec` on `robot` (its
    /// embedded URDF) driven by the operator's `side` hand, log times
    /// shifted by `offset_ns` (see [`unix_minus_monotonic_ns`]).
    pub fn new(
        ctx: &Arc<Context>,
        robot: &'static RobotTable,
        spec: SceneSpec,
        side: Side,
        offset_ns: i128,
    ) -> Result<Self, ChannelError> {
        let model = RobotModel::embedded_robot(robot).map_err(|e| ChannelError {
            topic: TF_TOPIC,
            message: format!("loading the robot model: {e}"),
        })?;
        let link_names: Vec<String> = model.links().iter().map(|l| l.name.clone()).collect();
        let flange = link_names.iter().position(|n| n == robot.flange);
        let flange_chain = model.chain(robot.flange).ok();
        let parents = model
            .links()
            .iter()
            .map(|l| {
                let joint = model.joints().get(l.parent_joint?)?;
                link_names.iter().position(|n| *n == joint.parent)
            })
            .collect();
        Ok(SessionChannels {
            frames: raw(ctx, FRAMES_TOPIC, FRAME_SCHEMA, schemas::tracking_frame())?,
            commands: raw(ctx, COMMANDS_TOPIC, COMMAND_SCHEMA, schemas::command(robot))?,
            sim_state: raw(
                ctx,
                SIM_STATE_TOPIC,
                SIM_STATE_SCHEMA,
                schemas::sim_state(robot),
            )?,
            tf: ChannelBuilder::new(TF_TOPIC).context(ctx).build(),
            scene: ChannelBuilder::new(SCENE_TOPIC).context(ctx).build(),
            status: ChannelBuilder::new(STATUS_TOPIC).context(ctx).build(),
            joints: ChannelBuilder::new(JOINTS_TOPIC).context(ctx).build(),
            model,
            link_names,
            parents,
            flange,
            flange_chain,
            spec,
            side,
            offset_ns,
            last_frame: 0,
            last_command: 0,
            last_scene_ns: None,
            hand_shown: false,
            counts: TOPICS.iter().map(|t| (*t, 0)).collect(),
        })
    }

    /// The robot model the link poses of a [`RobotView`] follow (its
    /// [`RobotModel::table`] is the session's robot).
    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    /// Unix time minus monotonic time, as used for every log time (ns).
    pub fn monotonic_to_unix_ns(&self) -> i128 {
        self.offset_ns
    }

    /// The log time of a monotonic stamp (ns since the Unix epoch).
    pub fn log_time(&self, monotonic_ns: u64) -> u64 {
        (monotonic_ns as i128 + self.offset_ns).clamp(0, u64::MAX as i128) as u64
    }

    /// Messages logged, by topic (every topic, zero or not).
    pub fn counts(&self) -> BTreeMap<String, u64> {
        self.counts
            .iter()
            .map(|(t, n)| (t.to_string(), *n))
            .collect()
    }

    fn count(&mut self, topic: &'static str) {
        *self.counts.entry(topic).or_default() += 1;
    }

    /// Logs step message `s` on every channel: its frame and command when
    /// new (each once, with its own stamp), the step, and, with the
    /// `robot`'s poses, the transforms, the scene and the joints. Returns
    /// the step's log time; the end of a session logs nothing.
    pub fn step(&mut self, s: &StepMsg, robot: Option<&RobotView>) -> u64 {
        let t = self.log_time(s.published_ns);
        if s.kind() == Some(StepKind::End) {
            return t;
        }
        let c = &s.command;
        let robot_table = self.model.table();
        if c.seq != 0 && c.frame.seq > self.last_frame {
            self.last_frame = c.frame.seq;
            let text = frame_json::write_frame(&frame_of(&c.frame, self.side));
            let ft = self.log_time(c.frame.published_ns);
            self.frames
                .log_with_meta(text.as_bytes(), PartialMetadata::with_log_time(ft));
            self.count(FRAMES_TOPIC);
        }
        if c.seq > self.last_command {
            self.last_command = c.seq;
            let ct = self.log_time(c.published_ns);
            self.commands.log_with_meta(
                &to_bytes(&command_json(c, robot_table)),
                PartialMetadata::with_log_time(ct),
            );
            self.count(COMMANDS_TOPIC);
        }
        self.sim_state.log_with_meta(
            &to_bytes(&step_json(s, robot_table)),
            PartialMetadata::with_log_time(t),
        );
        self.count(SIM_STATE_TOPIC);
        let ts = timestamp(t);
        self.status.log_with_time(&status(s), t);
        self.count(STATUS_TOPIC);
        let dim = robot_table.action_dim();
        let rad = |a: &[f32]| a.iter().take(dim).map(|v| f64::from(*v)).collect();
        self.joints.log_with_time(
            &Joints {
                commanded: rad(&c.targets),
                applied: rad(&s.action),
                measured: robot.map(|r| rad(&r.measured)).unwrap_or_default(),
            },
            t,
        );
        self.count(JOINTS_TOPIC);
        let Some(robot) = robot else {
            return t;
        };
        // Each link in its URDF parent (the root in `world`), as
        // robot_state_publisher does, so the URDF layer's tree is the same.
        let edge = |parent: &str, child: &str, p: &Isometry3<f64>| FrameTransform {
            timestamp: Some(ts),
            parent_frame_id: parent.into(),
            child_frame_id: child.into(),
            translation: Some(vector(p)),
            rotation: Some(rotation(p)),
        };
        let mut transforms: Vec<FrameTransform> = Vec::with_capacity(robot.links.len() + 1);
        for (i, (name, pose)) in self.link_names.iter().zip(&robot.links).enumerate() {
            let parent = self.parents.get(i).copied().flatten();
            transforms.push(match parent.and_then(|p| Some((p, robot.links.get(p)?))) {
                Some((p, parent_pose)) => {
                    edge(&self.link_names[p], name, &(parent_pose.inverse() * pose))
                }
                None => edge(WORLD_FRAME, name, pose),
            });
        }
        transforms.push(edge(WORLD_FRAME, CUBE_FRAME, &robot.cube));
        self.tf.log_with_time(&FrameTransforms { transforms }, t);
        self.count(TF_TOPIC);
        let scene_due = match self.last_scene_ns {
            None => true,
            Some(last) => {
                s.kind() == Some(StepKind::Reset) || t.saturating_sub(last) >= SCENE_EVERY_NS
            }
        };
        let mut update = SceneUpdate::default();
        if scene_due {
            self.last_scene_ns = Some(t);
            update.entities = scene_entities(&self.spec, ts);
        }
        match self.hand_entity(ts, s, robot) {
            Some(e) => {
                update.entities.push(e);
                self.hand_shown = true;
            }
            None if self.hand_shown => {
                update.deletions.push(SceneEntityDeletion {
                    timestamp: Some(ts),
                    r#type: scene_entity_deletion::Type::MatchingId as i32,
                    id: HAND_ENTITY.into(),
                });
                self.hand_shown = false;
            }
            None => {}
        }
        if !update.entities.is_empty() || !update.deletions.is_empty() {
            self.scene.log_with_time(&update, t);
            self.count(SCENE_TOPIC);
        }
        t
    }

    /// The operator's hand of step `s` as a skeleton in the robot's frame:
    /// the wrist on the flange pose of the commanded arm joints once
    /// calibrated, else beside the measured flange; none without a hand.
    fn hand_entity(&self, ts: Timestamp, s: &StepMsg, robot: &RobotView) -> Option<SceneEntity> {
        let c = &s.command;
        let h = c.frame.hand.hand()?;
        let flags = c.flags();
        let calibrated = c.seq != 0 && flags.contains(CommandFlags::CALIBRATED);
        let wrist_at = if calibrated {
            let q: Vec<f64> = c
                .targets
                .iter()
                .take(self.model.action_dim())
                .map(|v| f64::from(*v))
                .collect();
            self.flange_chain
                .as_ref()?
                .pose(&self.model.full_positions(&q).ok()?)
                .ok()?
        } else {
            *robot.links.get(self.flange?)?
        };
        let colour = if !calibrated {
            color(0.6, 0.6, 0.6, 0.8)
        } else if flags.hand_live() {
            color(0.2, 0.6, 1.0, 1.0)
        } else {
            color(1.0, 0.6, 0.1, 1.0)
        };
        let z_up = y_up_to_z_up();
        let wrist = z_up * h.wrist;
        let origin = wrist_at.translation.vector
            + nalgebra::Vector3::new(HAND_OFFSET_M[0], HAND_OFFSET_M[1], HAND_OFFSET_M[2]);
        let at = |m: &Matrix4<f32>| {
            let p = wrist * m;
            let d = p.column(3).xyz() - wrist.column(3).xyz();
            Point3 {
                x: origin.x + f64::from(d.x),
                y: origin.y + f64::from(d.y),
                z: origin.z + f64::from(d.z),
            }
        };
        let wrist_point = at(&Matrix4::identity());
        let joints: Vec<Point3> = h.joints[1..].iter().map(at).collect();
        let mut bones = Vec::new();
        for chain in FINGER_CHAINS {
            let mut prev = wrist_point;
            for &j in chain {
                let p = *joints.get(j)?;
                bones.push(prev);
                bones.push(p);
                prev = p;
            }
        }
        let dot = |p: &Point3| SpherePrimitive {
            pose: Some(Pose {
                position: Some(Vector3 {
                    x: p.x,
                    y: p.y,
                    z: p.z,
                }),
                orientation: Some(identity()),
            }),
            size: Some(Vector3 {
                x: 0.012,
                y: 0.012,
                z: 0.012,
            }),
            color: Some(colour),
        };
        Some(SceneEntity {
            timestamp: Some(ts),
            frame_id: WORLD_FRAME.into(),
            id: HAND_ENTITY.into(),
            spheres: std::iter::once(&wrist_point)
                .chain(&joints)
                .map(dot)
                .collect(),
            lines: vec![LinePrimitive {
                r#type: line_primitive::Type::LineList as i32,
                pose: None,
                thickness: 0.004,
                scale_invariant: false,
                points: bones,
                color: Some(colour),
                colors: Vec::new(),
                indices: Vec::new(),
            }],
            ..Default::default()
        })
    }
}

/// The scene entity of the operator's hand.
pub const HAND_ENTITY: &str = "operator_hand";

/// Why the safety gate held or recovered on step `s` (empty while following).
pub fn safety_reason(s: &StepMsg) -> &'static str {
    let flags = s.flags();
    let c = &s.command;
    let cflags = c.flags();
    if flags.contains(StepFlags::HOLD) {
        if flags.contains(StepFlags::PAUSED) {
            "paused by the operator"
        } else if c.seq == 0 || c.episode != s.episode {
            "waiting for this episode's first command"
        } else if cflags.contains(CommandFlags::HAND_LOST) {
            "hand not tracked"
        } else if cflags.contains(CommandFlags::HAND_STALE) {
            "hand frozen"
        } else {
            "tracking late"
        }
    } else if flags.contains(StepFlags::RECOVERING) {
        "tracking back: moving to it at the recovery rate"
    } else {
        ""
    }
}

/// The `/status` of step message `s`.
pub fn status(s: &StepMsg) -> Status {
    let flags = s.flags();
    let cflags = s.command.flags();
    let hand = if s.command.seq == 0 || cflags.contains(CommandFlags::HAND_LOST) {
        "lost"
    } else if cflags.hand_live() {
        "live"
    } else {
        "frozen"
    };
    Status {
        episode: s.episode,
        step: s.step,
        safety: if flags.contains(StepFlags::HOLD) {
            "holding"
        } else if flags.contains(StepFlags::RECOVERING) {
            "recovering"
        } else {
            "following"
        }
        .into(),
        reason: safety_reason(s).into(),
        hand: hand.into(),
        calibrated: cflags.contains(CommandFlags::CALIBRATED),
        done: flags.contains(StepFlags::DONE),
        success: flags.contains(StepFlags::SUCCESS),
        sim_time_s: s.sim_time_s,
    }
}

/// The boxes, the target region (translucent) and the cube (locked to the
/// `cube` frame of `/tf`).
fn scene_entities(spec: &SceneSpec, ts: Timestamp) -> Vec<SceneEntity> {
    let entity = |id: String, frame: &str, locked: bool, cube: CubePrimitive| SceneEntity {
        timestamp: Some(ts),
        frame_id: frame.into(),
        id,
        frame_locked: locked,
        cubes: vec![cube],
        ..Default::default()
    };
    let mut out: Vec<SceneEntity> = spec
        .boxes
        .iter()
        .enumerate()
        .map(|(i, (c, size))| {
            entity(
                format!("box{i}"),
                WORLD_FRAME,
                false,
                box_at(
                    c.map(f64::from),
                    size.map(f64::from),
                    color(0.55, 0.42, 0.3, 1.0),
                ),
            )
        })
        .collect();
    if let Some(([x0, x1], [y0, y1])) = spec.target_region {
        let thick = 0.002;
        let centre = [
            f64::from(x0 + x1) / 2.0,
            f64::from(y0 + y1) / 2.0,
            f64::from(spec.target_z) + thick / 2.0,
        ];
        let size = [
            f64::from((x1 - x0).abs()),
            f64::from((y1 - y0).abs()),
            thick,
        ];
        out.push(entity(
            "target".into(),
            WORLD_FRAME,
            false,
            box_at(centre, size, color(0.1, 0.8, 0.2, 0.35)),
        ));
    }
    let s = f64::from(spec.cube_size);
    out.push(entity(
        "cube".into(),
        CUBE_FRAME,
        true,
        box_at([0.0; 3], [s, s, s], color(0.85, 0.15, 0.15, 1.0)),
    ));
    out
}

fn timestamp(ns: u64) -> Timestamp {
    let sec = u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX);
    Timestamp::new(sec, (ns % 1_000_000_000) as u32)
}

fn box_at(centre: [f64; 3], size: [f64; 3], color: Color) -> CubePrimitive {
    CubePrimitive {
        pose: Some(Pose {
            position: Some(Vector3 {
                x: centre[0],
                y: centre[1],
                z: centre[2],
            }),
            orientation: Some(identity()),
        }),
        size: Some(Vector3 {
            x: size[0],
            y: size[1],
            z: size[2],
        }),
        color: Some(color),
    }
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

fn identity() -> Quaternion {
    Quaternion {
        x: 0.0,
        y: 0.0,
        z: 0.0,
        w: 1.0,
    }
}

fn vector(p: &Isometry3<f64>) -> Vector3 {
    let t = p.translation.vector;
    Vector3 {
        x: t.x,
        y: t.y,
        z: t.z,
    }
}

fn rotation(p: &Isometry3<f64>) -> Quaternion {
    let q = p.rotation;
    Quaternion {
        x: q.i,
        y: q.j,
        z: q.k,
        w: q.w,
    }
}

fn to_bytes(v: &Value) -> Vec<u8> {
    serde_json::to_vec(v).unwrap_or_else(|_| b"{}".to_vec())
}

/// The tracking frame a [`FrameMsg`] carries: its head and its hand on
/// `side`, with the source's seq and capture time.
pub fn frame_of(f: &FrameMsg, side: Side) -> TrackingFrame {
    let mut frame = TrackingFrame::empty(f.source_seq, f.capture_time_s);
    frame.head = Matrix4::from_column_slice(&f.head);
    *frame.hand_mut(side) = f.hand.hand();
    frame
}

/// A step kind's name, or `kind_N` for an unknown wire value `N`.
fn step_kind(s: &StepMsg) -> String {
    match s.kind() {
        Some(k) => k.name().into(),
        None => format!("kind_{}", s.kind),
    }
}

/// The first `n` of `v` (all of them when `v` is shorter).
fn first(v: &[f32], n: usize) -> Vec<f32> {
    v.iter().take(n).copied().collect()
}

/// The `dexbridge.Command` JSON of a command to `robot`.
pub fn command_json(c: &CommandMsg, robot: &RobotTable) -> Value {
    json!({
        "seq": c.seq,
        "episode": c.episode,
        "published_ns": c.published_ns,
        "flags": c.flags().names(),
        "flag_bits": c.flags,
        "targets": first(&c.targets, robot.action_dim()),
        "frame_seq": c.frame.seq,
        "source_seq": c.frame.source_seq,
        "capture_time_s": c.frame.capture_time_s,
    })
}

/// The `dexbridge.SimState` JSON of a step message of `robot`.
pub fn step_json(s: &StepMsg, robot: &RobotTable) -> Value {
    json!({
        "seq": s.seq,
        "episode": s.episode,
        "episode_seed": s.episode_seed,
        "step": s.step,
        "kind": step_kind(s),
        "flags": s.flags().names(),
        "flag_bits": s.flags,
        "sim_time_s": s.sim_time_s,
        "reward": s.reward,
        "cube_height": s.cube_height,
        "deadline_ns": s.deadline_ns,
        "applied_ns": s.applied_ns,
        "published_ns": s.published_ns,
        "obs": s.obs(),
        "next_obs": s.next_obs(),
        "state": s.state(),
        "action": first(&s.action, robot.action_dim()),
        "command_seq": s.command.seq,
    })
}

/// The JSON Schemas of the raw channels.
pub mod schemas {
    use super::*;
    use crate::tracking::frame::{FOREARM_JOINT_NAMES, JOINT_NAMES};

    fn number() -> Value {
        json!({"type": "number"})
    }

    fn numbers(n: Option<usize>, what: &str) -> Value {
        let mut v =
            json!({"type": "array", "items": {"type": ["number", "null"]}, "description": what});
        if let Some(n) = n {
            v["minItems"] = json!(n);
            v["maxItems"] = json!(n);
        }
        v
    }

    fn flags<F>(table: &[(F, &str)]) -> Value {
        let names: Vec<&str> = table.iter().map(|(_, n)| *n).collect();
        json!({"type": "array", "items": {"type": "string"},
               "description": format!("names of the set flags: {}", names.join(", "))})
    }

    /// `dexbridge.TrackingFrame`: the Vision Pro JSON frame object.
    pub fn tracking_frame() -> Value {
        let joints: Vec<&str> = JOINT_NAMES
            .iter()
            .chain(FOREARM_JOINT_NAMES.iter())
            .copied()
            .collect();
        let matrix = numbers(Some(16), "4x4 pose, column-major, metres");
        let hand = json!({
            "type": ["object", "null"],
            "description": "joint name to pose; `wrist` is the world wrist pose, the others are wrist-local; null when not tracked",
            "propertyNames": {"enum": joints},
            "additionalProperties": matrix,
            "required": JOINT_NAMES,
        });
        json!({
            "title": FRAME_SCHEMA,
            "description": "One Vision Pro tracking frame (native Y-up world)",
            "type": "object",
            "properties": {
                "timestamp": {"type": "number", "description": "capture time on the source's clock (s)"},
                "seq": {"type": "integer", "minimum": 0, "description": "sequence number at the source"},
                "headMatrix": matrix,
                "leftHand": hand,
                "rightHand": hand,
            },
            "required": ["timestamp", "headMatrix"],
        })
    }

    /// `dexbridge.Command`: retargeted joint targets of `robot`.
    pub fn command(robot: &RobotTable) -> Value {
        let joints: Vec<&str> = robot.action_joints().collect();
        json!({
            "title": COMMAND_SCHEMA,
            "description": "Joint targets retargeted from one tracking frame",
            "type": "object",
            "properties": {
                "seq": {"type": "integer"},
                "episode": {"type": "integer"},
                "published_ns": {"type": "integer", "description": "monotonic stamp (ns)"},
                "flags": flags(CommandFlags::NAMES),
                "flag_bits": {"type": "integer"},
                "targets": numbers(Some(robot.action_dim()), &format!("joint targets (rad): {}", joints.join(", "))),
                "frame_seq": {"type": "integer"},
                "source_seq": {"type": "integer"},
                "capture_time_s": number(),
            },
            "required": ["seq", "episode", "flags", "targets"],
        })
    }

    /// `dexbridge.SimState`: one simulator step or reset of `robot`.
    pub fn sim_state(robot: &RobotTable) -> Value {
        json!({
            "title": SIM_STATE_SCHEMA,
            "description": "One simulator step (or an episode reset)",
            "type": "object",
            "properties": {
                "seq": {"type": "integer"},
                "episode": {"type": "integer"},
                "episode_seed": {"type": "integer"},
                "step": {"type": "integer"},
                "kind": {"type": "string", "enum": StepKind::ALL.map(StepKind::name)},
                "flags": flags(StepFlags::NAMES),
                "flag_bits": {"type": "integer"},
                "sim_time_s": number(),
                "reward": number(),
                "cube_height": number(),
                "deadline_ns": {"type": "integer"},
                "applied_ns": {"type": "integer"},
                "published_ns": {"type": "integer"},
                "obs": numbers(None, "observation the step started from"),
                "next_obs": numbers(None, "observation after the step"),
                "state": numbers(None, "simulator state the step started from"),
                "action": numbers(Some(robot.action_dim()), "joint targets applied"),
                "command_seq": {"type": "integer"},
            },
            "required": ["seq", "episode", "step", "kind", "flags", "reward", "obs", "action"],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(flags: StepFlags, cflags: CommandFlags, seq: u64) -> StepMsg {
        let mut s = StepMsg::EMPTY;
        s.flags = flags.bits();
        s.command.seq = seq;
        s.command.flags = cflags.bits();
        s
    }

    #[test]
    fn the_safety_reason_names_why_the_robot_holds() {
        let live = CommandFlags::CALIBRATED;
        assert_eq!(safety_reason(&step(StepFlags::EMPTY, live, 3)), "");
        assert_eq!(
            safety_reason(&step(StepFlags::HOLD | StepFlags::PAUSED, live, 3)),
            "paused by the operator"
        );
        assert_eq!(
            safety_reason(&step(StepFlags::HOLD, live, 0)),
            "waiting for this episode's first command"
        );
        assert_eq!(
            safety_reason(&step(StepFlags::HOLD, live | CommandFlags::HAND_LOST, 3)),
            "hand not tracked"
        );
        assert_eq!(
            safety_reason(&step(StepFlags::HOLD, live | CommandFlags::HAND_STALE, 3)),
            "hand frozen"
        );
        assert_eq!(
            safety_reason(&step(StepFlags::HOLD, live, 3)),
            "tracking late"
        );
        assert!(safety_reason(&step(StepFlags::RECOVERING, live, 3)).starts_with("tracking back"));
        let st = status(&step(StepFlags::HOLD, live | CommandFlags::HAND_STALE, 3));
        assert_eq!(
            (st.safety.as_str(), st.hand.as_str()),
            ("holding", "frozen")
        );
    }
}
