//! The live 3D view of a session, through Foxglove's SDK: a stage that
//! follows the simulator's steps and serves them on a Foxglove WebSocket
//! server (in the Foxglove app: "Open connection" → "Foxglove WebSocket",
//! `ws://HOST:PORT`). It publishes at most [`MAX_RATE_HZ`] on wall time and
//! skips the steps in between, so a slow viewer never slows the simulator.
//!
//! | topic | schema | what |
//! | --- | --- | --- |
//! | `/tf` | `foxglove.FrameTransforms` | every robot link's pose in `world` |
//! | `/scene` | `foxglove.SceneUpdate` | boxes, cube, target region, the operator's hand |
//! | `/status` | derived | episode, step, safety state, hand tracking, calibration, success |
//! | `/joints` | derived | commanded, applied and measured joint positions (rad) |
//!
//! The robot's URDF is served through the SDK's asset handler at
//! [`URDF_URI`], so the 3D panel's URDF layer draws the real geometry,
//! driven by `/tf`. The operator's hand is drawn as a skeleton beside the
//! robot's hand ([`HAND_OFFSET_M`]), in the operator's orientation.

use std::time::{Duration, Instant};

use anyhow::{Context as _, Result};
use dexbridge_bridge::mcap_log::SceneSpec;
use dexbridge_bridge::shm::{CommandFlags, HandMsg, StepFlags, StepKind, StepMsg, Topic};
use dexbridge_bridge::tracking::y_up_to_z_up;
use dexbridge_robot::joints::ACTION_DIM;
use dexbridge_robot::kinematics::RobotModel;
use foxglove::messages::{
    line_primitive, Color, CubePrimitive, FrameTransform, FrameTransforms, LinePrimitive, Point3,
    Pose, Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, Timestamp, Vector3,
};
use foxglove::{Channel, Context, WebSocketServer, WebSocketServerHandle};
use nalgebra::{Isometry3, Matrix4};
use serde::Serialize;

use super::harness::{Harness, Scheduling};
use super::joint_positions;
use super::scene::{scene_spec, StepPoses};
use crate::sim::URDF;
use crate::teleop::{SessionConfig, SessionControl};

/// Where the view listens by default: this machine only.
pub const DEFAULT_VIEW: &str = "127.0.0.1:8765";

/// By default, how many ports after [`DEFAULT_VIEW`]'s are tried when it is
/// taken (several sessions side by side).
pub const DEFAULT_VIEW_FALLBACKS: u16 = 19;

/// The most updates a second the view sends.
pub const MAX_RATE_HZ: f64 = 50.0;

/// Where the asset handler serves the robot's URDF.
pub const URDF_URI: &str = "package://dexbridge/ur5_adapt_hand.urdf";

/// Where the operator's hand is drawn, from the robot's palm (m, world).
pub const HAND_OFFSET_M: [f64; 3] = [0.0, 0.25, 0.0];

/// How long the stage sleeps for step messages.
const STEP_WAIT: Duration = Duration::from_millis(10);

/// The joints of each finger chain of a tracked hand, from the wrist (index
/// into the 24 finger joints of [`HandMsg::joints`], wrist = none).
const FINGER_CHAINS: [&[usize]; 5] = [
    &[0, 1, 2, 3],
    &[4, 5, 6, 7, 8],
    &[9, 10, 11, 12, 13],
    &[14, 15, 16, 17, 18],
    &[19, 20, 21, 22, 23],
];

/// Where the live view listens (`--view [HOST:]PORT`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ViewAddr {
    /// Interface to bind (127.0.0.1 unless another is asked for).
    pub host: String,
    /// TCP port (0: any free port).
    pub port: u16,
    /// How many of the following ports are tried when `port` is taken.
    pub fallbacks: u16,
}

impl ViewAddr {
    /// [`DEFAULT_VIEW`], with [`DEFAULT_VIEW_FALLBACKS`].
    pub fn default_local() -> Self {
        ViewAddr {
            host: "127.0.0.1".into(),
            port: 8765,
            fallbacks: DEFAULT_VIEW_FALLBACKS,
        }
    }

