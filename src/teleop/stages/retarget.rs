//! The retarget stage: validated [`FrameMsg`]s in, joint [`CommandMsg`]s
//! out, one command per frame. It follows the simulator's steps to
//! calibrate the wrist once per episode (on the first still frame after the
//! reset) and to know the robot's pose for a re-calibration; the source's
//! clock signals pass through as [`CommandFlags::TICK`] and
//! [`CommandFlags::END`]. In `dexbridge teleop` it runs in the source's
//! thread and takes each frame from it directly ([`super::source::run_source_and_retarget`]);
//! as its own process (`dexbridge node retarget`) it subscribes to the frames.

use std::time::Duration;

use anyhow::{Context, Result};
use dexbridge_bridge::clock::now_ns;
use dexbridge_bridge::latency::LatencySet;
use dexbridge_bridge::retarget::{RetargetStats, Retargeter};
use dexbridge_bridge::shm::check::not_ahead;
use dexbridge_bridge::shm::{
    CommandFlags, CommandMsg, FaultCounts, FrameMsg, StepKind, StepMsg, Targets, Topic,
    ACTION_CAPACITY,
};
use dexbridge_bridge::tracking::Hand;
use dexbridge_robot::kinematics::RobotModel;
use serde::Serialize;

use super::harness::{Flow, Harness, Inbox, Outbox, Scheduling};
use super::{joint_positions, seconds};
use crate::teleop::{SessionConfig, SessionControl};

/// The retargeter calibrates on the first frame at least this long after an
/// episode reset: the operator's hand is still then (the virtual operator
/// holds from [`crate::teleop::operator::RETURN_S`] to
/// [`crate::teleop::operator::START_S`]).
pub const CALIBRATION_DELAY_S: f64 = 0.25;

/// How long the stage sleeps for a frame when none is queued.
const FRAME_WAIT: Duration = Duration::from_millis(10);

/// What the retarget stage did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RetargetReport {
    /// Retargeter counters.
    pub retarget: RetargetStats,
    /// Commands published.
    pub commands: u64,
    /// Frames without the operator hand.
    pub hand_lost: u64,
    /// Frames and steps read from shared memory and dropped, by fault.
    pub rejected: FaultCounts,
    /// Latency histograms of this stage.
    #[serde(skip)]
    pub latency: LatencySet,
}

/// The retarget stage: [`FrameMsg`]s in, [`CommandMsg`]s out.
pub fn run_retarget(cfg: &SessionConfig, control: &SessionControl) -> Result<RetargetReport> {
    let h = Harness::open(cfg, control, "retarget", Scheduling::Realtime)?;
    let mut stage = RetargetStage::open(h, FrameInput::Subscribed)?;
    stage.run()?;
    Ok(stage.finish())
}

/// How the retarget stage gets its frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum FrameInput {
    /// From the frames topic.
    Subscribed,
    /// Handed over by the source stage in the same thread ([`RetargetStage::take_frame`]).
    Direct,
}

/// An episode reset awaiting its calibration frame.
#[derive(Debug, Clone, Copy)]
struct PendingCalibration {
    episode: u64,
    /// The robot's configuration at the reset.
    robot: Targets,
    /// Session time of the reset (s).
    reset_s: f64,
}

/// The retarget stage's ports and state.
pub(super) struct RetargetStage<'a> {
    /// The frames, when they come over shared memory.
    frames: Option<Inbox<FrameMsg>>,
    steps: Inbox<StepMsg>,
    commands: Outbox<CommandMsg>,
    rt: Retargeter,
    report: RetargetReport,
    /// The episode the retargeter was calibrated for.
    episode: u64,
    pending: Option<PendingCalibration>,
    /// The newest targets (the robot's reset pose until the first retarget).
    targets: Targets,
    /// The robot's configuration after the newest step (for re-calibration).
    robot: Targets,
    /// Session time of the newest step (the session clock in paced replay).
    step_time_s: Option<f64>,
    /// Last, so the node outlives the ports.
    h: Harness<'a>,
}

