//! The live 3D view of a session, through Foxglove's SDK: a WebSocket
//! server (in the Foxglove app: "Open connection" → "Foxglove WebSocket",
//! `ws://HOST:PORT`) carrying the session's channels
//! ([`dexbridge_bridge::channels`], the same calls as its MCAP log), and the
//! stage that feeds it from the simulator's steps. It publishes at most
//! [`MAX_RATE_HZ`] on wall time and skips the steps in between, so a slow
//! viewer never slows the simulator.
//!
//! The session's robot's URDF is served through the SDK's asset handler at
//! [`urdf_uri`] (`package://dexbridge/ur5_adapt_hand.urdf`,
//! `package://dexbridge/franka_adapt_hand.urdf`, ...), so the 3D panel's URDF
//! layer draws the real geometry, driven by `/tf`;
//! `assets/foxglove/teleop-layout.json` is a layout that shows the UR5 (on
//! the Franka, point its URDF layer at the Franka's URI).

use std::time::{Duration, Instant};

use anyhow::{Context as _, Result};
use dexbridge_bridge::channels::{unix_minus_monotonic_ns, SessionChannels};
use dexbridge_bridge::clock::now_ns;
use dexbridge_bridge::shm::{targets_from, StepFlags, StepKind, StepMsg, Topic};
use dexbridge_bridge::tracking::Side;
use dexbridge_robot::joints::RobotTable;
use dexbridge_robot::kinematics::embedded_urdf;
use foxglove::{Context, WebSocketServer, WebSocketServerHandle};
use serde::Serialize;

use super::harness::{Harness, Scheduling};
use super::scene::{robot_view, scene_spec};
use crate::sim::watch::EpisodeWatch;
use crate::sim::{Observation, Step, TaskKind, TaskSpec, CONTROL_DT};
use crate::teleop::{SessionConfig, SessionControl};

/// Where the view listens by default: this machine only.
pub const DEFAULT_VIEW: &str = "127.0.0.1:8765";

/// By default, how many ports after [`DEFAULT_VIEW`]'s are tried when it is
/// taken (several sessions side by side).
pub const DEFAULT_VIEW_FALLBACKS: u16 = 19;

/// The most updates a second the view sends.
pub const MAX_RATE_HZ: f64 = 50.0;

/// Where the asset handler serves `robot`'s URDF:
/// `package://dexbridge/<name>.urdf`, the table's name with underscores
/// (the name of its file in `assets/`).
pub fn urdf_uri(robot: &RobotTable) -> String {
    format!("package://dexbridge/{}.urdf", robot.name.replace('-', "_"))
}

