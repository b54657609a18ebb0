//! The four stage loops of a teleop session. Each makes its own iceoryx2
//! node and ports, so a stage runs the same as a thread of `teleop` or as
//! its own process (`dexbridge node <stage>`), and returns its report.
//!
//! Start-up order is carried by the services themselves: the simulator
//! waits until the source, retargeter and recorder have subscribed to its
//! steps, and the source releases no frame before the first episode reset,
//! so nothing is published before its readers exist.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use dexbridge_bridge::clock::{now_ns, sleep_until_ns};
use dexbridge_bridge::hold::{self, TimedTargets};
use dexbridge_bridge::kinematics::RobotModel;
use dexbridge_bridge::latency::LatencySet;
use dexbridge_bridge::mcap_log::{McapLog, SceneSpec};
use dexbridge_bridge::retarget::{RetargetStats, Retargeter};
use dexbridge_bridge::robot::ACTION_DIM;
use dexbridge_bridge::safety::{CommandView, GateState, SafetyGate};
use dexbridge_bridge::shm::payload::*;
use dexbridge_bridge::shm::{CommandMsg, FrameMsg, HandMsg, ShmNode, StepMsg, Topic};
use dexbridge_bridge::source::{self, FrameSource, Poll};
use dexbridge_bridge::tracking::{DropCounts, FrameValidator, ValidationStats, ValidatorConfig};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::Serialize;

use super::{SessionConfig, SessionControl, SourceSpec, VirtualOperator};
use crate::expert::{episode_seed, step_with_noise, NoiseProcess};
use crate::record::{env_args, EpisodeCollector};
use crate::sim::task::{BOX_SIDE, CUBE_SIDE};
use crate::sim::{Env, Observation, SimError, TaskKind, CONTROL_DT, URDF};
use crate::train::eval::FailureMode;
use dexbridge_datasets::{Recorder, Source};

/// The retargeter calibrates on the first frame at least this long after an
/// episode reset: the operator's hand is still then (the virtual operator
/// holds from [`super::operator::RETURN_S`] to [`super::operator::START_S`]).
pub const CALIBRATION_DELAY_S: f64 = 0.25;

/// Subscribers the simulator waits for on its steps (source, retarget, recorder).
pub const STEP_SUBSCRIBERS: usize = 3;

/// How long the simulator waits for the other stages to subscribe.
pub const STARTUP_TIMEOUT: Duration = Duration::from_secs(30);

/// In lock-step, how long the simulator waits for the tick of a step before
/// stepping anyway (the tracking then ages and the robot holds). Only a
/// dead or stuck source stage takes this long: on a loaded machine a live
/// one can take hundreds of milliseconds, and stepping without its tick
/// would make the session depend on timing.
pub const LOCKSTEP_TIMEOUT: Duration = Duration::from_secs(10);

const DT: f64 = CONTROL_DT as f64;

/// Whether a command's hand was tracked (neither frozen nor lost).
fn live(c: &CommandMsg) -> bool {
    c.flags & (CMD_HAND_STALE | CMD_HAND_LOST) == 0
}

/// A command's targets at its frame's capture time.
fn timed(c: &CommandMsg) -> TimedTargets {
    TimedTargets {
        targets: c.targets,
        time_s: c.frame.capture_time_s,
    }
}

