//! The simulator stage: joint commands in, one [`StepMsg`] per 10 ms
//! control step out (plus one per episode reset, and a last
//! [`StepKind::End`]). Live it keeps 100 Hz on absolute deadlines using the
//! newest command it has; in paced replay (`--fast`) it steps once the
//! source's tick for the previous step came through the retargeter. Every
//! command passes the first-order hold and the safety gate before the
//! simulator applies it. While the operator pauses the session the gate
//! holds the robot; an episode the operator restarts is abandoned (a reset
//! interrupts it, so it is not recorded) and reset again with the same seed
//! under the next episode number.

mod clock;
mod commands;
mod episode;

use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use dexbridge_bridge::clock::now_ns;
use dexbridge_bridge::hardware::HardwareOut;
use dexbridge_bridge::latency::LatencySet;
use dexbridge_bridge::safety::CommandView;
use dexbridge_bridge::shm::check::not_ahead;
use dexbridge_bridge::shm::{
    CommandMsg, FaultCounts, ShmNode, StepFlags, StepKind, StepMsg, Targets, Topic,
};
use serde::Serialize;

use super::harness::{Flow, Harness, Inbox, Outbox, Scheduling};
use super::peers::PeerLost;
use crate::sim::{Env, SimError, Step};
use crate::teleop::{SessionConfig, SessionControl};
use clock::StepClock;
use commands::CommandStream;
use episode::Episode;

/// The stages that subscribe to the simulator's steps; the simulator waits
/// for them at the start and ends the session when one leaves before it.
pub const STEP_READERS: [&str; 3] = ["source", "retarget", "recorder"];

/// Subscribers the simulator waits for on its steps ([`STEP_READERS`]),
/// besides the live view when there is one.
pub const STEP_SUBSCRIBERS: usize = STEP_READERS.len();

/// How long the simulator waits for the other stages to subscribe.
pub const STARTUP_TIMEOUT: Duration = Duration::from_secs(30);

/// In lock-step, how long the simulator waits for the tick of a step before
/// stepping anyway (the tracking then ages and the robot holds). Only a
/// dead or stuck source stage takes this long: on a loaded machine a live
/// one can take hundreds of milliseconds, and stepping without its tick
/// would make the session depend on timing.
pub const LOCKSTEP_TIMEOUT: Duration = Duration::from_secs(10);

/// In lock-step, how long one wait for commands lasts.
const LOCKSTEP_POLL: Duration = Duration::from_millis(5);
/// How often the start-up checks the subscriber count.
const STARTUP_POLL: Duration = Duration::from_millis(5);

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
    /// Episodes the operator abandoned and started again (not recorded).
    pub restarts: u64,
    /// An episode in progress when the session ended, discarded.
    pub discarded_episode: bool,
    /// Why the session ended early, if it did.
    pub ended_early: Option<String>,
    /// Commands read from shared memory and dropped, by fault.
    pub rejected: FaultCounts,
    /// Steps whose targets went to the real robot (`--hardware`).
    pub hardware_steps: u64,
    /// Latency histograms of this stage.
    #[serde(skip)]
    pub latency: LatencySet,
}

/// The simulator stage: commands in, one [`StepMsg`] per 10 ms step out.
pub fn run_sim(cfg: &SessionConfig, control: &SessionControl) -> Result<SimReport> {
    let mut stage = SimStage::open(Harness::open(cfg, control, "sim", Scheduling::Realtime)?)?;
    if stage.await_readers()? == Flow::Continue {
        if let Err(e) = stage.run() {
            // The other stages end with the session, whatever ended it.
            if let Err(end) = stage.publish_end() {
                tracing::warn!("could not publish the end of the session: {end}");
            }
            return Err(e);
        }
    }
    Ok(stage.finish())
}

/// The simulator stage's ports and state.
struct SimStage<'a> {
    commands: Inbox<CommandMsg>,
    steps: Outbox<StepMsg>,
    env: Env,
    report: SimReport,
    stream: CommandStream,
    clock: StepClock,
    /// The stages that read the steps: [`STEP_READERS`], and the live view
    /// when the session has one.
    readers: Vec<&'static str>,
    /// The output to the real robot, when asked for; none while an
    /// episode's physics diverged (until the next reset).
    hardware: Option<HardwareOut>,
    /// The episode in progress diverged: nothing goes to the hardware.
    hardware_paused: bool,
    /// Last, so the node outlives the ports.
    h: Harness<'a>,
}

