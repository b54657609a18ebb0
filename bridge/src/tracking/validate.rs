//! Frame validation: every frame from every source passes through a
//! [`FrameValidator`] before it reaches retargeting.
//!
//! A frame is checked, in this order, and the first failure drops it:
//!
//! 1. **non-finite**: capture time and every matrix element finite;
//! 2. **not a rotation**: every matrix has a 3x3 block with
//!    `|det R - 1| <= rotation_tol` and `max |RᵀR - I| <= rotation_tol`,
//!    and a last row within `rotation_tol` of `[0, 0, 0, 1]`;
//! 3. **absurd position**: head and wrists (world) within
//!    `max_world_position_m` of the world origin, wrist-local joints within
//!    `max_local_position_m` of the wrist;
//! 4. **duplicate**: head and both hands bit-identical to the last accepted
//!    frame (a re-sent sample, whatever its timestamp or seq);
//! 5. **out of order**: capture time not after the last accepted frame's
//!    (a stale repeat of old data, or reordering on the network);
//! 6. **future**: with a receive time ([`FrameValidator::push_received`]),
//!    a capture time more than `max_ahead_s` ahead of the receive clock,
//!    which is the last accepted frame's capture time plus the receive time
//!    elapsed since it arrived (so the two clocks need no common origin);
//! 7. **wrist jump**: a wrist more than `max_wrist_jump_m` from the same
//!    hand's wrist in the last accepted frame, whatever the time between
//!    them. A jump that persists is re-acquired: once a frame was dropped
//!    for that hand's jump, a later one more than `jump_window_s` after the
//!    last accepted frame (or one that starts a new time base) is accepted
//!    where it is, so a real relocation locks the stream out for at most
//!    `jump_window_s`.
//!
//! **Time base reset.** A sender whose clock restarts (or steps), or one
//! bogus far-future frame that got accepted, would otherwise make every
//! later frame out of order or future for good. A frame more than
//! `time_reset_s` behind the last accepted one, or one dropped as future,
//! is a candidate for a new time base; `time_reset_frames` consecutive
//! candidates that are in order among themselves (and, with receive times,
//! not ahead of each other's receive clock) start one: the last is checked
//! on (wrist jump) and accepted as the new reference, and the candidates
//! dropped before it are re-counted from `out_of_order` / `future` to
//! `time_base_reset`. Any other frame that reaches the time checks ends
//! the run of candidates.
//!
//! Decode errors (bad JSON, wrong joint set, bad binary framing) are counted
//! with [`FrameValidator::count_decode_error`], so one [`DropCounts`] covers
//! the whole stream.
//!
//! **Staleness is flagged per hand, not dropped.** The headset reports a lost
//! hand by freezing its last pose. A hand whose poses are bit-identical to
//! the previous accepted frame's for more than `stale_after_s` of capture
//! time is reported as [`HandStatus::Stale`] in the accepted frame; the
//! other hand and the head still flow. What to do with a stale hand (hold
//! the robot, release) is the consumer's decision. A source that stops
//! sending altogether produces no frames at all; timing that out is the
//! pipeline's job.

use nalgebra::{Matrix3, Matrix4};

use super::error::{DropKind, FrameError};
use super::frame::{Hand, Side, TrackingFrame, JOINT_NAMES};

/// Thresholds of the validator.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct ValidatorConfig {
    /// Tolerance on `det R = 1`, on `RᵀR = I` (max element) and on the last
    /// row `[0, 0, 0, 1]`.
    pub rotation_tol: f32,
    /// Largest distance of the head or a wrist from the world origin (m).
    pub max_world_position_m: f32,
    /// Largest distance of a wrist-local joint from the wrist (m).
    pub max_local_position_m: f32,
    /// Largest wrist move between consecutive accepted frames (m).
    pub max_wrist_jump_m: f32,
    /// A wrist that keeps jumping is re-acquired once its frames are this
    /// much newer than the last accepted one (s).
    pub jump_window_s: f64,
    /// A hand unchanged for longer than this is flagged stale (s).
    pub stale_after_s: f64,
    /// Largest lead of a capture time over the receive clock (s); only
    /// frames pushed with a receive time are checked.
    pub max_ahead_s: f64,
    /// A frame this much behind the last accepted one (s), or a future one,
    /// is a candidate for a new time base.
    pub time_reset_s: f64,
    /// Consecutive candidates that start a new time base.
    pub time_reset_frames: usize,
}