    /// Parses `PORT` or `HOST:PORT` (no fallback port).
    pub fn parse(s: &str) -> Result<Self, String> {
        let (host, port) = match s.rsplit_once(':') {
            Some((h, p)) => (h.to_string(), p),
            None => ("127.0.0.1".to_string(), s),
        };
        let port = port
            .parse()
            .map_err(|_| format!("--view `{s}`: expected PORT or HOST:PORT"))?;
        if host.is_empty() {
            return Err(format!("--view `{s}`: empty host"));
        }
        Ok(ViewAddr {
            host,
            port,
            fallbacks: 0,
        })
    }
}

/// The live status of the session (`/status`).
#[derive(Debug, Clone, Serialize, foxglove::Encode)]
struct Status {
    episode: u64,
    step: u64,
    /// `following`, `holding` or `recovering`.
    safety: String,
    /// `live`, `frozen` or `lost`.
    hand: String,
    calibrated: bool,
    done: bool,
    success: bool,
    sim_time_s: f64,
}

/// Commanded, applied and measured joint positions (`/joints`, rad).
#[derive(Debug, Clone, Serialize, foxglove::Encode)]
struct Joints {
    commanded: Vec<f64>,
    applied: Vec<f64>,
    measured: Vec<f64>,
}

/// What the view stage did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ViewReport {
    /// The port it listened on.
    pub port: u16,
    /// Updates sent (each a `/tf`, `/scene`, `/status` and `/joints` message).
    pub updates: u64,
}

/// A running view server and its channels.
pub struct Viewer {
    server: Option<WebSocketServerHandle>,
    _context: std::sync::Arc<Context>,
    tf: Channel<FrameTransforms>,
    scene: Channel<SceneUpdate>,
    status: Channel<Status>,
    joints: Channel<Joints>,
    model: RobotModel,
    link_names: Vec<String>,
    palm: usize,
    spec: SceneSpec,
}

impl Viewer {
    /// Starts the server at `addr` for a session of `cfg`'s task.
    pub fn start(addr: &ViewAddr, cfg: &SessionConfig) -> Result<Self> {
        let model = RobotModel::embedded().context("loading the robot model")?;
        let link_names: Vec<String> = model.links().iter().map(|l| l.name.clone()).collect();
        let palm = link_names.iter().position(|n| n == "palm").unwrap_or(0);
        let context = Context::new();
        let last = addr.port.saturating_add(addr.fallbacks);
        let mut port = addr.port;
        let server = loop {
            let started = WebSocketServer::new()
                .name("dexbridge")
                .context(&context)
                .bind(addr.host.clone(), port)
                .fetch_asset_handler_blocking_fn(|_client, uri: String| {
                    if uri == URDF_URI {
                        Ok(URDF.as_bytes())
                    } else {
                        Err(format!("no asset `{uri}` (the robot is at {URDF_URI})"))
                    }
                })
                .start_blocking();
            match started {
                Ok(s) => break s,
                Err(_) if port < last => port += 1,
                Err(e) => {
                    let ports = match addr.fallbacks {
                        0 => format!("{}", addr.port),
                        _ => format!("{}-{last}", addr.port),
                    };
                    return Err(e).with_context(|| {
                        format!("live view: cannot listen on {}:{ports}", addr.host)
                    });
                }
            }
        };
        Ok(Viewer {
            tf: context.channel_builder("/tf").build(),
            scene: context.channel_builder("/scene").build(),
            status: context.channel_builder("/status").build(),
            joints: context.channel_builder("/joints").build(),
            server: Some(server),
            _context: context,
            model,
            link_names,
            palm,
            spec: scene_spec(&cfg.spec),
        })
    }

    /// The port the server listens on.
    pub fn port(&self) -> u16 {
        self.server.as_ref().map_or(0, |s| s.port())
    }