impl<'a> SimStage<'a> {
    fn open(h: Harness<'a>) -> Result<Self> {
        let commands = h.inbox(Topic::Commands, Some("hop.commands"))?;
        let steps = h.outbox(Topic::Steps)?;
        let env = Env::new(h.cfg.spec.clone()).context("building the simulator")?;
        Ok(SimStage {
            commands,
            steps,
            env,
            report: SimReport::default(),
            stream: CommandStream::default(),
            clock: StepClock::new(h.cfg.fast),
            readers: STEP_READERS
                .into_iter()
                .chain(h.cfg.view.is_some().then_some("view"))
                .collect(),
            hardware: match &h.cfg.hardware {
                Some(c) => Some(
                    HardwareOut::open(c.clone(), c.session_config()?)
                        .context("starting the hardware output")?,
                ),
                None => None,
            },
            hardware_paused: false,
            h,
        })
    }

    /// Waits until the other stages subscribed to the steps;
    /// [`Flow::End`] when a stop is requested first.
    fn await_readers(&mut self) -> Result<Flow> {
        let waited = Instant::now();
        while self.steps.subscriber_count() < self.readers.len() {
            if !self.h.proceed()? {
                return Ok(Flow::End);
            }
            if waited.elapsed() > STARTUP_TIMEOUT {
                let readers = &self.readers;
                bail!(
                    "session `{}`: only {} of the {} stages ({}) started within {}s",
                    self.h.cfg.session,
                    self.steps.subscriber_count(),
                    readers.len(),
                    readers.join(", "),
                    STARTUP_TIMEOUT.as_secs()
                );
            }
            std::thread::sleep(STARTUP_POLL);
        }
        Ok(Flow::Continue)
    }

    /// Runs the session's episodes, until a stop or the source's end, and
    /// publishes the end of the session.
    fn run(&mut self) -> Result<()> {
        self.clock.start();
        let mut index = 0;
        for slot in 0..self.h.cfg.episodes as u64 {
            let flow = loop {
                let mut episode = self.reset_episode(index, slot)?;
                index += 1;
                let flow = self.run_episode(&mut episode)?;
                if flow != Flow::Restart || self.stream.source_ended {
                    break flow;
                }
                self.abandon(&episode);
            };
            if flow == Flow::End {
                self.report.ended_early = Some("interrupted".into());
                self.report.discarded_episode = true;
                break;
            }
            self.stream.forget_episode();
            if self.stream.source_ended {
                // A finished recording: the episode it was in ran to its end
                // (the robot held once tracking aged); start no other.
                self.report.ended_early = Some("the source ended".into());
                break;
            }
        }
        self.publish_end()
    }

    /// Abandons episode `ep`, which the operator restarts: the reset that
    /// follows interrupts it, so the recorder drops it.
    fn abandon(&mut self, ep: &Episode) {
        tracing::info!(
            "episode {}: abandoned by the operator, starting it again",
            ep.index
        );
        self.stream.forget_episode();
        self.report.restarts += 1;
        self.h.live().episode_restarted();
    }

    /// Publishes the end of the session.
    fn publish_end(&mut self) -> Result<()> {
        self.steps.send(StepMsg {
            kind: StepKind::End.wire(),
            ..StepMsg::EMPTY
        })?;
        Ok(())
    }

    /// An error naming the stage that left the session, when one of
    /// [`STEP_READERS`] no longer reads the steps (it failed: the stages stay
    /// until the simulator ends the session).
    fn readers_present(&self) -> Result<()> {
        let readers = &self.readers;
        if self.steps.subscriber_count() >= readers.len() {
            return Ok(());
        }
        let present = ShmNode::session_stages(&self.h.cfg.session)?;
        let gone = readers
            .iter()
            .find(|r| !present.iter().any(|n| n.stage == **r && n.alive))
            .map_or_else(
                || format!("one of the {} stages", readers.join(", ")),
                |r| format!("the {r} stage"),
            );
        Err(PeerLost::Left(gone).into())
    }