impl Default for ValidatorConfig {
    fn default() -> Self {
        ValidatorConfig {
            rotation_tol: 1e-3,
            max_world_position_m: 3.0,
            max_local_position_m: 0.5,
            max_wrist_jump_m: 0.4,
            jump_window_s: 0.25,
            stale_after_s: 0.15,
            max_ahead_s: 0.5,
            time_reset_s: 1.0,
            time_reset_frames: 3,
        }
    }
}

/// Why the validator dropped a frame; renders as one line.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DropReason {
    /// The frame could not be decoded.
    #[error("{0}")]
    Decode(FrameError),
    /// A NaN or infinite value.
    #[error("{what}: non-finite value")]
    NonFinite {
        /// Where (`timestamp`, `headMatrix`, `leftHand.thumbTip`, ...).
        what: String,
    },
    /// A matrix that is not a rigid transform.
    #[error("{what}: not a rotation (det {det:.4}, max |RᵀR - I| {ortho_err:.2e}, last-row error {row_err:.2e})")]
    NotRotation {
        /// Which matrix.
        what: String,
        /// Determinant of its 3x3 block.
        det: f32,
        /// Largest element of `RᵀR - I`.
        ortho_err: f32,
        /// Largest deviation of the last row from `[0, 0, 0, 1]`.
        row_err: f32,
    },
    /// A position beyond the configured bounds.
    #[error("{what}: position {metres:.3} m is beyond {limit:.3} m")]
    AbsurdPosition {
        /// Which matrix.
        what: String,
        /// Its distance from the origin (world) or wrist (local).
        metres: f32,
        /// The bound.
        limit: f32,
    },
    /// A wrist moved too far since the last accepted frame.
    #[error("{side}: wrist jumped {metres:.3} m (limit {limit:.3} m)")]
    WristJump {
        /// Which hand.
        side: Side,
        /// How far.
        metres: f32,
        /// The bound.
        limit: f32,
    },
    /// Same head and hands as the last accepted frame.
    #[error("duplicate of the previous frame (seq {previous_seq})")]
    Duplicate {
        /// Seq of the accepted frame it repeats.
        previous_seq: u64,
    },
    /// Capture time not after the last accepted frame's.
    #[error("capture time {time_s} s is not after the previous {previous_s} s")]
    OutOfOrder {
        /// This frame's capture time.
        time_s: f64,
        /// The last accepted capture time.
        previous_s: f64,
    },
    /// Capture time too far ahead of the receive clock.
    #[error(
        "capture time {time_s} s is {ahead_s:.3} s ahead of the receive clock (limit {limit_s} s)"
    )]
    Future {
        /// This frame's capture time.
        time_s: f64,
        /// How far ahead of the receive clock (s).
        ahead_s: f64,
        /// The bound (s).
        limit_s: f64,
    },
}

impl DropReason {
    /// The category this drop counts under.
    pub fn kind(&self) -> DropKind {
        match self {
            DropReason::Decode(e) => e.kind(),
            DropReason::NonFinite { .. } => DropKind::NonFinite,
            DropReason::NotRotation { .. } => DropKind::NotRotation,
            DropReason::AbsurdPosition { .. } => DropKind::AbsurdPosition,
            DropReason::WristJump { .. } => DropKind::WristJump,
            DropReason::Duplicate { .. } => DropKind::Duplicate,
            DropReason::OutOfOrder { .. } => DropKind::OutOfOrder,
            DropReason::Future { .. } => DropKind::Future,
        }
    }
}

/// Dropped frames, counted by [`DropKind`]; serialises as a flat JSON
/// object (`{"malformed": 0, "joint_set": 2, ...}`; missing keys read as 0).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct DropCounts {
    /// Undecodable frames.
    pub malformed: u64,
    /// Wrong joint count or unknown joint name.
    pub joint_set: u64,
    /// NaN or infinite values.
    pub non_finite: u64,
    /// Matrices that are not rigid transforms.
    pub not_rotation: u64,
    /// Positions beyond bounds.
    pub absurd_position: u64,
    /// Wrist jumps.
    pub wrist_jump: u64,
    /// Re-sent identical frames.
    pub duplicate: u64,
    /// Frames not newer than the last accepted one.
    pub out_of_order: u64,
    /// Payloads or lines over [`super::MAX_FRAME_BYTES`].
    pub oversized: u64,
    /// Frames too far ahead of the receive clock.
    pub future: u64,
    /// Frames dropped while a new time base was confirmed.
    pub time_base_reset: u64,
    /// Frames that waited in the receive queue past their useful age.
    pub late: u64,
}

