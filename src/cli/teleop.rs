//! `dexbridge teleop` (a whole session as threads) and `dexbridge node
//! <stage>` (one stage as its own process), sharing one set of session flags
//! so that separate processes agree on the session.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use dexbridge::sim::{TaskKind, TaskSpec};
use dexbridge::teleop::console;
use dexbridge::teleop::session::{run_session, start_view, SessionReport};
use dexbridge::teleop::stages;
use dexbridge::teleop::stages::view::ViewAddr;
use dexbridge::teleop::{
    OperatorConfig, SessionConfig, SessionControl, SourceSpec, DEFAULT_TREMOR_M,
};
use dexbridge_bridge::hardware;
use dexbridge_bridge::hold::HoldMode;
use dexbridge_bridge::retarget::{ArmKinematics, FingerMethod, RetargetConfig};
use dexbridge_bridge::safety::SafetyConfig;
use dexbridge_bridge::shm::ShmNode;
use dexbridge_bridge::tracking::{Side, ValidatorConfig};
use dexbridge_robot::joints::HAND_JOINTS;

use super::expert::NoiseArgs;

/// The operator hand that drives the robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum HandArg {
    /// The right hand.
    Right,
    /// The left hand.
    Left,
}

/// Finger retargeting method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FingersArg {
    /// Linear map of human joint angles (assets/retarget/adapt_hand.toml).
    Linear,
    /// Fingertip-vector optimisation.
    Optim,
}

/// How the control ticks sample the command stream (see [`HoldMode`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum HoldArg {
    /// Extrapolate the two newest commands to the tick.
    Linear,
    /// Hold the newest command.
    Zero,
}

/// The virtual operator's default tremor amplitude (mm).
pub const DEFAULT_TREMOR_MM: f64 = 1000.0 * DEFAULT_TREMOR_M;

/// Flags every process of a session shares.
#[derive(Debug, Clone, clap::Args)]
pub struct SessionArgs {
    /// Task.
    #[arg(long, value_enum)]
    pub task: TaskKind,
    /// Frame source: synthetic (the virtual operator), zenoh[:KEY], avp:HOST[:PORT] (the Vision Pro app, native), jsonl:PATH or mcap:PATH.
    #[arg(long, default_value = "synthetic")]
    pub source: String,
    /// zenoh config file (JSON5) for other endpoints, TLS/mTLS or access control;
    /// without it the session listens on tcp/127.0.0.1:7447 only, scouting off.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Episodes to run.
    #[arg(long, default_value_t = 1)]
    pub episodes: usize,
    /// Session seed (episode seeds and the virtual operator derive from it).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Run on simulated time, in lock-step, as fast as the machine allows
    /// (recordings and the virtual operator only).
    #[arg(long)]
    pub fast: bool,
    /// Operator hand that drives the robot.
    #[arg(long, value_enum, default_value = "right")]
    pub hand: HandArg,
    /// Finger retargeting method.
    #[arg(long, value_enum, default_value = "linear")]
    pub fingers: FingersArg,
    /// Retargeting map (default: the embedded assets/retarget/adapt_hand.toml).
    #[arg(long, value_name = "FILE")]
    pub retarget_map: Option<PathBuf>,
    /// Virtual operator: probability per episode of one tracking dropout.
    #[arg(long, default_value_t = 0.0)]
    pub dropouts: f64,
    /// Virtual operator: tremor amplitude in millimetres (0 makes every
    /// still moment look like frozen tracking, so the robot holds then).
    #[arg(long, default_value_t = DEFAULT_TREMOR_MM)]
    pub tremor_mm: f64,
    /// How the 100 Hz control ticks sample the tracking-rate commands:
    /// `linear` extrapolates the two newest to the tick (at most one frame
    /// ahead), `zero` holds the newest (a tick in ten repeats at 90 Hz).
    #[arg(long, value_enum, default_value = "linear")]
    pub command_hold: HoldArg,
    /// Run the source, retarget and sim loops at this SCHED_FIFO priority
    /// (1-99; needs root or CAP_SYS_NICE); 0 keeps normal scheduling.
    #[arg(long, default_value_t = 0)]
    pub rt_priority: i32,
    /// Shared-memory session name (run several sessions side by side).
    #[arg(long, default_value = "default")]
    pub session: String,
    /// DART noise injection: the simulator executes the command plus this
    /// noise and records the clean command, so demonstrations show how to
    /// recover from small deviations.
    #[command(flatten)]
    pub noise: NoiseArgs,
}

