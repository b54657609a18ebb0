//! The recorder stage: [`StepMsg`]s in, finished episodes appended to the
//! dataset and every message to the session's MCAP log ([`super::log`]).
//! An episode is written only once its last step arrived, through the
//! datasets crate's crash-safe append, so a dataset never holds half an
//! episode; an episode with a missed step message is discarded. An episode
//! that cannot be written (a full disk) is kept in memory and retried
//! ([`pending`]); a log that cannot be written is closed where it stands
//! and the session goes on.

mod pending;

use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use dexbridge_bridge::latency::LatencySet;
use dexbridge_bridge::shm::{FaultCounts, StepFlags, StepKind, StepMsg, Topic};
use dexbridge_datasets::{Episode, Recorder, Source};
use serde::Serialize;

use super::harness::{Flow, Harness, Inbox, Scheduling};
use super::log::SessionLog;
use crate::record::{env_args, EpisodeCollector};
use crate::sim::Env;
use crate::sim::FailureMode;
use crate::teleop::{SessionConfig, SessionControl};
use pending::{Attempt, PendingEpisodes, RETRY_EVERY, RETRY_FOR};

/// How long the stage sleeps for step messages.
const STEP_WAIT: Duration = Duration::from_millis(20);
/// After a stop request, how long the stage waits for the simulator's
/// [`StepKind::End`] before it ends anyway.
const STOP_GRACE: Duration = Duration::from_secs(2);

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
    /// Step messages read from shared memory and dropped, by fault (each
    /// counts as missed too).
    pub rejected: FaultCounts,
    /// Messages written to the MCAP log, when one was asked for and it
    /// could be written to the end.
    pub mcap_messages: Option<u64>,
    /// Why the MCAP log stopped early, if it did (its `.partial` file keeps
    /// what was written).
    pub mcap_error: Option<String>,
    /// Latency histograms of this stage.
    #[serde(skip)]
    pub latency: LatencySet,
}

/// The recorder stage: [`StepMsg`]s in, finished episodes appended to the
/// dataset (never a half episode: one is written only when its last step
/// arrived, through the datasets crate's crash-safe append).
pub fn run_recorder(cfg: &SessionConfig, control: &SessionControl) -> Result<RecorderReport> {
    // It writes files, so it keeps normal priority.
    let h = Harness::open(cfg, control, "recorder", Scheduling::Normal)?;
    let mut stage = RecorderStage::open(h)?;
    let run = stage.run();
    // The MCAP log is closed whatever ended the session.
    let report = stage.finish();
    run.map(|()| report)
}

/// The episode being collected.
struct Recording {
    episode: u64,
    seed: u64,
    steps: EpisodeCollector,
    holds: u64,
}

/// The recorder stage's port, outputs and state.
struct RecorderStage<'a> {
    steps: Inbox<StepMsg>,
    log: Option<SessionLog>,
    dataset: Option<Recorder>,
    /// The operator name written into the episodes.
    operator: String,
    report: RecorderReport,
    current: Option<Recording>,
    /// Finished episodes not written yet.
    pending: PendingEpisodes<Episode>,
    /// Sequence number of the newest step message (0 before the first).
    last_seq: u64,
    stop_seen: Option<Instant>,
    /// Last, so the node outlives the port.
    h: Harness<'a>,
}

/// Opens the session's dataset, when one was asked for: its env arguments
/// say how the simulator was built and how the tracking rows are laid out.
fn open_dataset(cfg: &SessionConfig, env: &Env) -> Result<Option<Recorder>> {
    let Some(p) = &cfg.out else {
        return Ok(None);
    };
    let mut args = env_args(env);
    args.env_kwargs.extra.insert(
        "tracking_layout".into(),
        format!(
            "operator {} hand as sent: present, has_forearm, status (0 absent, 1 live, 2 stale), frozen_s, \
wrist 4x4 (16, column-major, native Y-up world), 24 finger joints 4x4 wrist-local (384), 2 forearm joints 4x4 (32)",
            cfg.side
        )
        .into(),
    );
    let recorder = Recorder::open_or_create(p, args)
        .with_context(|| format!("opening dataset {}", p.display()))?;
    Ok(Some(recorder))
}