impl<'a> RetargetStage<'a> {
    /// Opens the stage's ports (the frames topic only for [`FrameInput::Subscribed`]).
    pub fn open(h: Harness<'a>, input: FrameInput) -> Result<Self> {
        let frames = match input {
            FrameInput::Subscribed => Some(h.inbox(Topic::Frames, Some("hop.frames"))?),
            FrameInput::Direct => None,
        };
        let steps = h.inbox(Topic::Steps, None)?;
        let commands = h.outbox(Topic::Commands)?;
        let cfg = h.cfg;
        let model =
            RobotModel::embedded_robot(cfg.spec.kind.robot()).context("loading the robot model")?;
        Ok(RetargetStage {
            frames,
            steps,
            commands,
            rt: Retargeter::new(cfg.retarget.clone(), cfg.method, cfg.side, &model)?,
            report: RetargetReport::default(),
            episode: 0,
            pending: None,
            targets: [0.0; ACTION_CAPACITY],
            robot: [0.0; ACTION_CAPACITY],
            step_time_s: None,
            h,
        })
    }

    /// Turns frames into commands until the simulator ends the session or
    /// a stop is requested; after the source's end it only follows the
    /// steps. Steps are taken before each frame, so an episode reset
    /// published before a frame is seen first.
    fn run(&mut self) -> Result<()> {
        let mut source_ended = false;
        while self.h.proceed()? {
            if self.follow_steps()? == Flow::End {
                return Ok(());
            }
            let Some(frames) = self.frames.as_ref().filter(|_| !source_ended) else {
                self.steps.wait(FRAME_WAIT)?;
                continue;
            };
            match self.h.receive(frames)? {
                Some(f) => source_ended = self.take_frame(f)? == Flow::End,
                None => frames.wait(FRAME_WAIT)?,
            }
        }
        Ok(())
    }

    /// Turns frame `f` into a command (one it drops when stamped ahead of
    /// the session clock); [`Flow::End`] once it forwarded the source's end.
    /// The steps must have been taken first ([`RetargetStage::follow_steps`]).
    pub fn take_frame(&mut self, f: FrameMsg) -> Result<Flow> {
        if !self.on_time(&f) {
            return Ok(Flow::Continue);
        }
        let flags = self.command_flags(&f);
        self.share_calibration();
        self.publish_command(f, flags)
    }

    /// Whether frame `f` is not stamped ahead of the session clock (the
    /// newest step's time in paced replay, the monotonic clock live); a
    /// frame that is gets dropped and counted.
    fn on_time(&mut self, f: &FrameMsg) -> bool {
        let now_s = match self.h.cfg.fast {
            true => self.step_time_s,
            false => Some(seconds(now_ns())),
        };
        match now_s.map(|now| not_ahead("frame", f.session_time_s, now)) {
            Some(Err(fault)) => {
                self.h.reject(Topic::Frames, fault);
                false
            }
            _ => true,
        }
    }

    /// Takes the queued step messages: a reset starts a new episode's
    /// calibration, a step updates the robot's configuration; [`Flow::End`]
    /// once the simulator ended the session.
    pub fn follow_steps(&mut self) -> Result<Flow> {
        let task = self.h.cfg.spec.kind;
        while let Some(s) = self.h.receive(&self.steps)? {
            self.step_time_s = Some(s.session_time_s);
            match s.kind() {
                Some(StepKind::End) => return Ok(Flow::End),
                Some(StepKind::Reset) => {
                    self.rt.reset();
                    let q = joint_positions(task, s.obs()).unwrap_or([0.0; ACTION_CAPACITY]);
                    self.targets = q;
                    self.robot = q;
                    self.pending = Some(PendingCalibration {
                        episode: s.episode,
                        robot: q,
                        reset_s: s.session_time_s,
                    });
                }
                _ => {
                    if let Some(q) = joint_positions(task, s.next_obs()) {
                        self.robot = q;
                    }
                }
            }
        }
        Ok(Flow::Continue)
    }