impl SessionArgs {
    /// A `--fast` session of the virtual operator with every other flag at
    /// its default: what `demo` and `bench table` record demonstrations with.
    pub fn virtual_operator(task: TaskKind, episodes: usize, seed: u64, session: String) -> Self {
        SessionArgs {
            task,
            source: "synthetic".into(),
            zenoh_config: None,
            episodes,
            seed,
            fast: true,
            hand: HandArg::Right,
            fingers: FingersArg::Linear,
            retarget_map: None,
            dropouts: 0.0,
            tremor_mm: DEFAULT_TREMOR_MM,
            command_hold: HoldArg::Linear,
            rt_priority: 0,
            session,
            noise: NoiseArgs::default(),
        }
    }
}

/// Records `episodes` virtual-operator episodes of `task` into the dataset
/// `out` (created or appended to) in equal parts, one `--fast` session per
/// DART noise level of `noise_levels` (arm sigma in rad; the first parts take
/// the remainder), each with its own seed. Returns each part's level and
/// session report.
pub fn record_virtual_operator(
    task: TaskKind,
    episodes: usize,
    seed: u64,
    noise_levels: &[f32],
    out: &std::path::Path,
    name: &str,
) -> Result<Vec<(f32, SessionReport)>> {
    if noise_levels.is_empty() {
        bail!("no noise levels to record at");
    }
    let parts = noise_levels.len();
    let mut reports = Vec::with_capacity(parts);
    for (part, &sigma) in noise_levels.iter().enumerate() {
        let n = episodes / parts + usize::from(part < episodes % parts);
        if n == 0 {
            continue;
        }
        let mut session = SessionArgs::virtual_operator(
            task,
            n,
            seed.wrapping_mul(parts as u64).wrapping_add(part as u64),
            format!("{name}-{}-{part}-{}", task.name(), std::process::id()),
        );
        session.noise.action_noise = sigma;
        let cfg = session_config(&session, Some(out.to_path_buf()), None)?;
        let report = run_session(&cfg, &SessionControl::default())
            .with_context(|| format!("recording {task} episodes at noise {sigma}"))?;
        reports.push((sigma, report));
    }
    Ok(reports)
}

/// What a session writes and how it reports (the recorder's outputs).
#[derive(Debug, clap::Args)]
pub struct OutputArgs {
    /// Record episodes (with success labels and raw tracking) into this dataset.
    #[arg(long, value_name = "DATA.h5")]
    pub out: Option<PathBuf>,
    /// Write an MCAP log (raw frames, commands, simulator state, Foxglove 3D scene).
    #[arg(long, value_name = "LOG.mcap")]
    pub mcap: Option<PathBuf>,
    /// Print the summary (or a node's report) as JSON.
    #[arg(long)]
    pub json: bool,
}

/// The live 3D view's flags.
#[derive(Debug, Clone, clap::Args)]
pub struct ViewArgs {
    /// Serve the live 3D view at [HOST:]PORT (Foxglove app: Open connection →
    /// Foxglove WebSocket); by default at 127.0.0.1:8765, or the next free
    /// port of the following ones when another session holds it. A host
    /// other than 127.0.0.1 shows the session to everyone on that network:
    /// bind one only on a network you trust.
    #[arg(long, value_name = "[HOST:]PORT")]
    pub view: Option<String>,
    /// Run without the live view.
    #[arg(long)]
    pub no_view: bool,
}

impl ViewArgs {
    /// Where the view of a session listens, unless turned off.
    pub fn addr(&self) -> Result<Option<ViewAddr>> {
        if self.no_view {
            return Ok(None);
        }
        Ok(Some(match &self.view {
            Some(v) => ViewAddr::parse(v).map_err(anyhow::Error::msg)?,
            None => ViewAddr::default_local(),
        }))
    }
}