    /// Steps episode `ep` until it is done; [`Flow::End`] when a stop
    /// interrupted it, [`Flow::Restart`] when the operator restarts it.
    fn run_episode(&mut self, ep: &mut Episode) -> Result<Flow> {
        loop {
            if self.await_step_moment(ep.index)? == Flow::End {
                return Ok(Flow::End);
            }
            if self.h.take_restart_request() {
                return Ok(Flow::Restart);
            }
            let (start, overran) = self.start_step();
            let action = self.safe_action(ep);
            let state = self.env.state();
            let done = match ep.step(&mut self.env, action) {
                Ok((step, label)) => {
                    self.publish_step(ep, &step, label, &state, (start, overran))?
                }
                Err(SimError::Diverged { step, what }) => {
                    // The episode ends here as a failure; the session goes on.
                    tracing::warn!(
                        "episode {}: physics diverged at step {step}: {what}",
                        ep.index
                    );
                    if self.hardware.is_some() && !self.hardware_paused {
                        tracing::warn!(
                            "hardware: episode {} diverged; no targets go to the robot until the next episode",
                            ep.index
                        );
                    }
                    self.hardware_paused = true;
                    let msg = ep.divergence_message(step as u64, action, &state);
                    self.steps.send(self.stamped(msg, now_ns(), overran))?;
                    self.clock.next_deadline();
                    self.report.episodes += 1;
                    true
                }
                Err(e) => return Err(e).context("stepping the simulator"),
            };
            self.share_progress(ep);
            if done {
                return Ok(Flow::Continue);
            }
        }
    }

    /// Resets the simulator for episode number `index`, the session's
    /// episode `slot`, and publishes the reset.
    fn reset_episode(&mut self, index: u64, slot: u64) -> Result<Episode> {
        self.hardware_paused = false;
        let (episode, reset) = Episode::reset(&mut self.env, self.h.cfg, index, slot)?;
        self.h.live().episode_started(slot);
        self.steps.send(StepMsg {
            sim_time_s: self.clock.sim_time,
            session_time_s: self.clock.session_time(),
            ..reset
        })?;
        self.clock.catch_up();
        Ok(episode)
    }

    /// Takes commands until the step's moment: its deadline (live) or the
    /// tick of the previous step (lock-step); [`Flow::End`] on a stop.
    /// Live, it sleeps until the clock's wake lead before the deadline and
    /// spins the rest, taking the commands that come meanwhile.
    fn await_step_moment(&mut self, episode: u64) -> Result<Flow> {
        let wait_from = Instant::now();
        // Whether the stage slept towards the wake-up, and recorded how late it woke.
        let (mut slept, mut woke) = (false, false);
        loop {
            if !self.h.proceed()? {
                return Ok(Flow::End);
            }
            if let Err(e) = self.readers_present() {
                // A stage that saw a stop request may already have left.
                return if self.h.stop_requested() {
                    Ok(Flow::End)
                } else {
                    Err(e)
                };
            }
            if self.h.cfg.fast {
                if self.stream.acknowledged(self.steps.last_seq())
                    || wait_from.elapsed() > LOCKSTEP_TIMEOUT
                {
                    return Ok(Flow::Continue);
                }
                self.commands.wait(LOCKSTEP_POLL)?;
            } else {
                let now = now_ns();
                if now >= self.clock.deadline {
                    return Ok(Flow::Continue);
                }
                let wake_at = self.clock.wake_at();
                if now < wake_at {
                    self.commands.wait_until(wake_at)?;
                    slept = true;
                } else {
                    if slept && !woke {
                        self.clock.woke(now);
                        woke = true;
                    }
                    self.commands.spin_until(self.clock.deadline)?;
                }
            }
            while let Some(c) = self.h.receive(&self.commands)? {
                let now_s = self.clock.session_time();
                match not_ahead("command's frame", c.frame.session_time_s, now_s) {
                    Ok(()) => self.stream.take(c, episode),
                    Err(fault) => self.h.reject(Topic::Commands, fault),
                }
            }
        }
    }

