//! A whole teleop session as threads of one process (`dexbridge teleop`):
//! the four stages of [`super::stages`] on their own iceoryx2 nodes (the
//! source and the retargeter in one thread, frames passed directly), and the
//! session summary printed at the end (episodes, success rate, frames
//! accepted and dropped by reason, safety holds, latency percentiles).

use std::sync::atomic::Ordering;

use anyhow::{anyhow, Result};
use dexbridge_bridge::latency::{LatencySet, LatencySummary};
use dexbridge_bridge::shm::{FaultCounts, ShmNode};
use dexbridge_bridge::tracking::DropCounts;
use serde::Serialize;

use super::stages::{
    self, EpisodeSummary, PeerLost, RecorderReport, RetargetReport, SimReport, SourceReport,
};
use super::{SessionConfig, SessionControl};
use crate::metrics::SuccessRate;

/// The summary of a session (`--json` prints it as is).
#[derive(Debug, Clone, Serialize)]
pub struct SessionReport {
    /// Task name.
    pub task: String,
    /// Frame source.
    pub source: String,
    /// Paced by simulated time.
    pub fast: bool,
    /// Episodes recorded.
    pub episodes: usize,
    /// Of those, solved.
    pub successes: usize,
    /// successes / episodes.
    pub success_rate: f64,
    /// Episodes that ended because the physics diverged (recorded as
    /// failures tagged `failure:diverged`).
    pub diverged: usize,
    /// 95% Wilson interval of the success rate.
    pub success_ci95: [f64; 2],
    /// Frames accepted by the validator.
    pub frames_accepted: u64,
    /// Frames dropped, by reason (validator and source together).
    pub frames_dropped: DropCounts,
    /// Accepted frames whose operator hand was frozen.
    pub frames_stale: u64,
    /// Times a live stream (`avp:`) was lost and reconnected.
    pub source_reconnects: u64,
    /// Steps whose targets went to the real robot (`--hardware`).
    pub hardware_steps: u64,
    /// Messages the stages read from shared memory and dropped (not
    /// finite, out of range, unknown or stamped ahead), by fault.
    pub messages_rejected: FaultCounts,
    /// Control steps.
    pub steps: u64,
    /// Steps the robot held.
    pub hold_steps: u64,
    /// Steps spent recovering after a hold.
    pub recovering_steps: u64,
    /// Steps more than a period late.
    pub overruns: u64,
    /// Episodes the operator abandoned and started again (not recorded).
    pub restarts: u64,
    /// Tool poses IK could not reach.
    pub ik_failures: u64,
    /// Wrist calibrations taken (one per episode, plus re-calibrations).
    pub calibrations: u64,
    /// Why the session ended before all episodes, if it did.
    pub ended_early: Option<String>,
    /// Per-episode outcomes.
    pub per_episode: Vec<EpisodeSummary>,
    /// Latency percentiles by interval (µs).
    pub latency: std::collections::BTreeMap<String, LatencySummary>,
    /// Dataset written, if any.
    pub dataset: Option<String>,
    /// MCAP log written, if any.
    pub mcap: Option<String>,
    /// Why the MCAP log stopped early, if it did (its `.partial` file keeps
    /// what was written).
    pub mcap_error: Option<String>,
    /// The live view, when the session had one.
    pub view: Option<stages::view::ViewReport>,
    #[serde(skip)]
    latency_set: LatencySet,
}

impl SessionReport {
    /// Builds the summary from the stages' reports.
    pub fn new(
        cfg: &SessionConfig,
        source: SourceReport,
        retarget: RetargetReport,
        sim: SimReport,
        recorder: RecorderReport,
    ) -> Self {
        let successes = recorder.episodes.iter().filter(|e| e.success).count();
        let rate = SuccessRate::new(successes, recorder.episodes.len());
        let mut dropped = source.frames.dropped;
        dropped.merge(&source.skipped_by_source);
        let mut rejected = source.rejected;
        for r in [&retarget.rejected, &sim.rejected, &recorder.rejected] {
            rejected.merge(r);
        }
        let mut latency = LatencySet::default();
        for l in [
            &source.latency,
            &retarget.latency,
            &sim.latency,
            &recorder.latency,
        ] {
            latency.merge(l);
        }
        SessionReport {
            task: cfg.spec.kind.name().to_string(),
            source: source.source,
            fast: cfg.fast,
            episodes: recorder.episodes.len(),
            successes,
            success_rate: rate.rate,
            diverged: recorder.episodes.iter().filter(|e| e.diverged).count(),
            success_ci95: [rate.ci_low, rate.ci_high],
            frames_accepted: source.frames.accepted,
            frames_dropped: dropped,
            frames_stale: source.frames.stale_left + source.frames.stale_right,
            source_reconnects: source.reconnects,
            hardware_steps: sim.hardware_steps,
            messages_rejected: rejected,
            steps: sim.steps,
            hold_steps: sim.hold_steps,
            recovering_steps: sim.recovering_steps,
            overruns: sim.overruns,
            restarts: sim.restarts,
            ik_failures: retarget.retarget.ik_failures,
            calibrations: retarget.retarget.calibrations,
            ended_early: sim.ended_early,
            per_episode: recorder.episodes,
            latency: latency.summaries(),
            dataset: cfg.out.as_ref().map(|p| p.display().to_string()),
            mcap: cfg.mcap.as_ref().map(|p| p.display().to_string()),
            mcap_error: recorder.mcap_error.clone(),
            view: None,
            latency_set: latency,
        }
    }