fn seconds(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

/// The validator settings of a session: a hand frozen for as long as the
/// safety gate tolerates old tracking counts as stale.
pub fn validator_config(cfg: &SessionConfig) -> ValidatorConfig {
    ValidatorConfig {
        stale_after_s: cfg.safety.max_age_s,
        ..cfg.validator
    }
}

/// Raises the calling stage thread to the session's real-time priority,
/// if one was asked for; without the privilege it says so and goes on.
fn realtime(cfg: &SessionConfig, stage: &str) {
    if cfg.rt_priority > 0 {
        if let Err(e) = dexbridge_bridge::clock::set_realtime_priority(cfg.rt_priority) {
            tracing::warn!(
                "{stage}: no real-time priority {} ({e}); running at normal priority",
                cfg.rt_priority
            );
        }
    }
}

/// Opens the session's frame source.
pub fn open_source(cfg: &SessionConfig) -> Result<Box<dyn FrameSource>> {
    Ok(match &cfg.source {
        SourceSpec::Synthetic => Box::new(VirtualOperator::new(
            cfg.spec.clone(),
            super::OperatorConfig {
                side: cfg.side,
                ..cfg.operator
            },
            cfg.retarget.clone(),
        )),
        SourceSpec::Jsonl(p) => Box::new(source::jsonl::JsonlSource::open(p)?),
        SourceSpec::Mcap(p) => Box::new(source::mcap::McapSource::open(p)?),
        SourceSpec::Zenoh { key, config } => {
            let c = source::zenoh::session_config(config.as_deref())?;
            Box::new(source::zenoh::ZenohSource::open(key, c)?)
        }
    })
}

/// What the source stage saw.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SourceReport {
    /// The source.
    pub source: String,
    /// Validator totals (decode errors included).
    pub frames: ValidationStats,
    /// Frames the source itself skipped before decoding, by reason.
    pub skipped_by_source: DropCounts,
    /// Whether the source ran out.
    pub exhausted: bool,
    /// Latency histograms of this stage.
    #[serde(skip)]
    pub latency: LatencySet,
}

/// The source stage: frames in, validated [`FrameMsg`]s out.
pub fn run_source(cfg: &SessionConfig, control: &SessionControl) -> Result<SourceReport> {
    let node = ShmNode::new(&cfg.session, "source")?;
    realtime(cfg, "source");
    let steps = node.subscriber::<StepMsg>(Topic::Steps)?;
    let frames = node.publisher::<FrameMsg>(Topic::Frames)?;
    let mut src = open_source(cfg)?;
    let mut validator = FrameValidator::new(validator_config(cfg));
    let mut report = SourceReport {
        source: src.describe(),
        ..Default::default()
    };
    let mut seq = 0u64;
    let mut started = false;
    let mut sim_now: Option<f64> = None;
    // The newest step message seen: a tick acknowledges it.
    let mut last_step_seq = 0u64;
    let mut last_warn = Instant::now() - Duration::from_secs(10);
    let publish = |seq: &mut u64, mut msg: FrameMsg| -> Result<()> {
        *seq += 1;
        msg.seq = *seq;
        msg.published_ns = now_ns();
        frames.send(msg)?;
        Ok(())
    };
    'session: while !control.stop.load(Ordering::Relaxed) {
        let mut ticked = false;
        while let Some(s) = steps.recv()? {
            last_step_seq = s.seq;
            src.on_step(&s);
            if s.kind == STEP_END {
                break 'session;
            }
            started = true;
            sim_now = Some(s.session_time_s);
            ticked = true;
        }
        if !started {
            steps.wait(Duration::from_millis(20))?;
            continue;
        }
        let now_s = if cfg.fast {
            match sim_now {
                Some(t) => t,
                None => continue,
            }
        } else {
            seconds(now_ns())
        };
        // Release every frame due by now.
        loop {
            match src.poll(now_s, Duration::from_millis(5))? {
                Poll::Frame(incoming) => {
                    let received_ns = incoming.received_ns;
                    let due = incoming.due_s;
                    match validator.push_decoded(incoming.decoded) {
                        Ok(acc) => {
                            let status = acc.status(cfg.side);
                            let msg = FrameMsg {
                                source_seq: acc.frame.seq,
                                capture_time_s: acc.frame.capture_time_s,
                                session_time_s: match (cfg.fast, due) {
                                    (true, Some(d)) => d,
                                    _ => seconds(received_ns),
                                },
                                received_ns,
                                head: std::array::from_fn(|i| acc.frame.head.as_slice()[i]),
                                hand: HandMsg::new(acc.frame.hand(cfg.side), status),
                                ..FrameMsg::EMPTY
                            };
                            publish(&mut seq, msg)?;
                            report.latency.record_between(
                                "source.decode_validate",
                                received_ns,
                                now_ns(),
                            );
                        }
                        Err(reason) => {
                            if last_warn.elapsed() > Duration::from_secs(1) {
                                tracing::warn!("dropped a frame: {reason}");
                                last_warn = Instant::now();
                            }
                        }
                    }
                }
                Poll::Idle => break,
                Poll::End => {
                    report.exhausted = true;
                    publish(
                        &mut seq,
                        FrameMsg {
                            flags: FRAME_END,
                            session_time_s: now_s,
                            ..FrameMsg::EMPTY
                        },
                    )?;
                    break 'session;
                }
            }
            if !cfg.fast {
                break;
            }
        }
        if cfg.fast {
            if ticked {
                publish(
                    &mut seq,
                    FrameMsg {
                        flags: FRAME_TICK,
                        // Every frame due by `now_s` was released after the
                        // source saw step message `last_step_seq`.
                        source_seq: last_step_seq,
                        session_time_s: now_s,
                        ..FrameMsg::EMPTY
                    },
                )?;
            }
            steps.wait(Duration::from_millis(20))?;
        } else if !matches!(cfg.source, SourceSpec::Zenoh { .. }) {
            std::thread::sleep(Duration::from_micros(500));
        }
    }
    report.frames = *validator.stats();
    report.skipped_by_source = src.decode_drops();
    Ok(report)
}

