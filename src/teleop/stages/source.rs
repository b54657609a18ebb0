//! The source stage: tracking frames in from the session's [`FrameSource`],
//! validated [`FrameMsg`]s out. It follows the simulator's steps to know
//! when the session starts and, in paced replay (`--fast`), which frames are
//! due by simulated time; after releasing those it publishes a clock tick
//! ([`FrameFlags::TICK`]) so the stages move in lock-step.
//!
//! As its own process (`dexbridge node source`) it publishes the frames to
//! the retarget stage; in `dexbridge teleop` the retarget stage runs in its
//! thread ([`run_source_and_retarget`]) and takes each frame as it is
//! validated, with no shared-memory hop (and no wake-up) between them.

use std::time::{Duration, Instant};

use anyhow::Result;
use dexbridge_bridge::clock::now_ns;
use dexbridge_bridge::latency::LatencySet;
use dexbridge_bridge::shm::{FaultCounts, FrameFlags, FrameMsg, HandMsg, StepKind, StepMsg, Topic};
use dexbridge_bridge::source::{self, FrameSource, Incoming, Poll};
use dexbridge_bridge::tracking::{DropCounts, FrameValidator, ValidationStats, ValidatorConfig};
use serde::Serialize;

use super::harness::{Flow, Harness, Inbox, Outbox, Scheduling};
use super::retarget::{FrameInput, RetargetReport, RetargetStage};
use super::seconds;
use crate::teleop::{OperatorConfig, SessionConfig, SessionControl, SourceSpec, VirtualOperator};

/// How long the stage sleeps for step messages when it has nothing due.
const STEP_WAIT: Duration = Duration::from_millis(20);
/// How long one poll of the frame source may wait.
const POLL_TIMEOUT: Duration = Duration::from_millis(5);
/// The pause between polls of a local live source (not zenoh, whose poll
/// already waits for data).
const LIVE_PAUSE: Duration = Duration::from_micros(500);
/// The shortest interval between two warnings about dropped frames.
const WARN_EVERY: Duration = Duration::from_secs(1);

/// The validator settings of a session: a hand frozen for as long as the
/// safety gate tolerates old tracking counts as stale.
pub fn validator_config(cfg: &SessionConfig) -> ValidatorConfig {
    ValidatorConfig {
        stale_after_s: cfg.safety.max_age_s,
        ..cfg.validator
    }
}

/// Opens the session's frame source.
pub fn open_source(cfg: &SessionConfig) -> Result<Box<dyn FrameSource>> {
    Ok(match &cfg.source {
        SourceSpec::Synthetic => Box::new(VirtualOperator::new(
            cfg.spec.clone(),
            OperatorConfig {
                side: cfg.side,
                ..cfg.operator
            },
            cfg.retarget.clone(),
        )),
        SourceSpec::Jsonl(p) => Box::new(source::jsonl::JsonlSource::open(p)?),
        SourceSpec::Mcap(p) => Box::new(source::mcap::McapSource::open(p)?),
        SourceSpec::Avp(addr) => Box::new(source::avp::AvpSource::open(addr)?),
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
    /// Times a live stream was lost and reconnected.
    pub reconnects: u64,
    /// Step messages read from shared memory and dropped, by fault.
    pub rejected: FaultCounts,
    /// Latency histograms of this stage.
    #[serde(skip)]
    pub latency: LatencySet,
}

/// The source stage: frames in, validated [`FrameMsg`]s out.
pub fn run_source(cfg: &SessionConfig, control: &SessionControl) -> Result<SourceReport> {
    let h = Harness::open(cfg, control, "source", Scheduling::Realtime)?;
    let frames = FrameSink::Published(Box::new(h.outbox(Topic::Frames)?));
    let mut stage = SourceStage::open(h, frames)?;
    stage.run()?;
    Ok(stage.finish().0)
}

/// The source and retarget stages in one thread: each validated frame is
/// retargeted as the source takes it and its command published, with no
/// frames topic between them (`dexbridge teleop`).
pub fn run_source_and_retarget(
    cfg: &SessionConfig,
    control: &SessionControl,
) -> Result<(SourceReport, RetargetReport)> {
    let rh = Harness::open(cfg, control, "retarget", Scheduling::Realtime)?;
    let retarget = RetargetStage::open(rh, FrameInput::Direct)?;
    let h = Harness::open(cfg, control, "source", Scheduling::Realtime)?;
    let frames = FrameSink::Retargeted {
        stage: Box::new(retarget),
        seq: 0,
    };
    let mut stage = SourceStage::open(h, frames)?;
    stage.run()?;
    let (source, retarget) = stage.finish();
    Ok((
        source,
        retarget.map_or_else(RetargetReport::default, |r| r.finish()),
    ))
}

/// Where the source stage's frames go.
enum FrameSink<'a> {
    /// To the frames topic.
    Published(Box<Outbox<FrameMsg>>),
    /// To the retarget stage in the same thread, numbered 1, 2, ... and
    /// stamped as a publication would be.
    Retargeted {
        stage: Box<RetargetStage<'a>>,
        seq: u64,
    },
}

impl FrameSink<'_> {
    /// Sends `msg` on.
    fn send(&mut self, mut msg: FrameMsg) -> Result<()> {
        match self {
            FrameSink::Published(out) => {
                out.send(msg)?;
            }
            FrameSink::Retargeted { stage, seq } => {
                *seq += 1;
                msg.seq = *seq;
                msg.published_ns = now_ns();
                // The session's end comes to the source too, which stops.
                if stage.follow_steps()? == Flow::Continue {
                    stage.take_frame(msg)?;
                }
            }
        }
        Ok(())
    }
}