impl<'a> RecorderStage<'a> {
    fn open(h: Harness<'a>) -> Result<Self> {
        let cfg = h.cfg;
        let steps = h.inbox(Topic::Steps, Some("hop.steps"))?;
        let log = match &cfg.mcap {
            Some(p) => Some(SessionLog::open(cfg, p)?),
            None => None,
        };
        let env = Env::new(cfg.spec.clone()).context("building the simulator")?;
        Ok(RecorderStage {
            steps,
            log,
            dataset: open_dataset(cfg, &env)?,
            operator: cfg.source.operator_name(),
            report: RecorderReport::default(),
            current: None,
            pending: PendingEpisodes::default(),
            last_seq: 0,
            stop_seen: None,
            h,
        })
    }

    /// Records step messages until the simulator ends the session, or a
    /// while after a stop request, then writes the episodes still kept.
    fn run(&mut self) -> Result<()> {
        while !self.stop_grace_over()? {
            self.steps.wait(STEP_WAIT)?;
            self.write_pending()?;
            while let Some(s) = self.h.receive(&self.steps)? {
                self.log_step(&s);
                self.check_sequence(&s);
                match s.kind() {
                    Some(StepKind::End) => return self.drain_pending(),
                    Some(StepKind::Reset) => self.start_episode(&s),
                    _ => {
                        if self.collect_step(&s) == Flow::End {
                            self.finish_episode(&s)?;
                        }
                    }
                }
            }
        }
        self.drain_pending()
    }

    /// Writes `s` to the MCAP log; on a write error the log is closed where
    /// it stands, with one error line, and the session goes on.
    fn log_step(&mut self, s: &StepMsg) {
        let Some(l) = self.log.as_mut() else {
            return;
        };
        if let Err(e) = l.step(s) {
            self.log = None;
            self.log_failed(e);
        }
    }

    /// Reports that the MCAP log could not be written.
    fn log_failed(&mut self, e: anyhow::Error) {
        tracing::error!(
            "mcap log: {e:#}; the log stops here (its .partial file keeps what was written), the session goes on"
        );
        self.report.mcap_error = Some(format!("{e:#}"));
    }

    /// Writes the kept episodes when a write is due; an error once writes
    /// failed for [`RETRY_FOR`].
    fn write_pending(&mut self) -> Result<()> {
        let Some(d) = self.dataset.as_mut() else {
            return Ok(());
        };
        let was_failing = self.pending.next_try().is_some();
        let kept = self.pending.len();
        match self.pending.write_due(Instant::now(), |ep| d.append(ep)) {
            Attempt::Idle | Attempt::StillFailing => {}
            Attempt::Written(written) => {
                for (i, demo) in written {
                    self.report.episodes[i].demo = Some(demo);
                }
                if was_failing {
                    tracing::warn!("recorder: wrote the {kept} kept episodes");
                }
            }
            Attempt::FirstFailure(e) => tracing::error!(
                "recorder: cannot write to the dataset: {e}; {} finished episodes are kept in memory and retried every {} s for up to {} s",
                self.pending.len(),
                RETRY_EVERY.as_secs(),
                RETRY_FOR.as_secs()
            ),
            Attempt::GiveUp(e) => bail!(
                "could not write {} finished episodes to the dataset for {} s: {e}",
                self.pending.len(),
                RETRY_FOR.as_secs()
            ),
        }
        Ok(())
    }

    /// Writes every kept episode, retrying until the writes succeed or fail
    /// for [`RETRY_FOR`].
    fn drain_pending(&mut self) -> Result<()> {
        while !self.pending.is_empty() {
            if let Some(t) = self.pending.next_try() {
                std::thread::sleep(t.saturating_duration_since(Instant::now()));
            }
            self.write_pending()?;
        }
        Ok(())
    }