/// What the retarget stage did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RetargetReport {
    /// Retargeter counters.
    pub retarget: RetargetStats,
    /// Commands published.
    pub commands: u64,
    /// Frames without the operator hand.
    pub hand_lost: u64,
    /// Latency histograms of this stage.
    #[serde(skip)]
    pub latency: LatencySet,
}

/// The retarget stage: [`FrameMsg`]s in, [`CommandMsg`]s out.
pub fn run_retarget(cfg: &SessionConfig, control: &SessionControl) -> Result<RetargetReport> {
    let node = ShmNode::new(&cfg.session, "retarget")?;
    realtime(cfg, "retarget");
    let frames = node.subscriber::<FrameMsg>(Topic::Frames)?;
    let steps = node.subscriber::<StepMsg>(Topic::Steps)?;
    let commands = node.publisher::<CommandMsg>(Topic::Commands)?;
    let model = RobotModel::embedded().context("loading the robot model")?;
    let mut rt = Retargeter::new(cfg.retarget.clone(), cfg.method, cfg.side, &model)?;
    let mut report = RetargetReport::default();
    let mut episode = 0u64;
    // (episode, robot configuration, reset time) awaiting a calibration frame.
    let mut pending: Option<(u64, [f32; ACTION_DIM], f64)> = None;
    let mut targets = [0.0f32; ACTION_DIM];
    // The robot's configuration after the newest step (for re-calibration).
    let mut robot = [0.0f32; ACTION_DIM];
    let mut seq = 0u64;
    'session: while !control.stop.load(Ordering::Relaxed) {
        while let Some(s) = steps.recv()? {
            match s.kind {
                STEP_END => break 'session,
                STEP_RESET => {
                    rt.reset();
                    let q = joint_positions(s.obs()).unwrap_or([0.0; ACTION_DIM]);
                    targets = q;
                    robot = q;
                    pending = Some((s.episode, q, s.session_time_s));
                }
                _ => {
                    if let Some(q) = joint_positions(s.next_obs()) {
                        robot = q;
                    }
                }
            }
        }
        // One frame at a time, steps first: an episode reset published
        // before a frame is always seen before it.
        let Some(f) = frames.recv()? else {
            frames.wait(Duration::from_millis(10))?;
            continue;
        };
        {
            let received = now_ns();
            report
                .latency
                .record_between("hop.frames", f.published_ns, received);
            let mut flags = 0;
            if f.flags & (FRAME_TICK | FRAME_END) != 0 {
                flags |= if f.flags & FRAME_END != 0 {
                    CMD_END
                } else {
                    CMD_TICK
                };
            } else {
                match f.hand.hand() {
                    None => {
                        report.hand_lost += 1;
                        flags |= CMD_HAND_LOST;
                    }
                    Some(hand) => {
                        if f.hand.is_stale() {
                            flags |= CMD_HAND_STALE;
                        }
                        if let Some((ep, q, reset_s)) = pending {
                            if f.session_time_s >= reset_s + CALIBRATION_DELAY_S
                                && !f.hand.is_stale()
                            {
                                rt.calibrate(&hand, &q, f.capture_time_s);
                                episode = ep;
                                pending = None;
                            }
                        }
                        if rt.calibration().is_some()
                            && pending.is_none()
                            && !f.hand.is_stale()
                            && control.recalibrate.swap(false, Ordering::Relaxed)
                        {
                            // The operator's hand now maps to where the robot is now.
                            rt.calibrate(&hand, &robot, f.capture_time_s);
                            tracing::info!("re-calibrated on frame {}", f.source_seq);
                        }
                        if rt.calibration().is_some() && pending.is_none() {
                            let t0 = now_ns();
                            match rt.retarget(&hand, f.capture_time_s) {
                                Ok(t) => targets = t,
                                Err(e) => tracing::debug!("retarget: {e}"),
                            }
                            report
                                .latency
                                .record_between("retarget.compute", t0, now_ns());
                        }
                    }
                }
                if rt.calibration().is_some() && pending.is_none() {
                    flags |= CMD_CALIBRATED;
                }
            }
            seq += 1;
            let published_ns = now_ns();
            commands.send(CommandMsg {
                seq,
                episode,
                published_ns,
                flags,
                targets,
                frame: f,
                ..CommandMsg::EMPTY
            })?;
            report.commands += 1;
            if flags & (CMD_TICK | CMD_END) == 0 {
                report.latency.record_between(
                    "frame_received_to_command_published",
                    f.received_ns,
                    published_ns,
                );
            }
            if flags & CMD_END != 0 {
                break 'session;
            }
        }
    }
    report.retarget = rt.stats();
    Ok(report)
}