/// The hardware output's flags (`teleop`, `node sim`).
#[derive(Debug, Clone, clap::Args)]
pub struct HardwareArgs {
    /// Send the joint targets the simulator applied (after the safety gate
    /// and limits) to the real arm and hand: ROS 2 JointState messages over
    /// zenoh for zenoh-bridge-ros2dds, with a 10 Hz heartbeat; off unless
    /// given; not with --fast.
    #[arg(long, value_name = "ros2[:NAMESPACE]")]
    pub hardware: Option<String>,
    /// The zenoh endpoint of the hardware's bridge.
    #[arg(long, value_name = "ENDPOINT", default_value = hardware::DEFAULT_CONNECT)]
    pub hardware_connect: String,
    /// A zenoh config (JSON5) for the hardware output's session instead of
    /// --hardware-connect (TLS, other endpoints).
    #[arg(long, value_name = "FILE")]
    pub hardware_zenoh_config: Option<PathBuf>,
    /// The fastest a hand target may move on the hardware (rad/s).
    #[arg(long, value_name = "RAD_S", default_value_t = hardware::DEFAULT_HAND_SPEED)]
    pub hardware_hand_speed: f32,
}

impl HardwareArgs {
    /// The hardware output asked for, checked against the session of `task`.
    pub fn config(&self, fast: bool, task: TaskKind) -> Result<Option<hardware::HardwareConfig>> {
        let Some(spec) = &self.hardware else {
            return Ok(None);
        };
        if fast {
            bail!("--hardware drives a real robot at 100 Hz: not with --fast");
        }
        if !task.on_ur5() {
            bail!(
                "--hardware drives the real UR5 + Adapt Hand; {} runs on the {} (run it without \
                 --hardware)",
                task,
                task.robot().name
            );
        }
        if !(self.hardware_hand_speed.is_finite() && self.hardware_hand_speed > 0.0) {
            bail!("--hardware-hand-speed must be a positive speed in rad/s");
        }
        let mut c = hardware::HardwareConfig::parse(spec).map_err(anyhow::Error::msg)?;
        c.hand_speed = self.hardware_hand_speed;
        c.connect = self.hardware_connect.clone();
        c.zenoh_config = self.hardware_zenoh_config.clone();
        Ok(Some(c))
    }
}

/// `dexbridge teleop` arguments.
#[derive(Debug, clap::Args)]
pub struct TeleopArgs {
    /// Session flags.
    #[command(flatten)]
    pub session: SessionArgs,
    /// Outputs.
    #[command(flatten)]
    pub output: OutputArgs,
    /// The live view.
    #[command(flatten)]
    pub view: ViewArgs,
    /// The output to the real robot.
    #[command(flatten)]
    pub hardware: HardwareArgs,
}

/// A stage to run as its own process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum StageArg {
    /// Tracking frames in, validated frames out.
    Source,
    /// Frames in, joint commands out.
    Retarget,
    /// Commands in, 100 Hz simulator steps out.
    Sim,
    /// Steps in, HDF5 episodes and the MCAP log out.
    Recorder,
}

/// `dexbridge node` arguments.
#[derive(Debug, clap::Args)]
pub struct NodeArgs {
    /// The stage.
    #[arg(value_enum)]
    pub stage: StageArg,
    /// Session flags (the same for every stage of a session).
    #[command(flatten)]
    pub session: SessionArgs,
    /// Outputs (`--out` and `--mcap` belong to the recorder).
    #[command(flatten)]
    pub output: OutputArgs,
    /// The sim stage only: serve the live 3D view at [HOST:]PORT (as
    /// `teleop --view`; off unless asked for).
    #[arg(long, value_name = "[HOST:]PORT")]
    pub view: Option<String>,
    /// The sim stage only: the output to the real robot (as `teleop --hardware`).
    #[command(flatten)]
    pub hardware: HardwareArgs,
}

