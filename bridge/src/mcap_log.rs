//! MCAP session logs that Foxglove opens in 3D, and that `--source mcap:PATH`
//! replays ([`crate::source::mcap`]).
//!
//! Channels (message encoding `json`, schema encoding `jsonschema`):
//!
//! | topic | schema | content |
//! | --- | --- | --- |
//! | `/tracking/frames` | `dexbridge.TrackingFrame` | the Vision Pro JSON frame object ([`crate::tracking::json`]) of each validated frame: head and the operator hand, `seq` = the source's seq, `timestamp` = capture time |
//! | `/commands` | `dexbridge.Command` | the retargeted joint targets, flags by name |
//! | `/sim/state` | `dexbridge.SimState` | each simulator step or reset: reward, observation, action, flags by name |
//! | `/tf` | `foxglove.FrameTransforms` | `world` to each robot link given, and `world` to `cube` |
//! | `/scene` | `foxglove.SceneUpdate` | the task boxes, the target region (translucent) and the cube (locked to the `cube` frame) |
//!
//! **Time.** Every message's log time and publish time is its
//! `published_ns` stamp (the monotonic clock of [`crate::clock`]) shifted by
//! one constant, `monotonic_to_unix_ns` = Unix time minus monotonic time
//! measured once in [`McapLog::create`], so Foxglove shows wall-clock times
//! and all channels share one time base. The constant is stored in the
//! `dexbridge.session` metadata record; subtract it to get the monotonic
//! stamps back. Foxglove timestamps inside messages (`/tf`, `/scene`) use
//! the same log time.
//!
//! **Crash safety.** The log is written to `PATH.partial` and renamed to
//! `PATH` by [`McapLog::finish`]; an existing `PATH` (or `PATH.partial`) is
//! never overwritten. The writer closes its chunk at least once a second of
//! log time, so a killed session leaves a `.partial` whose data up to the
//! last second is readable (it has no summary section; the replay source
//! reads the readable prefix).
//!
//! The scene is republished on the first step, on every episode reset and
//! at least once a second, so seeking in Foxglove always finds it.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix4};
use serde_json::{json, Value};

use crate::clock::now_ns;
use crate::shm::payload::{CommandFlags, CommandMsg, FrameMsg, StepFlags, StepKind, StepMsg};
use crate::tracking::frame::{FOREARM_JOINT_NAMES, JOINT_NAMES};
use crate::tracking::{json as frame_json, Side, TrackingFrame};
use dexbridge_robot::joints::{action_joints, ACTION_DIM};

/// Topic of the tracking frames.
pub const FRAMES_TOPIC: &str = "/tracking/frames";
/// Topic of the retargeted commands.
pub const COMMANDS_TOPIC: &str = "/commands";
/// Topic of the simulator steps.
pub const SIM_STATE_TOPIC: &str = "/sim/state";
/// Topic of the link transforms.
pub const TF_TOPIC: &str = "/tf";
/// Topic of the scene (boxes, target region, cube).
pub const SCENE_TOPIC: &str = "/scene";
/// Schema name of the tracking frames.
pub const FRAME_SCHEMA: &str = "dexbridge.TrackingFrame";
/// Schema name of the commands.
pub const COMMAND_SCHEMA: &str = "dexbridge.Command";
/// Schema name of the simulator steps.
pub const SIM_STATE_SCHEMA: &str = "dexbridge.SimState";
/// Name of the metadata record describing the session.
pub const SESSION_METADATA: &str = "dexbridge.session";
/// The root frame of `/tf` and of the static scene entities.
pub const WORLD_FRAME: &str = "world";
/// The frame of the cube in `/tf`.
pub const CUBE_FRAME: &str = "cube";

/// The longest stretch of log time kept in an open chunk (ns): what a
/// killed session can lose.
const FLUSH_EVERY_NS: u64 = 1_000_000_000;
/// The longest stretch of log time between two scene updates (ns).
const SCENE_EVERY_NS: u64 = 1_000_000_000;