/// What the simulator stage did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SimReport {
    /// Episodes completed (done by success, failure or time-out).
    pub episodes: u64,
    /// Of those, solved.
    pub successes: u64,
    /// Control steps taken.
    pub steps: u64,
    /// Steps on which the robot held (stale or missing tracking).
    pub hold_steps: u64,
    /// Steps spent recovering after a hold.
    pub recovering_steps: u64,
    /// Steps that started more than a period late.
    pub overruns: u64,
    /// An episode in progress when the session ended, discarded.
    pub discarded_episode: bool,
    /// Why the session ended early, if it did.
    pub ended_early: Option<String>,
    /// Latency histograms of this stage.
    #[serde(skip)]
    pub latency: LatencySet,
}

/// The simulator stage: commands in, one [`StepMsg`] per 10 ms step out.
pub fn run_sim(cfg: &SessionConfig, control: &SessionControl) -> Result<SimReport> {
    let node = ShmNode::new(&cfg.session, "sim")?;
    realtime(cfg, "sim");
    let commands = node.subscriber::<CommandMsg>(Topic::Commands)?;
    let steps = node.publisher::<StepMsg>(Topic::Steps)?;
    let mut env = Env::new(cfg.spec.clone(), URDF).context("building the simulator")?;
    let limits = env.action_limits().map(|l| (l[0], l[1]));
    let mut report = SimReport::default();

    let waited = Instant::now();
    while steps.subscriber_count() < STEP_SUBSCRIBERS {
        if control.stop.load(Ordering::Relaxed) {
            return Ok(report);
        }
        if waited.elapsed() > STARTUP_TIMEOUT {
            bail!(
                "session `{}`: only {} of the {STEP_SUBSCRIBERS} stages (source, retarget, recorder) started within {}s",
                cfg.session,
                steps.subscriber_count(),
                STARTUP_TIMEOUT.as_secs()
            );
        }
        std::thread::sleep(Duration::from_millis(5));
    }

    let period_ns = (DT * 1e9) as u64;
    let mut seq = 0u64;
    // Numbers, stamps and sends a step message; returns it as sent.
    let publish = |seq: &mut u64, mut msg: StepMsg| -> Result<StepMsg> {
        *seq += 1;
        msg.seq = *seq;
        msg.published_ns = now_ns();
        steps.send(msg)?;
        Ok(msg)
    };
    let mut sim_time = 0.0f64;
    let mut deadline = now_ns() + period_ns;
    let mut latest: Option<CommandMsg> = None;
    // The command before `latest` in its episode, live: the first-order hold's other point.
    let mut previous: Option<TimedTargets> = None;
    let mut newest: Option<CommandMsg> = None;
    // Lock-step: the newest step message the source acknowledged with a tick.
    let mut acked = 0u64;
    let mut source_ended = false;
    let session_time = |sim_time: f64| {
        if cfg.fast {
            sim_time
        } else {
            seconds(now_ns())
        }
    };

    'episodes: for ep in 0..cfg.episodes as u64 {
        let seed = episode_seed(cfg.seed, ep as usize);
        let obs = env.reset(seed)?;
        let flat = obs.flat_all();
        let state = env.state();
        let home = obs.joint_positions();
        let mut gate = SafetyGate::new(cfg.safety, limits, home);
        let mut noise =
            (!cfg.action_noise.is_zero()).then(|| NoiseProcess::new(cfg.action_noise, seed));
        let mut reset = StepMsg {
            episode: ep,
            episode_seed: seed,
            kind: STEP_RESET,
            sim_time_s: sim_time,
            session_time_s: session_time(sim_time),
            ..StepMsg::EMPTY
        };
        fill(&mut reset, &flat, &flat, &state);
        publish(&mut seq, reset)?;
        deadline = deadline.max(now_ns());
        let mut obs_flat = flat;

        loop {
            // Wait for the step's moment: its deadline (live) or its tick (lock-step).
            let wait_from = Instant::now();
            loop {
                if control.stop.load(Ordering::Relaxed) {
                    report.ended_early = Some("interrupted".into());
                    break 'episodes;
                }
                let now = now_ns();
                let ready = if cfg.fast {
                    acked >= seq || source_ended || wait_from.elapsed() > LOCKSTEP_TIMEOUT
                } else {
                    now + 150_000 >= deadline
                };
                if ready {
                    break;
                }
                let timeout = if cfg.fast {
                    Duration::from_millis(5)
                } else {
                    Duration::from_nanos(deadline.saturating_sub(now + 150_000))
                };
                commands.wait(timeout)?;
                while let Some(c) = commands.recv()? {
                    report
                        .latency
                        .record_between("hop.commands", c.published_ns, now_ns());
                    if c.flags & CMD_TICK != 0 {
                        acked = acked.max(c.frame.source_seq);
                    }
                    if c.flags & CMD_END != 0 {
                        source_ended = true;
                    } else if c.flags & CMD_TICK == 0 {
                        newest = Some(c);
                        if c.episode == ep && c.flags & CMD_CALIBRATED != 0 {
                            previous = latest.filter(live).map(|p| timed(&p));
                            latest = Some(c);
                        }
                    }
                }
            }
            if !cfg.fast {
                sleep_until_ns(deadline);
            }
            let start = now_ns();
            if !cfg.fast {
                report
                    .latency
                    .record_between("loop.jitter", deadline, start);
                if start > deadline + period_ns {
                    report.overruns += 1;
                }
            }
            let now_s = session_time(sim_time);
            let held = latest.as_ref().filter(|c| c.episode == ep).map(|c| {
                let age_s = now_s - c.frame.session_time_s;
                let prev = previous.as_ref().filter(|_| live(c));
                (
                    hold::sample(cfg.hold, prev, &timed(c), age_s),
                    age_s,
                    !live(c),
                )
            });
            let view = held.as_ref().map(|(targets, age_s, stale)| CommandView {
                targets,
                age_s: *age_s,
                stale: *stale,
            });
            let action = gate.step(view, CONTROL_DT);
            let state = env.state();
            // With DART noise the label is the clean command as the
            // simulator would have applied it from this state.
            let (step, label) = match step_with_noise(&mut env, action, noise.as_mut()) {
                Ok(done) => done,
                Err(SimError::Diverged { step, what }) => {
                    // The episode ends here as a failure; the session goes on.
                    tracing::warn!("episode {ep}: physics diverged at step {step}: {what}");
                    let mut msg = StepMsg {
                        episode: ep,
                        episode_seed: seed,
                        step: step as u64,
                        kind: STEP_STEP,
                        flags: STEP_DONE | STEP_DIVERGED,
                        deadline_ns: deadline,
                        applied_ns: now_ns(),
                        sim_time_s: sim_time,
                        session_time_s: session_time(sim_time),
                        action,
                        command: newest.unwrap_or(CommandMsg::EMPTY),
                        ..StepMsg::EMPTY
                    };
                    fill(&mut msg, &obs_flat, &obs_flat, &state);
                    publish(&mut seq, msg)?;
                    deadline += period_ns;
                    report.episodes += 1;
                    break;
                }
                Err(e) => return Err(e).context("stepping the simulator"),
            };
            let applied_ns = now_ns();
            sim_time += DT;
            report.steps += 1;
            let mut flags = 0;
            match gate.state() {
                GateState::Holding => {
                    flags |= STEP_HOLD;
                    report.hold_steps += 1;
                }
                GateState::Recovering => {
                    flags |= STEP_RECOVERING;
                    report.recovering_steps += 1;
                }
                GateState::Following => {}
            }
            if step.done {
                flags |= STEP_DONE;
            }
            if step.info.progress.success {
                flags |= STEP_SUCCESS;
            }
            if step.info.timed_out {
                flags |= STEP_TIMED_OUT;
            }
            let next_flat = step.obs.flat_all();
            let mut msg = StepMsg {
                episode: ep,
                episode_seed: seed,
                step: step.info.step as u64,
                kind: STEP_STEP,
                flags,
                deadline_ns: deadline,
                applied_ns,
                sim_time_s: sim_time,
                session_time_s: session_time(sim_time),
                reward: step.reward,
                cube_height: step.info.cube_height,
                action: label,
                // The newest frame's command, used or not (before calibration
                // it is not), so the record and the log hold every frame.
                command: newest.unwrap_or(CommandMsg::EMPTY),
                ..StepMsg::EMPTY
            };
            fill(&mut msg, &obs_flat, &next_flat, &state);
            let msg = publish(&mut seq, msg)?;
            if let Some(c) = &latest {
                report.latency.record_between(
                    "command_published_to_applied",
                    c.published_ns,
                    applied_ns,
                );
                report.latency.record_between(
                    "end_to_end.frame_received_to_state_published",
                    c.frame.received_ns,
                    msg.published_ns,
                );
            }
            report
                .latency
                .record_between("sim.step_compute", start, applied_ns);
            obs_flat = next_flat;
            deadline += period_ns;
            if step.done {
                report.episodes += 1;
                report.successes += step.info.progress.success as u64;
                break;
            }
        }
        latest = None;
        previous = None;
        newest = None;
        if source_ended {
            // A finished recording: the episode it was in ran to its end
            // (the robot held once tracking aged); start no other.
            report.ended_early = Some("the source ended".into());
            break;
        }
    }
    if report.ended_early.as_deref() == Some("interrupted") {
        report.discarded_episode = true;
    }
    publish(
        &mut seq,
        StepMsg {
            kind: STEP_END,
            ..StepMsg::EMPTY
        },
    )?;
    Ok(report)
}