/// The session configuration from the flags.
pub fn session_config(
    a: &SessionArgs,
    out: Option<PathBuf>,
    mcap: Option<PathBuf>,
) -> Result<SessionConfig> {
    let robot = a.task.robot();
    if ArmKinematics::of(robot).is_none() || robot.hand_joints != HAND_JOINTS {
        bail!(
            "teleop retargets the operator's hand onto the Adapt Hand; {} runs on the {}, which \
             has no dexterous hand to retarget onto (train and evaluate it with \
             `dexbridge train ppo --task {}`)",
            a.task,
            robot.name,
            a.task
        );
    }
    if !a.task.on_ur5() {
        if a.fingers == FingersArg::Optim {
            bail!(
                "--fingers optim is built for the UR5's hand mount; on the {} use --fingers linear",
                robot.name
            );
        }
        if !a.noise.noise()?.is_zero() {
            bail!(
                "DART noise (--action-noise) is sized for the UR5 + Adapt Hand's joints; {} runs \
                 on the {}",
                a.task,
                robot.name
            );
        }
    }
    if a.task.on_ur5() && !a.task.has_object() {
        bail!(
            "teleop drives the arm to a cube; {} has neither (record its demos with \
             `dexbridge expert --task {} --out DATA.h5`)",
            a.task,
            a.task
        );
    }
    let source =
        SourceSpec::parse(&a.source, a.zenoh_config.clone()).map_err(anyhow::Error::msg)?;
    if a.fast && !source.is_replay() {
        bail!("--fast paces the session by simulated time; a live zenoh source cannot be paced");
    }
    if a.zenoh_config.is_some() && !matches!(source, SourceSpec::Zenoh { .. }) {
        bail!("--zenoh-config is only for --source zenoh");
    }
    if !(0.0..=1.0).contains(&a.dropouts) {
        bail!("--dropouts is a probability, 0 to 1 (got {})", a.dropouts);
    }
    if !(a.tremor_mm >= 0.0 && a.tremor_mm <= 20.0) {
        bail!("--tremor-mm must be within 0..20 (got {})", a.tremor_mm);
    }
    if a.tremor_mm == 0.0 && matches!(source, SourceSpec::Synthetic) {
        tracing::warn!(
            "--tremor-mm 0: the virtual operator's hand is bit-identical while it holds still, \
             which the validator flags as frozen tracking after {} s, so the robot holds then",
            SafetyConfig::default().max_age_s
        );
    }
    if !(0..=99).contains(&a.rt_priority) {
        bail!(
            "--rt-priority must be 0 (off) or 1..99 (got {})",
            a.rt_priority
        );
    }
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let retarget = match &a.retarget_map {
        Some(p) => RetargetConfig::load(p)?,
        None => RetargetConfig::embedded()?,
    };
    let side = match a.hand {
        HandArg::Right => Side::Right,
        HandArg::Left => Side::Left,
    };
    Ok(SessionConfig {
        session: a.session.clone(),
        spec: TaskSpec::new(a.task),
        episodes: a.episodes,
        seed: a.seed,
        fast: a.fast,
        source,
        side,
        operator: OperatorConfig {
            side,
            tremor_m: a.tremor_mm / 1000.0,
            dropout_probability: a.dropouts,
            seed: a.seed,
            ..OperatorConfig::default()
        },
        retarget,
        method: match a.fingers {
            FingersArg::Linear => FingerMethod::Linear,
            FingersArg::Optim => FingerMethod::Optim,
        },
        validator: ValidatorConfig::default(),
        safety: SafetyConfig::default(),
        out,
        mcap,
        rt_priority: a.rt_priority,
        action_noise: a.noise.noise()?,
        hold: match a.command_hold {
            HoldArg::Linear => HoldMode::Linear,
            HoldArg::Zero => HoldMode::Zero,
        },
        view: None,
        hardware: None,
    })
}

/// The session's controls: Ctrl-C stops it; `watch_peers` when the stages
/// are separate processes. Without the operator console (`line_keys`), on a
/// terminal `c` + Enter re-calibrates the wrist.
fn session_control(watch_peers: bool, line_keys: bool) -> Result<Arc<SessionControl>> {
    let control = Arc::new(SessionControl {
        watch_peers,
        ..SessionControl::default()
    });
    let c = control.clone();
    ctrlc::set_handler(move || {
        if c.stop.swap(true, Ordering::Relaxed) {
            std::process::exit(130);
        }
        eprintln!("stopping: finishing the session (Ctrl-C again to abort)");
    })
    .context("installing the Ctrl-C handler")?;
    if line_keys && std::io::stdin().is_terminal() {
        eprintln!("type c + Enter to re-calibrate the wrist (hand still, where the robot is)");
        let c = control.clone();
        std::thread::spawn(move || {
            for line in std::io::stdin().lines().map_while(Result::ok) {
                if line.trim() == "c" {
                    c.recalibrate.store(true, Ordering::Relaxed);
                    eprintln!("re-calibrating on the next live frame");
                }
            }
        });
    }
    Ok(control)
}