    /// Sends the view of step message `s`.
    fn publish(&self, s: &StepMsg) -> Result<()> {
        let Some(poses) = StepPoses::of(&self.model, s)? else {
            return Ok(());
        };
        let ts = Timestamp::now();
        self.tf.log(&FrameTransforms {
            transforms: self
                .link_names
                .iter()
                .zip(&poses.links)
                .map(|(name, p)| FrameTransform {
                    timestamp: Some(ts),
                    parent_frame_id: "world".into(),
                    child_frame_id: name.clone(),
                    translation: Some(vector(p)),
                    rotation: Some(rotation(p)),
                })
                .collect(),
        });
        let palm = poses.links.get(self.palm).copied().unwrap_or_default();
        let mut entities = self.scene_entities(ts, &poses.cube);
        entities.extend(hand_entity(ts, &s.command.frame.hand, &palm));
        self.scene.log(&SceneUpdate {
            deletions: Vec::new(),
            entities,
        });
        self.status.log(&status(s));
        let measured = match s.kind() {
            Some(StepKind::Reset) => joint_positions(s.obs()),
            _ => joint_positions(s.next_obs()),
        };
        let rad = |a: &[f32; ACTION_DIM]| a.iter().map(|v| *v as f64).collect();
        self.joints.log(&Joints {
            commanded: rad(&s.command.targets),
            applied: rad(&s.action),
            measured: measured.as_ref().map(rad).unwrap_or_default(),
        });
        Ok(())
    }

    /// The boxes, the cube and the target region.
    fn scene_entities(&self, ts: Timestamp, cube: &Isometry3<f64>) -> Vec<SceneEntity> {
        let grey = color(0.55, 0.55, 0.6, 1.0);
        let mut cubes: Vec<CubePrimitive> = self
            .spec
            .boxes
            .iter()
            .map(|(c, size)| box_at(c.map(f64::from), size.map(f64::from), grey))
            .collect();
        if let Some((x, y)) = self.spec.target_region {
            let centre = [
                f64::from(x[0] + x[1]) / 2.0,
                f64::from(y[0] + y[1]) / 2.0,
                f64::from(self.spec.target_z) + 0.001,
            ];
            let size = [f64::from(x[1] - x[0]), f64::from(y[1] - y[0]), 0.002];
            cubes.push(box_at(centre, size, color(0.2, 0.8, 0.3, 0.5)));
        }
        let side = f64::from(self.spec.cube_size);
        let cube = CubePrimitive {
            pose: Some(pose(cube)),
            size: Some(Vector3 {
                x: side,
                y: side,
                z: side,
            }),
            color: Some(color(0.9, 0.2, 0.15, 1.0)),
        };
        vec![
            entity(ts, "scene", cubes, Vec::new(), Vec::new()),
            entity(ts, "cube", vec![cube], Vec::new(), Vec::new()),
        ]
    }
}

impl Drop for Viewer {
    fn drop(&mut self) {
        if let Some(s) = self.server.take() {
            // Stops accepting clients; the server winds down on its own runtime.
            drop(s.stop());
        }
    }
}

/// The view stage: steps in, the live view out, until the simulator ends
/// the session or a stop is requested.
pub fn run_view(
    cfg: &SessionConfig,
    control: &SessionControl,
    viewer: Viewer,
) -> Result<ViewReport> {
    let mut h = Harness::open(cfg, control, "view", Scheduling::Normal)?;
    let steps = h.inbox::<StepMsg>(Topic::Steps, None)?;
    let min_interval = Duration::from_secs_f64(1.0 / MAX_RATE_HZ);
    let mut report = ViewReport {
        port: viewer.port(),
        updates: 0,
    };
    let mut last_sent: Option<Instant> = None;
    while h.proceed()? {
        steps.wait(STEP_WAIT)?;
        let mut newest = None;
        while let Some(s) = h.receive(&steps)? {
            if s.kind() == Some(StepKind::End) {
                return Ok(report);
            }
            // A reset is always shown: it starts a new scene.
            let forced = s.kind() == Some(StepKind::Reset);
            newest = Some((s, forced || newest.is_some_and(|(_, f)| f)));
        }
        let Some((s, forced)) = newest else {
            continue;
        };
        if forced || last_sent.is_none_or(|t| t.elapsed() >= min_interval) {
            viewer.publish(&s)?;
            last_sent = Some(Instant::now());
            report.updates += 1;
        }
    }
    Ok(report)
}