/// The 21 joint positions of a flat observation ([`Observation::flat_all`]
/// order), as the step messages carry it.
fn joint_positions(flat: &[f32]) -> Option<[f32; ACTION_DIM]> {
    Observation::from_flat_all(flat).map(|o| o.joint_positions())
}

fn fill(msg: &mut StepMsg, obs: &[f32], next: &[f32], state: &[f32]) {
    let n = obs.len().min(OBS_CAPACITY);
    msg.obs[..n].copy_from_slice(&obs[..n]);
    msg.next_obs[..n].copy_from_slice(&next[..n.min(next.len())]);
    msg.obs_len = n as u32;
    let m = state.len().min(STATE_CAPACITY);
    msg.state[..m].copy_from_slice(&state[..m]);
    msg.state_len = m as u32;
}

/// One recorded episode's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeSummary {
    /// Episode index in the session.
    pub episode: u64,
    /// Its seed.
    pub seed: u64,
    /// Solved.
    pub success: bool,
    /// Ended because the physics diverged (tagged `failure:diverged`).
    pub diverged: bool,
    /// Steps.
    pub steps: u64,
    /// Steps held.
    pub hold_steps: u64,
    /// Demo number in the dataset, when recorded.
    pub demo: Option<u64>,
}

/// What the recorder stage wrote.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RecorderReport {
    /// Finished episodes, in order.
    pub episodes: Vec<EpisodeSummary>,
    /// Step messages missed (the episodes they were in were discarded).
    pub missed_steps: u64,
    /// Messages written to the MCAP log, when one was asked for.
    pub mcap_messages: Option<u64>,
    /// Latency histograms of this stage.
    #[serde(skip)]
    pub latency: LatencySet,
}