/// Runs `dexbridge teleop`: on a live session's terminal, under the
/// operator console.
pub fn run_teleop(args: TeleopArgs) -> Result<()> {
    let mut cfg = session_config(&args.session, args.output.out, args.output.mcap)?;
    cfg.view = args.view.addr()?;
    cfg.hardware = args.hardware.config(cfg.fast, cfg.spec.kind)?;
    // The console is for a person at a live session's terminal; piped or
    // JSON output and --fast runs keep plain lines.
    let show_console = !args.output.json && !cfg.fast && console::on_a_terminal();
    let control = session_control(false, !show_console)?;
    let report = match show_console {
        true => console::run(&cfg, &control, || run_session(&cfg, &control))??,
        false => run_session(&cfg, &control)?,
    };
    if args.output.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.text());
    }
    Ok(())
}

/// Runs `dexbridge node <stage>`.
pub fn run_node(args: NodeArgs) -> Result<()> {
    let out = args.output;
    if (out.out.is_some() || out.mcap.is_some()) && args.stage != StageArg::Recorder {
        bail!("--out and --mcap belong to the recorder stage");
    }
    if args.view.is_some() && args.stage != StageArg::Sim {
        bail!("--view belongs to the sim stage");
    }
    if args.hardware.hardware.is_some() && args.stage != StageArg::Sim {
        bail!("--hardware belongs to the sim stage");
    }
    let mut cfg = session_config(&args.session, out.out, out.mcap)?;
    cfg.view = ViewAddr::optional(args.view.as_deref()).map_err(anyhow::Error::msg)?;
    cfg.hardware = args.hardware.config(cfg.fast, cfg.spec.kind)?;
    let control = session_control(true, true)?;
    let stop = &*control;
    if let Ok(n @ 1..) = ShmNode::clean_dead_nodes() {
        tracing::info!("cleaned the shared-memory resources of {n} dead nodes");
    }
    let (report, latency, text) = match args.stage {
        StageArg::Source => {
            let r = stages::run_source(&cfg, stop).context("source stage")?;
            (
                serde_json::to_value(&r)?,
                r.latency.clone(),
                r.source.clone(),
            )
        }
        StageArg::Retarget => {
            let r = stages::run_retarget(&cfg, stop).context("retarget stage")?;
            (
                serde_json::to_value(&r)?,
                r.latency.clone(),
                format!("{} commands", r.commands),
            )
        }
        StageArg::Sim => {
            let r = run_sim_with_view(&cfg, stop)?;
            let text = format!(
                "{} episodes, {} solved, {} steps",
                r.episodes, r.successes, r.steps
            );
            (serde_json::to_value(&r)?, r.latency.clone(), text)
        }
        StageArg::Recorder => {
            let r = stages::run_recorder(&cfg, stop).context("recorder stage")?;
            let solved = r.episodes.iter().filter(|e| e.success).count();
            let text = format!("{} episodes recorded, {solved} solved", r.episodes.len());
            (serde_json::to_value(&r)?, r.latency.clone(), text)
        }
    };
    let json = serde_json::json!({ "report": report, "latency": latency.summaries() });
    let text = format!("{text}\n{}", latency.table());
    if out.json {
        println!("{}", serde_json::to_string_pretty(&json)?);
    } else {
        print!("{text}");
    }
    Ok(())
}

/// The sim stage of `dexbridge node sim`, with the live view beside it in
/// this process when `cfg` asks for one.
fn run_sim_with_view(cfg: &SessionConfig, control: &SessionControl) -> Result<stages::SimReport> {
    let (viewer, cfg) = start_view(cfg);
    std::thread::scope(|s| {
        let view = viewer.map(|v| s.spawn(|| stages::view::run_view(&cfg, control, v)));
        let sim = stages::run_sim(&cfg, control).context("sim stage");
        // The session is over whatever ended it: the view stops too.
        control.stop.store(true, Ordering::Relaxed);
        match view.map(|v| v.join()) {
            Some(Ok(Err(e))) => tracing::warn!("view stage: {e:#}"),
            Some(Err(_)) => tracing::warn!("view stage: its thread panicked"),
            _ => {}
        }
        sim
    })
}