/// The source stage's ports and state.
struct SourceStage<'a> {
    steps: Inbox<StepMsg>,
    frames: FrameSink<'a>,
    src: Box<dyn FrameSource>,
    validator: FrameValidator,
    report: SourceReport,
    /// Whether the first episode was reset (no frame is released before).
    started: bool,
    /// Session time of the newest step message.
    sim_now: Option<f64>,
    /// The newest step message seen: a tick acknowledges it.
    last_step_seq: u64,
    last_drop_warning: Instant,
    /// Last, so the node outlives the ports.
    h: Harness<'a>,
}

impl<'a> SourceStage<'a> {
    fn open(h: Harness<'a>, frames: FrameSink<'a>) -> Result<Self> {
        let steps = h.inbox(Topic::Steps, None)?;
        let src = open_source(h.cfg)?;
        Ok(SourceStage {
            steps,
            frames,
            validator: FrameValidator::new(validator_config(h.cfg)),
            report: SourceReport {
                source: src.describe(),
                ..Default::default()
            },
            src,
            started: false,
            sim_now: None,
            last_step_seq: 0,
            last_drop_warning: Instant::now() - 10 * WARN_EVERY,
            h,
        })
    }

    /// Releases frames until the simulator ends the session or a stop is
    /// requested; once the source is exhausted it only follows the steps.
    fn run(&mut self) -> Result<()> {
        while self.h.proceed()? {
            let Some(ticked) = self.follow_steps()? else {
                return Ok(());
            };
            if !self.started || self.report.exhausted {
                self.steps.wait(STEP_WAIT)?;
                continue;
            }
            let Some(now_s) = self.session_now() else {
                continue;
            };
            if self.release_due_frames(now_s)? == Flow::Continue {
                self.pace(ticked, now_s)?;
            }
        }
        Ok(())
    }

    /// Takes the queued step messages; returns whether any step arrived, or
    /// `None` once the simulator ended the session.
    fn follow_steps(&mut self) -> Result<Option<bool>> {
        let mut ticked = false;
        while let Some(s) = self.h.receive(&self.steps)? {
            self.last_step_seq = s.seq;
            self.src.on_step(&s);
            if s.kind() == Some(StepKind::End) {
                return Ok(None);
            }
            self.started = true;
            self.sim_now = Some(s.session_time_s);
            ticked = true;
        }
        Ok(Some(ticked))
    }

    /// The session time frames are due by: the simulator's time in paced
    /// replay, the monotonic clock otherwise.
    fn session_now(&self) -> Option<f64> {
        if self.h.cfg.fast {
            self.sim_now
        } else {
            Some(seconds(now_ns()))
        }
    }