struct Recording {
    episode: u64,
    seed: u64,
    steps: EpisodeCollector,
    holds: u64,
}

/// The recorder stage: [`StepMsg`]s in, finished episodes appended to the
/// dataset (never a half episode: one is written only when its last step
/// arrived, through the datasets crate's crash-safe append).
pub fn run_recorder(cfg: &SessionConfig, control: &SessionControl) -> Result<RecorderReport> {
    let node = ShmNode::new(&cfg.session, "recorder")?;
    let steps = node.subscriber::<StepMsg>(Topic::Steps)?;
    let mut log = match &cfg.mcap {
        Some(p) => Some(SessionLog::open(cfg, p)?),
        None => None,
    };
    let env = Env::new(cfg.spec.clone(), URDF).context("building the simulator")?;
    let mut dataset = match &cfg.out {
        Some(p) => {
            let mut args = env_args(&env);
            args.env_kwargs.extra.insert(
                "tracking_layout".into(),
                format!(
                    "operator {} hand as sent: present, has_forearm, status (0 absent, 1 live, 2 stale), frozen_s, \
wrist 4x4 (16, column-major, native Y-up world), 24 finger joints 4x4 wrist-local (384), 2 forearm joints 4x4 (32)",
                    cfg.side
                )
                .into(),
            );
            Some(
                Recorder::open_or_create(p, args)
                    .with_context(|| format!("opening dataset {}", p.display()))?,
            )
        }
        None => None,
    };
    let operator = cfg.source.operator_name();
    let mut report = RecorderReport::default();
    let mut current: Option<Recording> = None;
    let mut last_seq = 0u64;
    let mut stop_seen: Option<Instant> = None;
    'session: loop {
        if control.stop.load(Ordering::Relaxed) {
            // The simulator ends the session with STEP_END; don't wait forever for it.
            let since = *stop_seen.get_or_insert_with(Instant::now);
            if since.elapsed() > Duration::from_secs(2) {
                break;
            }
        }
        steps.wait(Duration::from_millis(20))?;
        while let Some(s) = steps.recv()? {
            report
                .latency
                .record_between("hop.steps", s.published_ns, now_ns());
            if let Some(l) = log.as_mut() {
                l.step(&s)?;
            }
            if last_seq != 0 && s.seq != last_seq + 1 {
                let missed = s.seq.saturating_sub(last_seq + 1);
                report.missed_steps += missed;
                if let Some(r) = current.take() {
                    tracing::error!(
                        "recorder missed {missed} step messages; episode {} is discarded",
                        r.episode
                    );
                }
            }
            last_seq = s.seq;
            match s.kind {
                STEP_END => break 'session,
                STEP_RESET => {
                    let mut steps = EpisodeCollector::new();
                    if !cfg.action_noise.is_zero() {
                        steps.tag(cfg.action_noise.tag());
                    }
                    current = Some(Recording {
                        episode: s.episode,
                        seed: s.episode_seed,
                        steps,
                        holds: 0,
                    })
                }
                _ => {
                    let Some(r) = current.as_mut().filter(|r| r.episode == s.episode) else {
                        continue;
                    };
                    let hold = s.flags & STEP_HOLD != 0;
                    r.holds += hold as u64;
                    let stale = s.command.flags & (CMD_HAND_STALE | CMD_HAND_LOST) != 0
                        || s.command.seq == 0;
                    let row = s.command.frame.hand.to_row();
                    r.steps.push_flat(
                        s.obs(),
                        s.next_obs(),
                        s.state(),
                        &s.action,
                        s.reward,
                        s.flags & STEP_DONE != 0,
                        Some(&row),
                        &[
                            ("tracking_stale", stale as u8),
                            ("safety_hold", hold as u8),
                            ("safety_recovering", (s.flags & STEP_RECOVERING != 0) as u8),
                        ],
                    );
                    if s.flags & STEP_DONE != 0 {
                        let Some(mut r) = current.take() else {
                            continue;
                        };
                        let success = s.flags & STEP_SUCCESS != 0;
                        let diverged = s.flags & STEP_DIVERGED != 0;
                        if diverged {
                            r.steps.tag(FailureMode::Diverged.tag());
                        }
                        let steps_n = r.steps.len() as u64;
                        let ep = r.steps.finish(success, Source::Teleop, r.seed, &operator);
                        let demo = match (dataset.as_mut(), ep) {
                            (Some(d), Some(ep)) => {
                                Some(d.append(&ep).context("recording an episode")?)
                            }
                            _ => None,
                        };
                        tracing::info!(
                            "episode {}: {} in {steps_n} steps ({} held)",
                            r.episode,
                            match (success, diverged) {
                                (true, _) => "success",
                                (false, true) => "failure (physics diverged)",
                                (false, false) => "failure",
                            },
                            r.holds
                        );
                        report.episodes.push(EpisodeSummary {
                            episode: r.episode,
                            seed: r.seed,
                            success,
                            diverged,
                            steps: steps_n,
                            hold_steps: r.holds,
                            demo,
                        });
                    }
                }
            }
        }
    }
    if let Some(r) = current {
        tracing::warn!("episode {} was not finished; it is not recorded", r.episode);
    }
    if let Some(l) = log {
        let summary = l.finish()?;
        report.mcap_messages = Some(summary.messages.values().sum());
    }
    Ok(report)
}

