//! What the checks of the pipeline messages rest on. Any process can
//! publish on a session's topics, so a stage trusts nothing it reads: every
//! number is finite and in range, every kind and flag is known (each
//! message's `check`, in [`super::payload`]), and no message is stamped
//! ahead of the reader's clock ([`not_ahead`]). [`Fault`] says what failed;
//! a stage drops the message and counts it in its [`FaultCounts`].

use serde::Serialize;

/// Largest translation a pose in a message may have (m): far beyond any
/// tracking volume, so only a corrupt value exceeds it.
pub const MAX_POSITION_M: f32 = 100.0;

/// Largest magnitude of an entry of a pose's rotation part: 1 for a
/// rotation, with room for any tolerance the frame validator is given.
const MAX_ROTATION_ENTRY: f32 = 1.5;

/// Largest joint target a command may carry (rad): beyond every joint's range.
pub const MAX_TARGET_RAD: f32 = 4.0 * std::f32::consts::PI;

/// How far ahead of its reader's session clock a message may be stamped (s).
pub const MAX_LEAD_S: f64 = 0.05;

/// Why a message read from shared memory was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Fault {
    /// A NaN or infinite value.
    #[error("non-finite {0}")]
    NonFinite(&'static str),
    /// A finite value outside its range.
    #[error("{0} out of range")]
    OutOfRange(&'static str),
    /// A kind or flag bit the pipeline does not define.
    #[error("unknown {0}")]
    Unknown(&'static str),
    /// Stamped more than [`MAX_LEAD_S`] ahead of the reader's clock.
    #[error("{0} stamped in the future")]
    Future(&'static str),
}

/// Messages a stage dropped, by [`Fault`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct FaultCounts {
    /// NaN or infinite values.
    pub non_finite: u64,
    /// Values out of range.
    pub out_of_range: u64,
    /// Unknown kinds or flags.
    pub unknown: u64,
    /// Stamped in the future.
    pub future: u64,
}

impl FaultCounts {
    /// Counts one dropped message.
    pub fn add(&mut self, fault: Fault) {
        match fault {
            Fault::NonFinite(_) => self.non_finite += 1,
            Fault::OutOfRange(_) => self.out_of_range += 1,
            Fault::Unknown(_) => self.unknown += 1,
            Fault::Future(_) => self.future += 1,
        }
    }

    /// Adds the counts of `other`.
    pub fn merge(&mut self, other: &FaultCounts) {
        self.non_finite += other.non_finite;
        self.out_of_range += other.out_of_range;
        self.unknown += other.unknown;
        self.future += other.future;
    }

    /// Messages dropped in all.
    pub fn total(&self) -> u64 {
        self.non_finite + self.out_of_range + self.unknown + self.future
    }
}

/// `Ok` when `time_s` (a message's session time) is at most [`MAX_LEAD_S`]
/// ahead of the reader's session clock `now_s`.
pub fn not_ahead(what: &'static str, time_s: f64, now_s: f64) -> Result<(), Fault> {
    if time_s.is_nan() {
        Err(Fault::NonFinite(what))
    } else if time_s > now_s + MAX_LEAD_S {
        Err(Fault::Future(what))
    } else {
        Ok(())
    }
}

pub(super) fn finite(what: &'static str, values: &[f32]) -> Result<(), Fault> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(Fault::NonFinite(what))
    }
}

pub(super) fn finite_time(what: &'static str, t: f64) -> Result<(), Fault> {
    if t.is_finite() {
        Ok(())
    } else {
        Err(Fault::NonFinite(what))
    }
}

pub(super) fn session_time(what: &'static str, t: f64) -> Result<(), Fault> {
    finite_time(what, t)?;
    if t < 0.0 {
        return Err(Fault::OutOfRange(what));
    }
    Ok(())
}

/// A column-major 4x4 pose: finite, a bounded rotation part and translation.
pub(super) fn pose(what: &'static str, m: &[f32; 16]) -> Result<(), Fault> {
    finite(what, m)?;
    let rotation_ok = (0..3).all(|c| (0..3).all(|r| m[4 * c + r].abs() <= MAX_ROTATION_ENTRY));
    let translation_ok = m[12..15].iter().all(|v| v.abs() <= MAX_POSITION_M);
    if rotation_ok && translation_ok {
        Ok(())
    } else {
        Err(Fault::OutOfRange(what))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_message_ahead_of_the_clock_is_future_and_counts() {
        assert_eq!(not_ahead("frame", 10.0, 10.0), Ok(()));
        assert_eq!(not_ahead("frame", 10.04, 10.0), Ok(()));
        let f = not_ahead("frame", 11.0, 10.0).unwrap_err();
        assert_eq!(f.to_string(), "frame stamped in the future");
        let mut n = FaultCounts::default();
        n.add(f);
        n.add(Fault::NonFinite("x"));
        assert_eq!((n.future, n.non_finite, n.total()), (1, 1, 2));
    }
}