    /// Publishes the frames due by `now_s` (in paced replay all of them,
    /// live at most one), or the end of the source.
    fn release_due_frames(&mut self, now_s: f64) -> Result<Flow> {
        loop {
            match self.src.poll(now_s, POLL_TIMEOUT)? {
                Poll::Frame(incoming) => self.validate_and_publish(*incoming)?,
                Poll::Idle => {
                    // A lost stream shows while no frames come.
                    self.share_counts();
                    return Ok(Flow::Continue);
                }
                Poll::End => {
                    self.report.exhausted = true;
                    self.publish_signal(FrameFlags::END, 0, now_s)?;
                    return Ok(Flow::End);
                }
            }
            if !self.h.cfg.fast {
                return Ok(Flow::Continue);
            }
        }
    }

    /// Validates one incoming frame and publishes it, or counts its drop.
    fn validate_and_publish(&mut self, incoming: Incoming) -> Result<()> {
        let received_s = incoming.receive_time_s();
        let Incoming {
            decoded,
            received_ns,
            due_s,
        } = incoming;
        let cfg = self.h.cfg;
        match self.validator.push_received(decoded, received_s) {
            Ok(acc) => {
                let status = acc.status(cfg.side);
                self.frames.send(FrameMsg {
                    source_seq: acc.frame.seq,
                    capture_time_s: acc.frame.capture_time_s,
                    session_time_s: match (cfg.fast, due_s) {
                        (true, Some(d)) => d,
                        _ => seconds(received_ns),
                    },
                    received_ns,
                    head: std::array::from_fn(|i| acc.frame.head.as_slice()[i]),
                    hand: HandMsg::new(acc.frame.hand(cfg.side), status),
                    ..FrameMsg::EMPTY
                })?;
                self.h
                    .record("source.decode_validate", received_ns, now_ns());
            }
            Err(reason) => {
                if self.last_drop_warning.elapsed() > WARN_EVERY {
                    tracing::warn!("dropped a frame: {reason}");
                    self.last_drop_warning = Instant::now();
                }
            }
        }
        self.share_counts();
        Ok(())
    }

    /// Shares the frames accepted and dropped so far with the console.
    fn share_counts(&self) {
        let stats = self.validator.stats();
        let mut dropped = stats.dropped;
        dropped.merge(&self.src.decode_drops());
        self.h.live().frames(stats.accepted, &dropped);
        self.h
            .live()
            .stream(self.src.connected(), self.src.reconnects());
    }

    /// Publishes a clock signal (a tick or the end) at session time `now_s`.
    fn publish_signal(&mut self, flags: FrameFlags, source_seq: u64, now_s: f64) -> Result<()> {
        self.frames.send(FrameMsg {
            flags: flags.bits(),
            source_seq,
            session_time_s: now_s,
            ..FrameMsg::EMPTY
        })?;
        Ok(())
    }

    /// Ends one round: in paced replay, a tick for the steps that arrived
    /// (every frame due by `now_s` was released after the source saw step
    /// message `last_step_seq`) and a wait for the next step; live, a short
    /// pause.
    fn pace(&mut self, ticked: bool, now_s: f64) -> Result<()> {
        if self.h.cfg.fast {
            if ticked {
                self.publish_signal(FrameFlags::TICK, self.last_step_seq, now_s)?;
            }
            self.steps.wait(STEP_WAIT)?;
        } else if self.h.cfg.source.is_replay() {
            std::thread::sleep(LIVE_PAUSE);
        }
        Ok(())
    }

    /// The stage's report, and the retarget stage it ran, if it did.
    fn finish(mut self) -> (SourceReport, Option<RetargetStage<'a>>) {
        self.report.frames = *self.validator.stats();
        self.report.skipped_by_source = self.src.decode_drops();
        self.report.reconnects = self.src.reconnects();
        self.report.rejected = self.h.rejected();
        self.report.latency = self.h.take_latency();
        let retarget = match self.frames {
            FrameSink::Published(_) => None,
            FrameSink::Retargeted { stage, .. } => Some(*stage),
        };
        (self.report, retarget)
    }
}