    /// The human-readable summary.
    pub fn text(&self) -> String {
        let d = &self.frames_dropped;
        let mut s = format!(
            "{} via {}: {}/{} episodes solved ({:.1}%, 95% CI {:.1}-{:.1}%)\n",
            self.task,
            self.source,
            self.successes,
            self.episodes,
            100.0 * self.success_rate,
            100.0 * self.success_ci95[0],
            100.0 * self.success_ci95[1]
        );
        s.push_str(&format!(
            "frames: {} accepted, {} dropped (malformed {}, joint set {}, non-finite {}, not a rotation {}, absurd position {}, \
wrist jump {}, duplicate {}, out of order {}, oversized {}, future {}, time-base reset {}, late {}), {} with a frozen hand\n",
            self.frames_accepted,
            d.total(),
            d.malformed,
            d.joint_set,
            d.non_finite,
            d.not_rotation,
            d.absurd_position,
            d.wrist_jump,
            d.duplicate,
            d.out_of_order,
            d.oversized,
            d.future,
            d.time_base_reset,
            d.late,
            self.frames_stale
        ));
        s.push_str(&format!(
            "steps: {} ({} held, {} recovering, {} overruns); IK misses {}\n",
            self.steps, self.hold_steps, self.recovering_steps, self.overruns, self.ik_failures
        ));
        let r = &self.messages_rejected;
        if r.total() > 0 {
            s.push_str(&format!(
                "shared-memory messages dropped: {} (non-finite {}, out of range {}, unknown {}, future {})\n",
                r.total(),
                r.non_finite,
                r.out_of_range,
                r.unknown,
                r.future
            ));
        }
        if self.diverged > 0 {
            s.push_str(&format!(
                "physics diverged in {} episodes (recorded as failures, tagged failure:diverged)\n",
                self.diverged
            ));
        }
        if self.restarts > 0 {
            s.push_str(&format!(
                "{} episodes restarted by the operator (not recorded)\n",
                self.restarts
            ));
        }
        if let Some(why) = &self.ended_early {
            s.push_str(&format!("ended early: {why}\n"));
        }
        s.push_str(&self.latency_set.table());
        if let Some(p) = &self.dataset {
            s.push_str(&format!("dataset: {p}\n"));
        }
        if let Some(v) = &self.view {
            s.push_str(&format!(
                "live view: port {}, {} updates sent\n",
                v.port, v.updates
            ));
        }
        match (&self.mcap, &self.mcap_error) {
            (Some(p), None) => s.push_str(&format!("mcap log: {p}\n")),
            (Some(p), Some(e)) => s.push_str(&format!(
                "mcap log: {p} stopped early ({e}); {p}.partial keeps what was written\n"
            )),
            _ => {}
        }
        s
    }
}