impl DropCounts {
    /// Count one drop of `kind`.
    pub fn add(&mut self, kind: DropKind) {
        *self.slot(kind) += 1;
    }

    /// The count for `kind`.
    pub fn get(&self, kind: DropKind) -> u64 {
        match kind {
            DropKind::Malformed => self.malformed,
            DropKind::JointSet => self.joint_set,
            DropKind::NonFinite => self.non_finite,
            DropKind::NotRotation => self.not_rotation,
            DropKind::AbsurdPosition => self.absurd_position,
            DropKind::WristJump => self.wrist_jump,
            DropKind::Duplicate => self.duplicate,
            DropKind::OutOfOrder => self.out_of_order,
            DropKind::Oversized => self.oversized,
            DropKind::Future => self.future,
            DropKind::TimeBaseReset => self.time_base_reset,
            DropKind::Late => self.late,
        }
    }

    fn slot(&mut self, kind: DropKind) -> &mut u64 {
        match kind {
            DropKind::Malformed => &mut self.malformed,
            DropKind::JointSet => &mut self.joint_set,
            DropKind::NonFinite => &mut self.non_finite,
            DropKind::NotRotation => &mut self.not_rotation,
            DropKind::AbsurdPosition => &mut self.absurd_position,
            DropKind::WristJump => &mut self.wrist_jump,
            DropKind::Duplicate => &mut self.duplicate,
            DropKind::OutOfOrder => &mut self.out_of_order,
            DropKind::Oversized => &mut self.oversized,
            DropKind::Future => &mut self.future,
            DropKind::TimeBaseReset => &mut self.time_base_reset,
            DropKind::Late => &mut self.late,
        }
    }

    /// Adds every count of `other`.
    pub fn merge(&mut self, other: &DropCounts) {
        self.malformed += other.malformed;
        self.joint_set += other.joint_set;
        self.non_finite += other.non_finite;
        self.not_rotation += other.not_rotation;
        self.absurd_position += other.absurd_position;
        self.wrist_jump += other.wrist_jump;
        self.duplicate += other.duplicate;
        self.out_of_order += other.out_of_order;
        self.oversized += other.oversized;
        self.future += other.future;
        self.time_base_reset += other.time_base_reset;
        self.late += other.late;
    }

    /// All drops.
    pub fn total(&self) -> u64 {
        self.malformed
            + self.joint_set
            + self.non_finite
            + self.not_rotation
            + self.absurd_position
            + self.wrist_jump
            + self.duplicate
            + self.out_of_order
            + self.oversized
            + self.future
            + self.time_base_reset
            + self.late
    }
}

/// Running totals of a validator; serialisable for `--json` reports.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ValidationStats {
    /// Frames accepted.
    pub accepted: u64,
    /// Frames dropped, by reason.
    pub dropped: DropCounts,
    /// Accepted frames whose left hand was flagged stale.
    pub stale_left: u64,
    /// Accepted frames whose right hand was flagged stale.
    pub stale_right: u64,
}

/// The state of one hand in an accepted frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HandStatus {
    /// Not in the frame.
    Absent,
    /// Tracked and moving (or frozen for less than `stale_after_s`).
    Live,
    /// Pose frozen for `frozen_s` seconds, more than `stale_after_s`.
    Stale {
        /// How long the pose has been unchanged.
        frozen_s: f64,
    },
}

/// A frame the validator let through, with per-hand status.
#[derive(Debug, Clone, PartialEq)]
pub struct Accepted {
    /// The frame, unchanged.
    pub frame: TrackingFrame,
    /// Left hand status.
    pub left: HandStatus,
    /// Right hand status.
    pub right: HandStatus,
}

impl Accepted {
    /// Status of the hand on `side`.
    pub fn status(&self, side: Side) -> HandStatus {
        match side {
            Side::Left => self.left,
            Side::Right => self.right,
        }
    }
}

/// A frame dropped as a candidate for a new time base.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    capture_s: f64,
    received_s: Option<f64>,
    /// What it was counted as.
    kind: DropKind,
}