/// The `/status` of step message `s`.
fn status(s: &StepMsg) -> Status {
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
        hand: hand.into(),
        calibrated: cflags.contains(CommandFlags::CALIBRATED),
        done: flags.contains(StepFlags::DONE),
        success: flags.contains(StepFlags::SUCCESS),
        sim_time_s: s.sim_time_s,
    }
}

/// The operator's hand as a skeleton (joints and bones) beside the robot's
/// `palm`, in the operator's orientation (Z-up); none without a hand.
fn hand_entity(ts: Timestamp, hand: &HandMsg, palm: &Isometry3<f64>) -> Option<SceneEntity> {
    let h = hand.hand()?;
    let z_up = y_up_to_z_up();
    let wrist = z_up * h.wrist;
    let origin = palm.translation.vector
        + nalgebra::Vector3::new(HAND_OFFSET_M[0], HAND_OFFSET_M[1], HAND_OFFSET_M[2]);
    let at = |m: &Matrix4<f32>| {
        let p = z_up * h.wrist * m;
        let d = p.column(3).xyz() - wrist.column(3).xyz();
        Point3 {
            x: origin.x + d.x as f64,
            y: origin.y + d.y as f64,
            z: origin.z + d.z as f64,
        }
    };
    let wrist_point = at(&Matrix4::identity());
    let joints: Vec<Point3> = h.joints[1..].iter().map(at).collect();
    let mut bones = Vec::new();
    for chain in FINGER_CHAINS {
        let mut prev = wrist_point;
        for &j in chain {
            bones.push(prev);
            bones.push(joints[j]);
            prev = joints[j];
        }
    }
    let live = color(0.2, 0.6, 1.0, 1.0);
    let dot = |p: &Point3| SpherePrimitive {
        pose: Some(Pose {
            position: Some(Vector3 {
                x: p.x,
                y: p.y,
                z: p.z,
            }),
            orientation: Some(Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            }),
        }),
        size: Some(Vector3 {
            x: 0.012,
            y: 0.012,
            z: 0.012,
        }),
        color: Some(live),
    };
    let spheres = std::iter::once(&wrist_point)
        .chain(&joints)
        .map(dot)
        .collect();
    let lines = vec![LinePrimitive {
        r#type: line_primitive::Type::LineList as i32,
        pose: None,
        thickness: 0.004,
        scale_invariant: false,
        points: bones,
        color: Some(live),
        colors: Vec::new(),
        indices: Vec::new(),
    }];
    Some(entity(ts, "operator_hand", Vec::new(), spheres, lines))
}

fn entity(
    ts: Timestamp,
    id: &str,
    cubes: Vec<CubePrimitive>,
    spheres: Vec<SpherePrimitive>,
    lines: Vec<LinePrimitive>,
) -> SceneEntity {
    SceneEntity {
        timestamp: Some(ts),
        frame_id: "world".into(),
        id: id.into(),
        cubes,
        spheres,
        lines,
        ..Default::default()
    }
}

fn box_at(centre: [f64; 3], size: [f64; 3], color: Color) -> CubePrimitive {
    CubePrimitive {
        pose: Some(pose(&Isometry3::translation(
            centre[0], centre[1], centre[2],
        ))),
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

fn pose(p: &Isometry3<f64>) -> Pose {
    Pose {
        position: Some(vector(p)),
        orientation: Some(rotation(p)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn view_addresses_parse_with_a_local_default_host() {
        let a = ViewAddr::parse("9000").expect("port");
        assert_eq!((a.host.as_str(), a.port), ("127.0.0.1", 9000));
        let a = ViewAddr::parse("0.0.0.0:8765").expect("host and port");
        assert_eq!((a.host.as_str(), a.port), ("0.0.0.0", 8765));
        assert!(ViewAddr::parse("x").is_err());
        assert!(ViewAddr::parse(":80").is_err());
        let d = ViewAddr::default_local();
        assert_eq!(
            ViewAddr::parse(DEFAULT_VIEW).map(|a| (a.host, a.port)),
            Ok((d.host, d.port))
        );
        assert_eq!(d.fallbacks, DEFAULT_VIEW_FALLBACKS);
    }
}