/// Errors of the log writer; each renders as one line.
#[derive(Debug, thiserror::Error)]
pub enum McapLogError {
    /// The destination already exists.
    #[error("{0}: already exists; refusing to overwrite it")]
    Exists(String),
    /// A partial log of an earlier session is in the way.
    #[error("{0}: a partial log of an earlier session is there (replay it with --source mcap:, or remove it)")]
    PartialExists(String),
    /// A file operation failed.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// The MCAP writer failed.
    #[error("{path}: writing MCAP: {message}")]
    Mcap {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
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

/// Messages written, by topic.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct McapSummary {
    /// The finished log.
    pub path: PathBuf,
    /// Message count per topic (every topic of the log, zero or not).
    pub messages: BTreeMap<String, u64>,
    /// Size of the file (bytes).
    pub bytes: u64,
}

impl McapSummary {
    /// Messages written on `topic`.
    pub fn count(&self, topic: &str) -> u64 {
        self.messages.get(topic).copied().unwrap_or(0)
    }
}

struct Channel {
    topic: &'static str,
    id: u16,
    sequence: u32,
}

/// An MCAP session log being written.
pub struct McapLog {
    path: PathBuf,
    partial: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    scene: SceneSpec,
    side: Side,
    offset_ns: i128,
    frames: Channel,
    commands: Channel,
    sim_state: Channel,
    tf: Channel,
    scene_ch: Channel,
    last_flush_ns: Option<u64>,
    last_scene_ns: Option<u64>,
}

/// `PATH.partial`.
pub fn partial_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".partial");
    PathBuf::from(s)
}

fn unix_minus_monotonic_ns() -> i128 {
    let unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i128)
        .unwrap_or(0);
    unix - now_ns() as i128
}