/// The MCAP session log of the recorder: every step with the robot's link
/// poses and the cube, and the frame and command that drove it (each logged
/// once, when the first step using it arrives: the steps queue never drops,
/// so the log is complete even in a `--fast` session; a frame superseded
/// before any step used it is not logged).
struct SessionLog {
    log: McapLog,
    model: RobotModel,
    link_names: Vec<String>,
    last_frame: u64,
    last_command: u64,
}

impl SessionLog {
    fn open(cfg: &SessionConfig, path: &std::path::Path) -> Result<Self> {
        let half = BOX_SIDE / 2.0;
        let spec = &cfg.spec;
        let scene = SceneSpec {
            boxes: spec.boxes.iter().map(|c| (*c, [BOX_SIDE; 3])).collect(),
            cube_size: CUBE_SIDE,
            target_region: (spec.kind == TaskKind::PickPlace && spec.boxes.len() > 1).then(|| {
                let b = spec.boxes[1];
                ([b[0] - half, b[0] + half], [b[1] - half, b[1] + half])
            }),
            target_z: spec.boxes.last().map_or(0.0, |b| b[2] + half),
        };
        let model = RobotModel::embedded().context("loading the robot model")?;
        let link_names = model.links().iter().map(|l| l.name.clone()).collect();
        Ok(SessionLog {
            log: McapLog::create(path, scene, cfg.side)?,
            model,
            link_names,
            last_frame: 0,
            last_command: 0,
        })
    }

