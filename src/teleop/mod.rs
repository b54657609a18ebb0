//! The live teleop session: tracking source -> retarget -> simulator ->
//! recorder, each stage a loop on iceoryx2 services ([`stages`]), run as
//! threads of one process ([`session::run_session`], `dexbridge teleop`) or
//! as separate processes (`dexbridge node <stage>`), plus the virtual
//! operator that stands in for a person ([`operator`]), the status the
//! stages share while they run ([`live`]) and the operator console that
//! shows it in the terminal ([`console`]).
//!
//! Two clocks: in a live session every stage runs on the monotonic clock and
//! the simulator keeps 100 Hz on absolute deadlines, using the newest
//! command it has; with `--fast` (recordings and the virtual operator only)
//! the session clock is simulated time and the stages run in lock-step: the
//! source releases the frames due by the simulator's time and then a clock
//! tick, and the simulator steps once the tick has come through the
//! retargeter, so a session is deterministic for a seed.

pub mod console;
pub mod live;
pub mod operator;
pub mod session;
pub mod stages;

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use dexbridge_bridge::retarget::{FingerMethod, RetargetConfig};
use dexbridge_bridge::safety::SafetyConfig;
use dexbridge_bridge::tracking::{Side, ValidatorConfig};

use crate::expert::ActionNoise;
use crate::sim::TaskSpec;
use dexbridge_bridge::hold::HoldMode;
pub use operator::{OperatorConfig, VirtualOperator, DEFAULT_TREMOR_M};

/// Requests to a running session, shared by its stage threads (and set
/// from a signal handler or the terminal), and the status they report back.
#[derive(Debug, Default)]
pub struct SessionControl {
    /// End the session: the episode in progress is discarded.
    pub stop: AtomicBool,
    /// Re-calibrate the wrist on the next live frame: the operator's hand
    /// then maps to the robot's current pose.
    pub recalibrate: AtomicBool,
    /// Paused while set: the safety gate holds the robot and the simulator
    /// keeps stepping (the episode's time runs on).
    pub pause: AtomicBool,
    /// Abandon the episode in progress (it is not recorded) and start it
    /// again: same scene (seed), the next episode number.
    pub restart_episode: AtomicBool,
    /// What the stages report while the session runs (the console shows it).
    pub live: live::LiveStatus,
    /// The stages are separate processes (`dexbridge node`): each watches
    /// for another's process dying.
    pub watch_peers: bool,
}

/// Where frames come from (`--source`).
#[derive(Debug, Clone, PartialEq)]
pub enum SourceSpec {
    /// The virtual operator.
    Synthetic,
    /// A zenoh subscription on a key, with an optional zenoh config file.
    Zenoh {
        /// Key expression.
        key: String,
        /// `--zenoh-config FILE`.
        config: Option<PathBuf>,
    },
    /// The Vision Pro app's gRPC stream at `HOST[:PORT]`.
    Avp(String),
    /// A Vision Pro JSONL recording.
    Jsonl(PathBuf),
    /// A bridge MCAP log.
    Mcap(PathBuf),
}

impl SourceSpec {
    /// Parses `synthetic`, `zenoh[:KEY]`, `avp:HOST[:PORT]`, `jsonl:PATH` or
    /// `mcap:PATH`.
    pub fn parse(s: &str, zenoh_config: Option<PathBuf>) -> Result<Self, String> {
        let (kind, arg) = match s.split_once(':') {
            Some((k, a)) => (k, Some(a)),
            None => (s, None),
        };
        let path = |a: Option<&str>| match a {
            Some(p) if !p.is_empty() => Ok(PathBuf::from(p)),
            _ => Err(format!(
                "--source {kind}: needs a path, as in `{kind}:FILE`"
            )),
        };
        match kind {
            "synthetic" if arg.is_none() => Ok(SourceSpec::Synthetic),
            "zenoh" => Ok(SourceSpec::Zenoh {
                key: arg
                    .filter(|k| !k.is_empty())
                    .unwrap_or(dexbridge_bridge::source::zenoh::DEFAULT_KEY)
                    .to_string(),
                config: zenoh_config,
            }),
            "avp" => match arg {
                Some(a) => {
                    dexbridge_bridge::source::avp::parse_addr(a).map_err(|e| e.to_string())?;
                    Ok(SourceSpec::Avp(a.to_string()))
                }
                None => Err("--source avp: needs the headset's address, as in `avp:HOST[:PORT]`".into()),
            },
            "jsonl" => Ok(SourceSpec::Jsonl(path(arg)?)),
            "mcap" => Ok(SourceSpec::Mcap(path(arg)?)),
            _ => Err(format!(
                "unknown --source `{s}`: use synthetic, zenoh[:KEY], avp:HOST[:PORT], jsonl:PATH or mcap:PATH"
            )),
        }
    }