fn stamp(ns: u64) -> Value {
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

impl McapLog {
    /// Starts a log at `path` (written to `PATH.partial` until
    /// [`McapLog::finish`]) for the operator's `side` hand. Refuses when
    /// `PATH` or `PATH.partial` exists.
    pub fn create(path: &Path, scene: SceneSpec, side: Side) -> Result<Self, McapLogError> {
        let shown = path.display().to_string();
        if path.exists() {
            return Err(McapLogError::Exists(shown));
        }
        let partial = partial_path(path);
        let file = match OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&partial)
        {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                return Err(McapLogError::PartialExists(partial.display().to_string()))
            }
            Err(e) => {
                return Err(McapLogError::Io {
                    path: partial.display().to_string(),
                    message: e.to_string(),
                })
            }
        };
        let merr = |e: mcap::McapError| McapLogError::Mcap {
            path: partial.display().to_string(),
            message: e.to_string(),
        };
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_threads(1)
            .profile("")
            .create(BufWriter::new(file))
            .map_err(merr)?;
        let offset_ns = unix_minus_monotonic_ns();
        let mut metadata = BTreeMap::new();
        metadata.insert("monotonic_to_unix_ns".to_string(), offset_ns.to_string());
        metadata.insert("side".to_string(), side.to_string());
        metadata.insert(
            "scene".to_string(),
            serde_json::to_string(&scene).unwrap_or_default(),
        );
        metadata.insert("version".to_string(), env!("CARGO_PKG_VERSION").to_string());
        writer
            .write_metadata(&mcap::records::Metadata {
                name: SESSION_METADATA.to_string(),
                metadata,
            })
            .map_err(merr)?;
        let mut channel = |topic: &'static str, schema: &str, data: Value| {
            let text = serde_json::to_vec_pretty(&data).unwrap_or_default();
            let sid = writer.add_schema(schema, "jsonschema", &text)?;
            let id = writer.add_channel(sid, topic, "json", &BTreeMap::new())?;
            Ok::<_, mcap::McapError>(Channel {
                topic,
                id,
                sequence: 0,
            })
        };
        let frames =
            channel(FRAMES_TOPIC, FRAME_SCHEMA, schemas::tracking_frame()).map_err(merr)?;
        let commands = channel(COMMANDS_TOPIC, COMMAND_SCHEMA, schemas::command()).map_err(merr)?;
        let sim_state =
            channel(SIM_STATE_TOPIC, SIM_STATE_SCHEMA, schemas::sim_state()).map_err(merr)?;
        let tf = channel(
            TF_TOPIC,
            "foxglove.FrameTransforms",
            schemas::frame_transforms(),
        )
        .map_err(merr)?;
        let scene_ch =
            channel(SCENE_TOPIC, "foxglove.SceneUpdate", schemas::scene_update()).map_err(merr)?;
        Ok(McapLog {
            path: path.to_path_buf(),
            partial,
            writer,
            scene,
            side,
            offset_ns,
            frames,
            commands,
            sim_state,
            tf,
            scene_ch,
            last_flush_ns: None,
            last_scene_ns: None,
        })
    }

    /// The log time of a monotonic stamp.
    pub fn log_time(&self, monotonic_ns: u64) -> u64 {
        (monotonic_ns as i128 + self.offset_ns).clamp(0, u64::MAX as i128) as u64
    }

    /// Unix time minus monotonic time, as used for every log time.
    pub fn monotonic_to_unix_ns(&self) -> i128 {
        self.offset_ns
    }

    fn merr(&self) -> impl FnOnce(mcap::McapError) -> McapLogError + '_ {
        move |e| McapLogError::Mcap {
            path: self.partial.display().to_string(),
            message: match std::error::Error::source(&e) {
                // Say why a write failed (a full disk), not only that it did.
                Some(cause) => format!("{e}: {cause}"),
                None => e.to_string(),
            },
        }
    }

    fn write(&mut self, which: Which, time: u64, data: &[u8]) -> Result<(), McapLogError> {
        let ch = match which {
            Which::Frames => &mut self.frames,
            Which::Commands => &mut self.commands,
            Which::SimState => &mut self.sim_state,
            Which::Tf => &mut self.tf,
            Which::Scene => &mut self.scene_ch,
        };
        ch.sequence = ch.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id: ch.id,
            sequence: ch.sequence,
            log_time: time,
            publish_time: time,
        };
        let result = self.writer.write_to_known_channel(&header, data);
        result.map_err(self.merr())?;
        let due = match self.last_flush_ns {
            None => {
                self.last_flush_ns = Some(time);
                false
            }
            Some(t) => time.saturating_sub(t) >= FLUSH_EVERY_NS,
        };
        if due {
            self.last_flush_ns = Some(time);
            let result = self.writer.flush();
            result.map_err(self.merr())?;
        }
        Ok(())
    }

    /// Logs a validated tracking frame on `/tracking/frames`.
    pub fn frame(&mut self, f: &FrameMsg) -> Result<(), McapLogError> {
        let text = frame_json::write_frame(&frame_of(f, self.side));
        let t = self.log_time(f.published_ns);
        self.write(Which::Frames, t, text.as_bytes())
    }

    /// Logs a retargeted command on `/commands`.
    pub fn command(&mut self, c: &CommandMsg) -> Result<(), McapLogError> {
        let v = command_value(c);
        let t = self.log_time(c.published_ns);
        self.write(Which::Commands, t, &to_bytes(&v))
    }

    /// Logs a simulator step on `/sim/state`, the world poses of `links` and
    /// the cube on `/tf`, and the scene on `/scene` when it is due.
    pub fn step(
        &mut self,
        s: &StepMsg,
        links: &[(&str, Isometry3<f64>)],
        cube: Isometry3<f64>,
    ) -> Result<(), McapLogError> {
        let t = self.log_time(s.published_ns);
        self.write(Which::SimState, t, &to_bytes(&step_value(s)))?;
        let ts = stamp(t);
        let transforms: Vec<Value> = links
            .iter()
            .map(|(name, pose)| transform(&ts, name, pose))
            .chain(std::iter::once(transform(&ts, CUBE_FRAME, &cube)))
            .collect();
        self.write(
            Which::Tf,
            t,
            &to_bytes(&json!({ "transforms": transforms })),
        )?;
        let scene_due = match self.last_scene_ns {
            None => true,
            Some(last) => {
                s.kind() == Some(StepKind::Reset) || t.saturating_sub(last) >= SCENE_EVERY_NS
            }
        };
        if scene_due {
            self.last_scene_ns = Some(t);
            let v = scene_value(&self.scene, &ts);
            self.write(Which::Scene, t, &to_bytes(&v))?;
        }
        Ok(())
    }

    /// Writes the summary, closes and fsyncs the file and renames it from
    /// `PATH.partial` to `PATH` (refusing if `PATH` appeared meanwhile),
    /// then fsyncs the folder so the rename survives a power cut.
    pub fn finish(mut self) -> Result<McapSummary, McapLogError> {
        let result = self.writer.finish();
        result.map_err(self.merr())?;
        let messages = [
            &self.frames,
            &self.commands,
            &self.sim_state,
            &self.tf,
            &self.scene_ch,
        ]
        .iter()
        .map(|c| (c.topic.to_string(), c.sequence as u64))
        .collect();
        let McapLog {
            path,
            partial,
            writer,
            ..
        } = self;
        let ioerr = |p: &Path| {
            let p = p.display().to_string();
            move |e: std::io::Error| McapLogError::Io {
                path: p,
                message: e.to_string(),
            }
        };
        let file = writer
            .into_inner()
            .into_inner()
            .map_err(|e| ioerr(&partial)(e.into_error()))?;
        file.sync_all().map_err(ioerr(&partial))?;
        drop(file);
        // A hard link does not replace an existing file, so a `PATH` that
        // appeared since create() is never clobbered.
        match std::fs::hard_link(&partial, &path) {
            Ok(()) => std::fs::remove_file(&partial).map_err(ioerr(&partial))?,
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                return Err(McapLogError::Exists(format!(
                    "{} (the log stays at {})",
                    path.display(),
                    partial.display()
                )))
            }
            Err(_) => {
                // Filesystems without hard links: check, then rename.
                if path.exists() {
                    return Err(McapLogError::Exists(format!(
                        "{} (the log stays at {})",
                        path.display(),
                        partial.display()
                    )));
                }
                std::fs::rename(&partial, &path).map_err(ioerr(&path))?;
            }
        }
        // The new name is durable only once its folder is.
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        std::fs::File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(ioerr(dir))?;
        let bytes = std::fs::metadata(&path).map_err(ioerr(&path))?.len();
        Ok(McapSummary {
            path,
            messages,
            bytes,
        })
    }
}