/// Runs the four stages as threads (the source and retarget stages in one)
/// until the episodes are done, the source
/// ends or `control.stop` is set. A stage that fails or panics stops the
/// others (the simulator ends the session on its next control step); the
/// error names the stage that failed first, not the stages that stopped
/// because it did.
pub fn run_session(cfg: &SessionConfig, control: &SessionControl) -> Result<SessionReport> {
    match ShmNode::clean_dead_nodes() {
        Ok(0) => {}
        Ok(n) => tracing::info!("cleaned the shared-memory resources of {n} dead nodes"),
        Err(e) => tracing::warn!("could not look for dead nodes: {e}"),
    }
    // The view starts first: the simulator waits for it when there is one.
    let asked = cfg.view.is_some();
    let (viewer, cfg) = start_view(cfg);
    if asked {
        control.live.view_started(viewer.as_ref().map(|v| v.port()));
    }
    let cfg = &cfg;
    let (source, retarget, sim, recorder, view) = std::thread::scope(|s| {
        let view = viewer.map(|v| {
            s.spawn(move || run_stage("view", control, || stages::view::run_view(cfg, control, v)))
        });
        let source_and_retarget = s.spawn(|| {
            run_stage("source and retarget", control, || {
                stages::run_source_and_retarget(cfg, control)
            })
        });
        let recorder =
            s.spawn(|| run_stage("recorder", control, || stages::run_recorder(cfg, control)));
        let sim = s.spawn(|| run_stage("sim", control, || stages::run_sim(cfg, control)));
        let (source, retarget) = match joined("source and retarget", source_and_retarget.join()) {
            Ok((source, retarget)) => (Ok(source), Ok(retarget)),
            Err(e) => (Err(e), Err(anyhow!("the source stage failed"))),
        };
        (
            source,
            retarget,
            joined("sim", sim.join()),
            joined("recorder", recorder.join()),
            view.map(|v| joined("view", v.join())),
        )
    });
    let failures = [
        source.as_ref().err(),
        retarget.as_ref().err(),
        sim.as_ref().err(),
        recorder.as_ref().err(),
        view.as_ref().and_then(|v| v.as_ref().err()),
    ];
    if let Some(e) = failures
        .iter()
        .flatten()
        .find(|e| e.downcast_ref::<PeerLost>().is_none())
        .or(failures.iter().flatten().next())
    {
        return Err(anyhow!("{e:#}"));
    }
    let mut report = SessionReport::new(cfg, source?, retarget?, sim?, recorder?);
    report.view = view.transpose()?;
    Ok(report)
}

/// Starts the live view `cfg` asks for; a view that cannot start (its port
/// taken by another session, say) is a warning, and the session runs
/// without one.
pub fn start_view(cfg: &SessionConfig) -> (Option<stages::view::Viewer>, SessionConfig) {
    let mut cfg = cfg.clone();
    let Some(addr) = cfg.view.clone() else {
        return (None, cfg);
    };
    match stages::view::Viewer::start(&addr, &cfg.spec, cfg.side) {
        Ok(v) => {
            tracing::info!(
                "live view on ws://{}:{} (Foxglove: Open connection → Foxglove WebSocket)",
                addr.host,
                v.port()
            );
            (Some(v), cfg)
        }
        Err(e) => {
            tracing::warn!(
                "{e:#}; the session runs without the live view (--view PORT picks another port)"
            );
            cfg.view = None;
            (None, cfg)
        }
    }
}

/// Runs one stage's loop: an error or a panic becomes an error naming the
/// stage, and asks the other stages to stop.
fn run_stage<T>(
    name: &str,
    control: &SessionControl,
    stage: impl FnOnce() -> Result<T>,
) -> Result<T> {
    let result = match std::panic::catch_unwind(std::panic::AssertUnwindSafe(stage)) {
        Ok(r) => r,
        Err(panic) => Err(anyhow!("panicked: {}", panic_message(panic.as_ref()))),
    };
    result.map_err(|e| {
        control.stop.store(true, Ordering::Relaxed);
        e.context(format!("{name} stage"))
    })
}

/// The message a panic was raised with.
fn panic_message(panic: &(dyn std::any::Any + Send)) -> &str {
    panic
        .downcast_ref::<&str>()
        .copied()
        .or_else(|| panic.downcast_ref::<String>().map(String::as_str))
        .unwrap_or("(no message)")
}

/// A stage thread's result ([`run_stage`] already caught its panics).
fn joined<T>(name: &str, r: std::thread::Result<Result<T>>) -> Result<T> {
    r.map_err(|_| anyhow!("{name} stage: its thread panicked"))?
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panicking_stage_becomes_an_error_naming_it_and_stops_the_session() {
        let control = SessionControl::default();
        let r: Result<()> = run_stage("retarget", &control, || panic!("boom at frame 3"));
        let e = r.expect_err("a panic is an error");
        assert_eq!(
            format!("{e:#}"),
            "retarget stage: panicked: boom at frame 3"
        );
        assert!(control.stop.load(Ordering::Relaxed));

        let control = SessionControl::default();
        let r = run_stage("sim", &control, || Ok(3));
        assert_eq!(r.expect("no failure"), 3);
        assert!(!control.stop.load(Ordering::Relaxed));
    }
}