/// How a frame that passed the content and duplicate checks stands against
/// the current time base.
enum Timing {
    /// Newer than the last accepted frame and not in the future.
    InOrder,
    /// Dropped for its time (`candidate` when it may start a new base).
    Drop { reason: DropReason, candidate: bool },
    /// The candidate that starts a new time base, if the rest passes.
    Reset,
}

/// The stateful validator of one frame stream (see the module docs).
#[derive(Debug, Clone, Default)]
pub struct FrameValidator {
    config: ValidatorConfig,
    previous: Option<TrackingFrame>,
    /// Receive time of `previous`, when it was pushed with one (s).
    previous_received_s: Option<f64>,
    /// Per side, the capture time at which the hand's pose last changed.
    changed_at: [Option<f64>; 2],
    /// Per side, whether a frame was dropped for that wrist's jump since
    /// the last accepted frame.
    jumped: [bool; 2],
    /// The current run of time-base candidates.
    candidates: Vec<Candidate>,
    stats: ValidationStats,
}

fn side_index(side: Side) -> usize {
    match side {
        Side::Left => 0,
        Side::Right => 1,
    }
}

impl FrameValidator {
    /// A validator with `config`.
    pub fn new(config: ValidatorConfig) -> Self {
        FrameValidator {
            config,
            ..Default::default()
        }
    }

    /// The thresholds in use.
    pub fn config(&self) -> &ValidatorConfig {
        &self.config
    }

    /// Totals so far.
    pub fn stats(&self) -> &ValidationStats {
        &self.stats
    }

    /// Drops so far, by reason.
    pub fn drops(&self) -> &DropCounts {
        &self.stats.dropped
    }

    /// Count a frame that failed to decode; returns the reason it counts as.
    pub fn count_decode_error(&mut self, error: FrameError) -> DropReason {
        let reason = DropReason::Decode(error);
        self.stats.dropped.add(reason.kind());
        reason
    }

    /// Validate a decode result: decode errors are counted, frames checked
    /// (without the future check: see [`FrameValidator::push_received`]).
    pub fn push_decoded(
        &mut self,
        decoded: Result<TrackingFrame, FrameError>,
    ) -> Result<Accepted, DropReason> {
        match decoded {
            Ok(frame) => self.push(frame),
            Err(e) => Err(self.count_decode_error(e)),
        }
    }

    /// [`FrameValidator::push_decoded`] for a frame that arrived at
    /// `received_s` on the receiver's clock (s, any origin, e.g. the session
    /// clock): frames too far ahead of it are dropped as future.
    pub fn push_received(
        &mut self,
        decoded: Result<TrackingFrame, FrameError>,
        received_s: f64,
    ) -> Result<Accepted, DropReason> {
        match decoded {
            Ok(frame) => self.check_and_accept(frame, Some(received_s)),
            Err(e) => Err(self.count_decode_error(e)),
        }
    }

    /// Check `frame` against its content and the stream so far; accepted
    /// frames become the new reference, dropped ones are counted. Without a
    /// receive time there is no future check.
    pub fn push(&mut self, frame: TrackingFrame) -> Result<Accepted, DropReason> {
        self.check_and_accept(frame, None)
    }

    fn check_and_accept(
        &mut self,
        frame: TrackingFrame,
        received_s: Option<f64>,
    ) -> Result<Accepted, DropReason> {
        match self.check(&frame, received_s) {
            Ok(reset) => {
                if reset {
                    self.reset_time_base(&frame);
                }
                Ok(self.accept(frame, received_s))
            }
            Err(reason) => {
                self.stats.dropped.add(reason.kind());
                Err(reason)
            }
        }
    }