    /// Whether the retargeter is calibrated for the current episode.
    fn calibrated(&self) -> bool {
        self.rt.calibration().is_some() && self.pending.is_none()
    }

    /// Retargets the frame's hand (when it has one) and says what the
    /// command carries; a clock signal is forwarded as is.
    fn command_flags(&mut self, f: &FrameMsg) -> CommandFlags {
        if let Some(signal) = f.flags().forwarded() {
            return signal;
        }
        let mut flags = CommandFlags::EMPTY;
        match f.hand.hand() {
            None => {
                self.report.hand_lost += 1;
                flags |= CommandFlags::HAND_LOST;
            }
            Some(hand) => {
                let stale = f.hand.is_stale();
                flags.set_if(CommandFlags::HAND_STALE, stale);
                if !stale {
                    self.calibrate_if_due(&hand, f);
                    self.recalibrate_if_asked(&hand, f);
                }
                if self.calibrated() {
                    self.retarget(&hand, f);
                }
            }
        }
        flags.set_if(CommandFlags::CALIBRATED, self.calibrated());
        flags
    }

    /// Calibrates on a live hand once the episode's calibration delay passed.
    fn calibrate_if_due(&mut self, hand: &Hand, f: &FrameMsg) {
        let Some(p) = self.pending else {
            return;
        };
        if f.session_time_s >= p.reset_s + CALIBRATION_DELAY_S {
            match self.rt.calibrate(hand, &p.robot, f.capture_time_s) {
                Ok(()) => {
                    self.episode = p.episode;
                    self.pending = None;
                }
                Err(e) => tracing::debug!("calibration on frame {}: {e}", f.source_seq),
            }
        }
    }

    /// Re-calibrates on a live hand when asked: the operator's hand then
    /// maps to where the robot is now.
    fn recalibrate_if_asked(&mut self, hand: &Hand, f: &FrameMsg) {
        if self.calibrated() && self.h.take_recalibration_request() {
            match self.rt.calibrate(hand, &self.robot, f.capture_time_s) {
                Ok(()) => {
                    tracing::info!("re-calibrated on frame {}", f.source_seq);
                    self.h.live().recalibrated();
                }
                Err(e) => tracing::warn!("no re-calibration on frame {}: {e}", f.source_seq),
            }
        }
    }

    /// Shares the wrist calibration's status with the console.
    fn share_calibration(&self) {
        let calibrations = self.rt.stats().calibrations;
        self.h.live().calibration(self.calibrated(), calibrations);
    }

    /// Retargets `hand`, keeping the previous targets when it fails.
    fn retarget(&mut self, hand: &Hand, f: &FrameMsg) {
        let t0 = now_ns();
        match self.rt.retarget(hand, f.capture_time_s) {
            Ok(t) => self.targets = t,
            Err(e) => tracing::debug!("retarget: {e}"),
        }
        self.h.record("retarget.compute", t0, now_ns());
    }

    /// Publishes the command of frame `f`; [`Flow::End`] after the
    /// source's end.
    fn publish_command(&mut self, f: FrameMsg, flags: CommandFlags) -> Result<Flow> {
        let sent = self.commands.send(CommandMsg {
            episode: self.episode,
            flags: flags.bits(),
            targets: self.targets,
            frame: f,
            ..CommandMsg::EMPTY
        })?;
        self.report.commands += 1;
        if flags.has_targets() {
            self.h.record(
                "frame_received_to_command_published",
                f.received_ns,
                sent.published_ns,
            );
            self.h
                .live()
                .frame_to_command
                .push(f.received_ns, sent.published_ns);
        }
        Ok(if flags.contains(CommandFlags::END) {
            Flow::End
        } else {
            Flow::Continue
        })
    }

    /// The stage's report.
    pub fn finish(mut self) -> RetargetReport {
        self.report.retarget = self.rt.stats();
        self.report.rejected = self.h.rejected();
        self.report.latency = self.h.take_latency();
        self.report
    }
}