#[derive(Clone, Copy)]
enum Which {
    Frames,
    Commands,
    SimState,
    Tf,
    Scene,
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

fn command_value(c: &CommandMsg) -> Value {
    json!({
        "seq": c.seq,
        "episode": c.episode,
        "published_ns": c.published_ns,
        "flags": c.flags().names(),
        "flag_bits": c.flags,
        "targets": c.targets.to_vec(),
        "frame_seq": c.frame.seq,
        "source_seq": c.frame.source_seq,
        "capture_time_s": c.frame.capture_time_s,
    })
}

fn step_value(s: &StepMsg) -> Value {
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
        "action": s.action.to_vec(),
        "command_seq": s.command.seq,
    })
}

fn transform(ts: &Value, child: &str, pose: &Isometry3<f64>) -> Value {
    let p = pose.translation.vector;
    let q = pose.rotation;
    json!({
        "timestamp": ts,
        "parent_frame_id": WORLD_FRAME,
        "child_frame_id": child,
        "translation": {"x": p.x, "y": p.y, "z": p.z},
        "rotation": {"x": q.i, "y": q.j, "z": q.k, "w": q.w},
    })
}

fn cube(centre: [f32; 3], size: [f32; 3], rgba: [f32; 4]) -> Value {
    json!({
        "pose": {
            "position": {"x": centre[0], "y": centre[1], "z": centre[2]},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        },
        "size": {"x": size[0], "y": size[1], "z": size[2]},
        "color": {"r": rgba[0], "g": rgba[1], "b": rgba[2], "a": rgba[3]},
    })
}

fn entity(ts: &Value, id: &str, frame: &str, locked: bool, cubes: Vec<Value>) -> Value {
    json!({
        "timestamp": ts,
        "frame_id": frame,
        "id": id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": locked,
        "metadata": [],
        "arrows": [],
        "cubes": cubes,
        "spheres": [],
        "cylinders": [],
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    })
}

fn scene_value(scene: &SceneSpec, ts: &Value) -> Value {
    let mut entities: Vec<Value> = scene
        .boxes
        .iter()
        .enumerate()
        .map(|(i, (c, s))| {
            entity(
                ts,
                &format!("box{i}"),
                WORLD_FRAME,
                false,
                vec![cube(*c, *s, [0.55, 0.42, 0.3, 1.0])],
            )
        })
        .collect();
    if let Some(([x0, x1], [y0, y1])) = scene.target_region {
        let thick = 0.002;
        entities.push(entity(
            ts,
            "target",
            WORLD_FRAME,
            false,
            vec![cube(
                [
                    (x0 + x1) / 2.0,
                    (y0 + y1) / 2.0,
                    scene.target_z + thick / 2.0,
                ],
                [(x1 - x0).abs(), (y1 - y0).abs(), thick],
                [0.1, 0.8, 0.2, 0.35],
            )],
        ));
    }
    let s = scene.cube_size;
    entities.push(entity(
        ts,
        "cube",
        CUBE_FRAME,
        true,
        vec![cube([0.0; 3], [s, s, s], [0.85, 0.15, 0.15, 1.0])],
    ));
    json!({"deletions": [], "entities": entities})
}

/// The JSON Schemas of the channels (Foxglove's published field names for
/// the `foxglove.*` ones).
pub mod schemas {
    use super::*;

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