    /// Live, sleeps to the deadline and records the jitter; returns the
    /// step's start (monotonic ns) and whether it overran (its step message
    /// carries [`StepFlags::OVERRUN`]).
    fn start_step(&mut self) -> (u64, bool) {
        if self.h.cfg.fast {
            return (now_ns(), false);
        }
        let start = self.clock.sleep_to_deadline();
        self.h.record("loop.jitter", self.clock.deadline, start);
        self.h.live().loop_jitter.push(self.clock.deadline, start);
        let overran = self.clock.overran(start);
        self.report.overruns += u64::from(overran);
        (start, overran)
    }

    /// The joint targets to apply now: the held command through the safety
    /// gate (none while the operator paused the session: the gate holds).
    fn safe_action(&mut self, ep: &mut Episode) -> Targets {
        let held = self
            .stream
            .held(ep.index, self.clock.session_time(), self.h.cfg.hold)
            .filter(|_| !self.h.paused());
        ep.safe_action(held.as_ref().map(|(targets, age_s, stale)| CommandView {
            targets: &targets[..],
            age_s: *age_s,
            stale: *stale,
        }))
    }

    /// Stamps a step message with its deadline, its application time
    /// `applied_ns`, the session's times, the newest command, whether the
    /// operator has paused the session and whether the step `overran`.
    fn stamped(&self, msg: StepMsg, applied_ns: u64, overran: bool) -> StepMsg {
        let mut flags = msg.flags();
        flags.set_if(StepFlags::PAUSED, self.h.paused());
        flags.set_if(StepFlags::OVERRUN, overran);
        StepMsg {
            flags: flags.bits(),
            deadline_ns: self.clock.deadline,
            applied_ns,
            sim_time_s: self.clock.sim_time,
            session_time_s: self.clock.session_time(),
            command: self.stream.newest_or_empty(),
            ..msg
        }
    }

    /// Publishes a step the simulator took from `state`, started at the
    /// monotonic ns of `start` (and whether that overran), with its clean
    /// `label`; returns whether it ended the episode.
    fn publish_step(
        &mut self,
        ep: &mut Episode,
        step: &Step,
        label: Targets,
        state: &[f32],
        (start, overran): (u64, bool),
    ) -> Result<bool> {
        let applied_ns = now_ns();
        self.clock.advance_sim_time();
        self.report.steps += 1;
        let msg = ep.step_message(step, label, state);
        let flags = msg.flags();
        self.report.hold_steps += flags.contains(StepFlags::HOLD) as u64;
        self.report.recovering_steps += flags.contains(StepFlags::RECOVERING) as u64;
        let sent = self.steps.send(self.stamped(msg, applied_ns, overran))?;
        if let Some(hw) = self.hardware.as_mut() {
            match self.hardware_paused {
                false => {
                    hw.send(&step.applied);
                    self.report.hardware_steps += 1;
                }
                true => hw.beat(std::time::Instant::now()),
            }
        }
        self.record_step_latency(start, applied_ns, sent.published_ns);
        self.clock.next_deadline();
        if step.done {
            self.report.episodes += 1;
            self.report.successes += step.info.progress.success as u64;
        }
        Ok(step.done)
    }

    /// Records the latency of a step: from its command to the simulator and
    /// from the command's frame to the published step, and its compute time.
    fn record_step_latency(&mut self, start: u64, applied_ns: u64, published_ns: u64) {
        if let Some(c) = &self.stream.latest {
            let (command_ns, frame_ns) = (c.published_ns, c.frame.received_ns);
            self.h
                .record("command_published_to_applied", command_ns, applied_ns);
            self.h.record(
                "end_to_end.frame_received_to_state_published",
                frame_ns,
                published_ns,
            );
        }
        self.h.record("sim.step_compute", start, applied_ns);
    }

    /// Shares the session's progress after a step of `ep` with the console.
    fn share_progress(&self, ep: &Episode) {
        let (r, live) = (&self.report, self.h.live());
        live.step_taken(ep.gate_state(), r.hold_steps, r.recovering_steps);
        live.episodes_finished(r.episodes, r.successes);
    }

    fn finish(mut self) -> SimReport {
        self.report.rejected = self.h.rejected();
        self.report.latency = self.h.take_latency();
        self.report
    }
}