    fn step(&mut self, s: &StepMsg) -> Result<()> {
        if s.kind == STEP_END {
            return Ok(());
        }
        let c = &s.command;
        if c.seq != 0 && c.frame.seq > self.last_frame {
            self.last_frame = c.frame.seq;
            self.log.frame(&c.frame)?;
        }
        if c.seq > self.last_command {
            self.last_command = c.seq;
            self.log.command(c)?;
        }
        let o = if s.kind == STEP_RESET {
            s.obs()
        } else {
            s.next_obs()
        };
        let Some(q) = joint_positions(o) else {
            return Ok(());
        };
        let a: [f64; ACTION_DIM] = q.map(f64::from);
        let poses = self
            .model
            .link_poses(&self.model.full_joint_positions(&a))?;
        let links: Vec<(&str, Isometry3<f64>)> = self
            .link_names
            .iter()
            .map(String::as_str)
            .zip(poses)
            .collect();
        // The cube's pose follows the robot's positions and velocities in the state.
        let st = s.state();
        let nd = (st.len().saturating_sub(3 + 4 + 6 + ACTION_DIM)) / 2;
        let cube = match st.get(2 * nd..2 * nd + 7) {
            Some(c) => Isometry3::from_parts(
                Translation3::new(c[0] as f64, c[1] as f64, c[2] as f64),
                UnitQuaternion::from_quaternion(Quaternion::new(
                    c[3] as f64,
                    c[4] as f64,
                    c[5] as f64,
                    c[6] as f64,
                )),
            ),
            None => Isometry3::identity(),
        };
        self.log.step(s, &links, cube)?;
        Ok(())
    }

    fn finish(self) -> Result<dexbridge_bridge::mcap_log::McapSummary> {
        Ok(self.log.finish()?)
    }
}