    /// Whether the source can be paced by simulated time (`--fast`).
    pub fn is_replay(&self) -> bool {
        !matches!(self, SourceSpec::Zenoh { .. } | SourceSpec::Avp(_))
    }

    /// The operator name written into recorded episodes.
    pub fn operator_name(&self) -> String {
        match self {
            SourceSpec::Synthetic => "virtual-operator".into(),
            SourceSpec::Zenoh { key, .. } => format!("zenoh:{key}"),
            SourceSpec::Avp(addr) => format!("avp:{addr}"),
            SourceSpec::Jsonl(p) => format!("jsonl:{}", p.display()),
            SourceSpec::Mcap(p) => format!("mcap:{}", p.display()),
        }
    }
}

/// Everything a session's stages need to know; each process of a
/// multi-process session builds the same one from the same flags.
#[derive(Debug, Clone)]
pub struct SessionConfig {
    /// Name of the shared-memory session (service prefix).
    pub session: String,
    /// The task.
    pub spec: TaskSpec,
    /// Episodes to run.
    pub episodes: usize,
    /// Session seed (episode seeds derive from it).
    pub seed: u64,
    /// Paced by simulated time, in lock-step.
    pub fast: bool,
    /// The frame source.
    pub source: SourceSpec,
    /// The operator hand that drives the robot.
    pub side: Side,
    /// The virtual operator's settings.
    pub operator: OperatorConfig,
    /// The retargeting map.
    pub retarget: RetargetConfig,
    /// Finger retargeting method.
    pub method: FingerMethod,
    /// Frame validation thresholds.
    pub validator: ValidatorConfig,
    /// Safety gate settings.
    pub safety: SafetyConfig,
    /// Dataset to record into.
    pub out: Option<PathBuf>,
    /// MCAP log to write.
    pub mcap: Option<PathBuf>,
    /// `SCHED_FIFO` priority of the stage loops (0 = normal scheduling).
    pub rt_priority: i32,
    /// DART noise the simulator adds to the joint targets it executes; the
    /// clean command is what the step messages (and so the dataset) carry.
    pub action_noise: ActionNoise,
    /// How the simulator's control ticks sample the command stream.
    pub hold: HoldMode,
    /// Where the live 3D view listens, when there is one ([`stages::view`]).
    pub view: Option<stages::view::ViewAddr>,
    /// The joint targets to the real robot (`--hardware`), when asked for.
    pub hardware: Option<dexbridge_bridge::hardware::HardwareConfig>,
}

impl SessionConfig {
    /// A live session of the virtual operator on `task` in shared-memory
    /// session `session`, every other setting at its default: the right
    /// hand, the embedded retargeting map, no dataset, log or view.
    pub fn virtual_operator(
        session: &str,
        task: crate::sim::TaskKind,
        episodes: usize,
        seed: u64,
    ) -> Result<Self, dexbridge_bridge::retarget::RetargetError> {
        Ok(SessionConfig {
            session: session.to_string(),
            spec: TaskSpec::new(task),
            episodes,
            seed,
            fast: false,
            source: SourceSpec::Synthetic,
            side: Side::Right,
            operator: OperatorConfig::default(),
            retarget: RetargetConfig::embedded()?,
            method: FingerMethod::Linear,
            validator: ValidatorConfig::default(),
            safety: SafetyConfig::default(),
            out: None,
            mcap: None,
            rt_priority: 0,
            action_noise: ActionNoise::default(),
            hold: HoldMode::default(),
            view: None,
            hardware: None,
        })
    }
}