    fn time(title: &str, description: &str) -> Value {
        json!({"type": "object", "title": title, "description": description,
               "properties": {"sec": {"type": "integer", "minimum": 0},
                              "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}})
    }

    fn vector3(description: &str) -> Value {
        json!({"title": "foxglove.Vector3", "description": description, "type": "object",
               "properties": {"x": number(), "y": number(), "z": number()},
               "required": ["x", "y", "z"]})
    }

    fn quaternion(description: &str) -> Value {
        json!({"title": "foxglove.Quaternion", "description": description, "type": "object",
               "properties": {"x": number(), "y": number(), "z": number(), "w": number()},
               "required": ["x", "y", "z", "w"]})
    }

    fn color() -> Value {
        json!({"title": "foxglove.Color", "type": "object",
               "properties": {"r": number(), "g": number(), "b": number(), "a": number()},
               "required": ["r", "g", "b", "a"]})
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

    /// `dexbridge.Command`: retargeted joint targets.
    pub fn command() -> Value {
        let joints: Vec<&str> = action_joints().collect();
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
                "targets": numbers(Some(ACTION_DIM), &format!("joint targets (rad): {}", joints.join(", "))),
                "frame_seq": {"type": "integer"},
                "source_seq": {"type": "integer"},
                "capture_time_s": number(),
            },
            "required": ["seq", "episode", "flags", "targets"],
        })
    }

    /// `dexbridge.SimState`: one simulator step or reset.
    pub fn sim_state() -> Value {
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
                "action": numbers(Some(ACTION_DIM), "joint targets applied"),
                "command_seq": {"type": "integer"},
            },
            "required": ["seq", "episode", "step", "kind", "flags", "reward", "obs", "action"],
        })
    }

    /// `foxglove.FrameTransforms`.
    pub fn frame_transforms() -> Value {
        json!({
            "title": "foxglove.FrameTransforms",
            "description": "An array of FrameTransform messages",
            "type": "object",
            "properties": {"transforms": {"type": "array", "description": "Array of transforms", "items": {
                "title": "foxglove.FrameTransform",
                "description": "A transform between two reference frames in 3D space",
                "type": "object",
                "properties": {
                    "timestamp": time("time", "Timestamp of transform"),
                    "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
                    "child_frame_id": {"type": "string", "description": "Name of the child frame"},
                    "translation": vector3("Translation component of the transform"),
                    "rotation": quaternion("Rotation component of the transform"),
                },
                "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
            }}},
            "required": ["transforms"],
        })
    }

    /// `foxglove.SceneUpdate` (cube primitives spelled out; the other
    /// primitive arrays are always empty here).
    pub fn scene_update() -> Value {
        let cube = json!({
            "title": "foxglove.CubePrimitive",
            "type": "object",
            "properties": {
                "pose": {"title": "foxglove.Pose", "type": "object",
                         "properties": {"position": vector3("centre of the cube"),
                                        "orientation": quaternion("orientation of the cube")},
                         "required": ["position", "orientation"]},
                "size": vector3("Size of the cube along each axis"),
                "color": color(),
            },
            "required": ["pose", "size", "color"],
        });
        let other = json!({"type": "array", "items": {"type": "object"}});
        json!({
            "title": "foxglove.SceneUpdate",
            "description": "An update to the entities displayed in a 3D scene",
            "type": "object",
            "properties": {
                "deletions": {"type": "array", "items": {
                    "title": "foxglove.SceneEntityDeletion",
                    "type": "object",
                    "properties": {
                        "timestamp": time("time", "Only matching entities earlier than this are deleted"),
                        "type": {"title": "foxglove.SceneEntityDeletionType", "oneOf": [
                            {"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}]},
                        "id": {"type": "string"},
                    },
                    "required": ["timestamp", "type", "id"],
                }},
                "entities": {"type": "array", "items": {
                    "title": "foxglove.SceneEntity",
                    "type": "object",
                    "properties": {
                        "timestamp": time("time", "Timestamp of the entity"),
                        "frame_id": {"type": "string"},
                        "id": {"type": "string"},
                        "lifetime": time("duration", "zero: visible until replaced or deleted"),
                        "frame_locked": {"type": "boolean"},
                        "metadata": {"type": "array", "items": {"title": "foxglove.KeyValuePair", "type": "object",
                            "properties": {"key": {"type": "string"}, "value": {"type": "string"}},
                            "required": ["key", "value"]}},
                        "arrows": other,
                        "cubes": {"type": "array", "items": cube},
                        "spheres": other,
                        "cylinders": other,
                        "lines": other,
                        "triangles": other,
                        "texts": other,
                        "models": other,
                    },
                    "required": ["timestamp", "frame_id", "id", "lifetime", "frame_locked"],
                }},
            },
            "required": ["deletions", "entities"],
        })
    }
}