    /// `Ok(true)` when the frame is accepted and starts a new time base.
    fn check(
        &mut self,
        frame: &TrackingFrame,
        received_s: Option<f64>,
    ) -> Result<bool, DropReason> {
        check_content(frame, &self.config)?;
        let Some(prev) = &self.previous else {
            return Ok(false);
        };
        if frame.same_payload(prev) {
            return Err(DropReason::Duplicate {
                previous_seq: prev.seq,
            });
        }
        let reset = match self.timing(frame, received_s) {
            Timing::InOrder => {
                self.candidates.clear();
                false
            }
            Timing::Drop { reason, candidate } => {
                if candidate {
                    self.candidates.push(Candidate {
                        capture_s: frame.capture_time_s,
                        received_s,
                        kind: reason.kind(),
                    });
                } else {
                    self.candidates.clear();
                }
                return Err(reason);
            }
            Timing::Reset => true,
        };
        let Some(prev) = &self.previous else {
            return Ok(reset);
        };
        // Across a new time base the time since the last accepted frame is
        // unknown: a persisting jump is re-acquired at once.
        let gap_s = if reset {
            f64::INFINITY
        } else {
            frame.capture_time_s - prev.capture_time_s
        };
        for side in Side::BOTH {
            if let (Some(h), Some(p)) = (frame.hand(side), prev.hand(side)) {
                let d = (translation(&h.wrist) - translation(&p.wrist)).norm();
                let reacquire = self.jumped[side_index(side)] && gap_s > self.config.jump_window_s;
                if d > self.config.max_wrist_jump_m && !reacquire {
                    self.jumped[side_index(side)] = true;
                    return Err(DropReason::WristJump {
                        side,
                        metres: d,
                        limit: self.config.max_wrist_jump_m,
                    });
                }
            }
        }
        Ok(reset)
    }

    /// The time checks (out of order, future) and the time-base candidates.
    fn timing(&mut self, frame: &TrackingFrame, received_s: Option<f64>) -> Timing {
        let Some(prev) = &self.previous else {
            return Timing::InOrder;
        };
        let t = frame.capture_time_s;
        let reason = if t <= prev.capture_time_s {
            let candidate = prev.capture_time_s - t > self.config.time_reset_s;
            let reason = DropReason::OutOfOrder {
                time_s: t,
                previous_s: prev.capture_time_s,
            };
            (reason, candidate)
        } else {
            match ahead_s(t, received_s, prev.capture_time_s, self.previous_received_s) {
                Some(ahead) if ahead > self.config.max_ahead_s => (
                    DropReason::Future {
                        time_s: t,
                        ahead_s: ahead,
                        limit_s: self.config.max_ahead_s,
                    },
                    true,
                ),
                _ => return Timing::InOrder,
            }
        };
        let (reason, candidate) = reason;
        if !candidate {
            return Timing::Drop { reason, candidate };
        }
        // A candidate extends the run if it follows the last one in order
        // (and not ahead of it); otherwise it starts a new run.
        if let Some(last) = self.candidates.last() {
            let follows = t > last.capture_s
                && ahead_s(t, received_s, last.capture_s, last.received_s)
                    .is_none_or(|a| a <= self.config.max_ahead_s);
            if !follows {
                self.candidates.clear();
            }
        }
        if self.candidates.len() + 1 >= self.config.time_reset_frames.max(1) {
            Timing::Reset
        } else {
            Timing::Drop { reason, candidate }
        }
    }

    /// `frame` starts a new time base: the candidates dropped before it are
    /// re-counted as `time_base_reset`, and per-hand timing starts over.
    fn reset_time_base(&mut self, frame: &TrackingFrame) {
        for c in self.candidates.drain(..) {
            let slot = self.stats.dropped.slot(c.kind);
            *slot = slot.saturating_sub(1);
            self.stats.dropped.add(DropKind::TimeBaseReset);
        }
        self.changed_at = [None; 2];
        tracing::warn!(
            "tracking: new time base at capture time {} s (the last accepted frame was at {} s): the sender's clock jumped",
            frame.capture_time_s,
            self.previous.as_ref().map_or(f64::NAN, |p| p.capture_time_s)
        );
    }

    fn accept(&mut self, frame: TrackingFrame, received_s: Option<f64>) -> Accepted {
        let t = frame.capture_time_s;
        let mut status = [HandStatus::Absent; 2];
        for side in Side::BOTH {
            let i = side_index(side);
            let prev_hand = self.previous.as_ref().and_then(|p| p.hand(side));
            status[i] = match frame.hand(side) {
                None => {
                    self.changed_at[i] = None;
                    HandStatus::Absent
                }
                Some(h) => {
                    let unchanged = prev_hand.is_some_and(|p| p.same_pose(h));
                    let since = match (unchanged, self.changed_at[i]) {
                        (true, Some(since)) => since,
                        _ => t,
                    };
                    self.changed_at[i] = Some(since);
                    let frozen_s = t - since;
                    if frozen_s > self.config.stale_after_s {
                        HandStatus::Stale { frozen_s }
                    } else {
                        HandStatus::Live
                    }
                }
            };
        }
        self.stats.accepted += 1;
        if matches!(status[0], HandStatus::Stale { .. }) {
            self.stats.stale_left += 1;
        }
        if matches!(status[1], HandStatus::Stale { .. }) {
            self.stats.stale_right += 1;
        }
        self.jumped = [false; 2];
        self.candidates.clear();
        self.previous = Some(frame.clone());
        self.previous_received_s = received_s;
        Accepted {
            frame,
            left: status[0],
            right: status[1],
        }
    }
}