/// How long the stage sleeps for step messages.
const STEP_WAIT: Duration = Duration::from_millis(10);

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

    /// The address of an optional `--view [HOST:]PORT` (`eval`, `expert`,
    /// `node sim`): none unless given; [`DEFAULT_VIEW`] tries the following
    /// ports too, as `teleop` does.
    pub fn optional(view: Option<&str>) -> Result<Option<Self>, String> {
        match view {
            None => Ok(None),
            Some(DEFAULT_VIEW) => Ok(Some(ViewAddr::default_local())),
            Some(v) => ViewAddr::parse(v).map(Some),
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
    task: TaskKind,
    server: Option<WebSocketServerHandle>,
    _context: std::sync::Arc<Context>,
    channels: SessionChannels,
}

impl Viewer {
    /// Starts the server at `addr` for a session of the task `spec` (on its
    /// robot), driven by the operator's `side` hand.
    pub fn start(addr: &ViewAddr, spec: &TaskSpec, side: Side) -> Result<Self> {
        let robot = spec.kind.robot();
        let urdf = embedded_urdf(robot)
            .with_context(|| format!("live view: no URDF is compiled in for the {}", robot.name))?;
        let uri = urdf_uri(robot);
        let context = Context::new();
        let last = addr.port.saturating_add(addr.fallbacks);
        let mut port = addr.port;
        let server = loop {
            let started = WebSocketServer::new()
                .name("dexbridge")
                .context(&context)
                .bind(addr.host.clone(), port)
                .fetch_asset_handler_blocking_fn({
                    let uri = uri.clone();
                    move |_client, asked: String| {
                        if asked == uri {
                            Ok(urdf.as_bytes())
                        } else {
                            Err(format!("no asset `{asked}` (the robot is at {uri})"))
                        }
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
        let channels = SessionChannels::new(
            &context,
            robot,
            scene_spec(spec),
            side,
            unix_minus_monotonic_ns(),
        )
        .context("live view")?;
        Ok(Viewer {
            task: spec.kind,
            server: Some(server),
            _context: context,
            channels,
        })
    }

    /// The port the server listens on.
    pub fn port(&self) -> u16 {
        self.server.as_ref().map_or(0, |s| s.port())
    }

    /// Sends the view of step message `s`.
    pub fn publish(&mut self, s: &StepMsg) -> Result<()> {
        let robot = robot_view(self.channels.model(), self.task, s)?;
        self.channels.step(s, robot.as_ref());
        Ok(())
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

/// The live view of episodes run outside a teleop session (`eval`,
/// `expert`): it follows one episode at a time (the first to reset or step
/// while none is followed) and paces it to real time, so the view shows the
/// robot at its own speed; the other episodes run unpaced.
pub struct EpisodeView {
    viewer: Viewer,
    following: Option<usize>,
    last_sent: Option<Instant>,
    due: Option<Instant>,
    seq: u64,
}

impl EpisodeView {
    /// Starts the view at `addr` for episodes of the task `spec`.
    pub fn start(addr: &ViewAddr, spec: &TaskSpec) -> Result<Self> {
        let viewer = Viewer::start(addr, spec, Side::Right)?;
        tracing::info!(
            "live view on ws://{}:{} (Foxglove: Open connection → Foxglove WebSocket); the episode shown runs at real time",
            addr.host,
            viewer.port()
        );
        Ok(EpisodeView {
            viewer,
            following: None,
            last_sent: None,
            due: None,
            seq: 0,
        })
    }

    /// The port the server listens on.
    pub fn port(&self) -> u16 {
        self.viewer.port()
    }

    /// Sends `msg` when a reset or an episode's end (`force`), or when the
    /// last update is older than the view's period.
    fn show(&mut self, mut msg: StepMsg, force: bool) {
        self.seq += 1;
        msg.seq = self.seq;
        msg.published_ns = now_ns();
        let period = Duration::from_secs_f64(1.0 / MAX_RATE_HZ);
        if force || self.last_sent.is_none_or(|t| t.elapsed() >= period) {
            if let Err(e) = self.viewer.publish(&msg) {
                tracing::debug!("live view: {e:#}");
            }
            self.last_sent = Some(Instant::now());
        }
    }

    /// Waits until the followed episode's next step is due on the wall clock.
    fn pace(&mut self) {
        let now = Instant::now();
        let dt = Duration::from_secs_f32(CONTROL_DT);
        let due = match self.due {
            // Far behind (a slow step): start over from now rather than rush.
            Some(d) if d + Duration::from_millis(100) > now => d + dt,
            _ => now + dt,
        };
        self.due = Some(due);
        if let Some(wait) = due.checked_duration_since(now) {
            std::thread::sleep(wait);
        }
    }
}

impl EpisodeWatch for EpisodeView {
    fn reset(&mut self, episode: usize, seed: u64, obs: &Observation, state: &[f32]) {
        if self.following.is_some() {
            return;
        }
        self.following = Some(episode);
        self.due = None;
        let flat = obs.flat_all();
        let mut msg = StepMsg {
            episode: episode as u64,
            episode_seed: seed,
            kind: StepKind::Reset.wire(),
            ..StepMsg::EMPTY
        };
        msg.set_vectors(&flat, &flat, state);
        self.show(msg, true);
    }

    fn step(&mut self, episode: usize, seed: u64, obs: &Observation, state: &[f32], step: &Step) {
        if *self.following.get_or_insert(episode) != episode {
            return;
        }
        let mut flags = StepFlags::EMPTY;
        flags.set_if(StepFlags::DONE, step.done);
        flags.set_if(StepFlags::SUCCESS, step.info.progress.success);
        flags.set_if(StepFlags::TIMED_OUT, step.info.timed_out);
        let mut msg = StepMsg {
            episode: episode as u64,
            episode_seed: seed,
            step: step.info.step as u64,
            kind: StepKind::Step.wire(),
            flags: flags.bits(),
            reward: step.reward,
            cube_height: step.info.cube_height,
            action: targets_from(&step.applied),
            ..StepMsg::EMPTY
        };
        msg.set_vectors(&obs.flat_all(), &step.obs.flat_all(), state);
        self.pace();
        self.show(msg, step.done);
        if step.done {
            self.following = None;
        }
    }
}

/// The view stage: steps in, the live view out, until the simulator ends
/// the session or a stop is requested.
pub fn run_view(
    cfg: &SessionConfig,
    control: &SessionControl,
    mut viewer: Viewer,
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
        assert_eq!(ViewAddr::optional(None), Ok(None));
        assert_eq!(
            ViewAddr::optional(Some(DEFAULT_VIEW)),
            Ok(Some(ViewAddr::default_local()))
        );
        assert_eq!(
            ViewAddr::optional(Some("9001")).map(|a| a.map(|a| (a.port, a.fallbacks))),
            Ok(Some((9001, 0)))
        );
    }
}