    /// Whether a stop was requested longer than [`STOP_GRACE`] ago (the
    /// simulator ends the session with [`StepKind::End`]; don't wait
    /// forever for it).
    /// An error when another stage's process died.
    fn stop_grace_over(&mut self) -> Result<bool> {
        if self.h.proceed()? {
            return Ok(false);
        }
        let since = *self.stop_seen.get_or_insert_with(Instant::now);
        Ok(since.elapsed() > STOP_GRACE)
    }

    /// Counts the step messages missed before `s` and discards the episode
    /// they were in.
    fn check_sequence(&mut self, s: &StepMsg) {
        if self.last_seq != 0 && s.seq != self.last_seq + 1 {
            let missed = s.seq.saturating_sub(self.last_seq + 1);
            self.report.missed_steps += missed;
            if let Some(r) = self.current.take() {
                tracing::error!(
                    "recorder missed {missed} step messages; episode {} is discarded",
                    r.episode
                );
            }
        }
        self.last_seq = s.seq;
    }

    /// Starts collecting the episode that reset `s` started.
    fn start_episode(&mut self, s: &StepMsg) {
        let mut steps = EpisodeCollector::new();
        let noise = self.h.cfg.action_noise;
        if !noise.is_zero() {
            steps.tag(noise.tag());
        }
        self.current = Some(Recording {
            episode: s.episode,
            seed: s.episode_seed,
            steps,
            holds: 0,
        });
    }

    /// Adds step `s` to its episode, when that is being collected;
    /// [`Flow::End`] when the step ended it.
    fn collect_step(&mut self, s: &StepMsg) -> Flow {
        let Some(r) = self.current.as_mut().filter(|r| r.episode == s.episode) else {
            return Flow::Continue;
        };
        let flags = s.flags();
        let hold = flags.contains(StepFlags::HOLD);
        r.holds += hold as u64;
        let stale = !s.command.flags().hand_live() || s.command.seq == 0;
        let row = s.command.frame.hand.to_row();
        let done = flags.contains(StepFlags::DONE);
        r.steps.push_flat(
            self.h.cfg.spec.kind.obs_keys(),
            s.obs(),
            s.next_obs(),
            s.state(),
            &s.action[..self.h.cfg.spec.kind.robot().action_dim()],
            s.reward,
            done,
            Some(&row),
            &[
                ("tracking_stale", stale as u8),
                ("safety_hold", hold as u8),
                (
                    "safety_recovering",
                    flags.contains(StepFlags::RECOVERING) as u8,
                ),
            ],
        );
        if done {
            Flow::End
        } else {
            Flow::Continue
        }
    }

    /// Writes the episode that step `s` ended into the dataset and the report.
    fn finish_episode(&mut self, s: &StepMsg) -> Result<()> {
        let Some(mut r) = self.current.take() else {
            return Ok(());
        };
        let success = s.flags().contains(StepFlags::SUCCESS);
        let diverged = s.flags().contains(StepFlags::DIVERGED);
        if diverged {
            r.steps.tag(FailureMode::Diverged.tag());
        }
        let steps_n = r.steps.len() as u64;
        let ep = r
            .steps
            .finish(success, Source::Teleop, r.seed, &self.operator);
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
        self.report.episodes.push(EpisodeSummary {
            episode: r.episode,
            seed: r.seed,
            success,
            diverged,
            steps: steps_n,
            hold_steps: r.holds,
            demo: None,
        });
        if let (Some(_), Some(ep)) = (&self.dataset, ep) {
            self.pending.push(self.report.episodes.len() - 1, ep);
        }
        self.write_pending()
    }

    /// Closes the MCAP log; an unfinished episode is not recorded.
    fn finish(mut self) -> RecorderReport {
        if let Some(r) = &self.current {
            tracing::warn!("episode {} was not finished; it is not recorded", r.episode);
        }
        if let Some(l) = self.log.take() {
            match l.finish() {
                Ok(summary) => self.report.mcap_messages = Some(summary.messages.values().sum()),
                Err(e) => self.log_failed(e),
            }
        }
        self.report.rejected = self.h.rejected();
        self.report.latency = self.h.take_latency();
        self.report
    }
}