/// How far capture time `t`, received at `received_s`, is ahead of a
/// reference frame's capture time advanced by the receive time elapsed since
/// it arrived; `None` without both receive times.
fn ahead_s(
    t: f64,
    received_s: Option<f64>,
    ref_capture_s: f64,
    ref_received_s: Option<f64>,
) -> Option<f64> {
    match (received_s, ref_received_s) {
        (Some(r), Some(r0)) => Some(t - (ref_capture_s + (r - r0))),
        _ => None,
    }
}

fn translation(m: &Matrix4<f32>) -> nalgebra::Vector3<f32> {
    m.fixed_view::<3, 1>(0, 3).into_owned()
}

/// The content checks (1-3 in the module docs), without stream state.
pub fn check_content(frame: &TrackingFrame, config: &ValidatorConfig) -> Result<(), DropReason> {
    if !frame.capture_time_s.is_finite() {
        return Err(DropReason::NonFinite {
            what: "timestamp".into(),
        });
    }
    check_matrix(&frame.head, config.max_world_position_m, config, || {
        "headMatrix".into()
    })?;
    for side in Side::BOTH {
        if let Some(h) = frame.hand(side) {
            check_hand(h, side, config)?;
        }
    }
    Ok(())
}

fn check_hand(h: &Hand, side: Side, config: &ValidatorConfig) -> Result<(), DropReason> {
    check_matrix(&h.wrist, config.max_world_position_m, config, || {
        format!("{side}.wrist")
    })?;
    for (name, j) in JOINT_NAMES.iter().zip(&h.joints) {
        check_matrix(j, config.max_local_position_m, config, || {
            format!("{side}.{name}")
        })?;
    }
    if let Some(fa) = &h.forearm {
        for (name, j) in super::frame::FOREARM_JOINT_NAMES.iter().zip(fa) {
            check_matrix(j, config.max_local_position_m, config, || {
                format!("{side}.{name}")
            })?;
        }
    }
    Ok(())
}

fn check_matrix(
    m: &Matrix4<f32>,
    max_position: f32,
    config: &ValidatorConfig,
    what: impl Fn() -> String,
) -> Result<(), DropReason> {
    if m.iter().any(|x| !x.is_finite()) {
        return Err(DropReason::NonFinite { what: what() });
    }
    let r: Matrix3<f32> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let det = r.determinant();
    let ortho_err = (r.transpose() * r - Matrix3::identity()).amax();
    let row_err = (0..4)
        .map(|c| (m[(3, c)] - if c == 3 { 1.0 } else { 0.0 }).abs())
        .fold(0.0f32, f32::max);
    let tol = config.rotation_tol;
    // Written so that a NaN from overflowing products also fails.
    let ok = (det - 1.0).abs() <= tol && ortho_err <= tol && row_err <= tol;
    if !ok {
        return Err(DropReason::NotRotation {
            what: what(),
            det,
            ortho_err,
            row_err,
        });
    }
    let metres = translation(m).norm();
    if metres.is_nan() || metres > max_position {
        return Err(DropReason::AbsurdPosition {
            what: what(),
            metres,
            limit: max_position,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_serialise_flat() {
        let mut c = DropCounts::default();
        c.add(DropKind::WristJump);
        c.add(DropKind::WristJump);
        assert_eq!(c.get(DropKind::WristJump), 2);
        assert_eq!(c.total(), 2);
        let v = serde_json::to_value(c).unwrap_or_default();
        assert_eq!(v["wrist_jump"], 2);
        assert_eq!(v["duplicate"], 0);
    }

    #[test]
    fn reflection_is_not_a_rotation() {
        let mut f = TrackingFrame::empty(0, 0.0);
        f.head[(0, 0)] = -1.0;
        let e = check_content(&f, &ValidatorConfig::default());
        assert!(matches!(e, Err(DropReason::NotRotation { .. })), "{e:?}");
    }
}
