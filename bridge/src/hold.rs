//! How the control loop samples the command stream between frames.
//!
//! Commands arrive at the tracking rate (90 Hz from a Vision Pro) and the
//! controller ticks at 100 Hz, so one tick in ten finds no new command.
//! Holding the last one (zero-order hold) makes the commanded joint
//! trajectory stop for a tick and then jump two frames' worth: a 10 Hz
//! beat in the robot's motion and in every recorded action. The
//! first-order hold extrapolates the two newest commands to the tick's
//! moment, at most one frame interval ahead, so a steady hand motion gives
//! a steady command at the control rate (and the tick is not a frame late
//! on average either).

use serde::{Deserialize, Serialize};

use crate::shm::Targets;

/// How the control loop turns the newest commands into this tick's targets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HoldMode {
    /// The newest command as it is until the next one arrives.
    Zero,
    /// The two newest commands extrapolated to the tick's moment, at most
    /// one frame interval ahead.
    #[default]
    Linear,
}

/// A command with the capture time of the frame behind it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedTargets {
    /// Joint targets.
    pub targets: Targets,
    /// Capture time of the frame (s).
    pub time_s: f64,
}

/// Frame intervals above this are gaps (dropped frames, a paused stream):
/// nothing is extrapolated across them (s).
pub const MAX_INTERVAL_S: f64 = 0.05;

/// This tick's targets from the newest command `latest`, the one before it
/// `previous` (same episode, neither stale), and the age of `latest`'s
/// frame at the tick (s).
pub fn sample(
    mode: HoldMode,
    previous: Option<&TimedTargets>,
    latest: &TimedTargets,
    age_s: f64,
) -> Targets {
    let Some(prev) = previous.filter(|_| mode == HoldMode::Linear) else {
        return latest.targets;
    };
    let interval = latest.time_s - prev.time_s;
    if !(interval > 0.0 && interval <= MAX_INTERVAL_S && age_s.is_finite()) {
        return latest.targets;
    }
    let ahead = (age_s / interval).clamp(0.0, 1.0) as f32;
    std::array::from_fn(|i| {
        let (a, b) = (prev.targets[i], latest.targets[i]);
        b + (b - a) * ahead
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(x: f32, t: f64) -> TimedTargets {
        TimedTargets {
            targets: [x; crate::shm::ACTION_CAPACITY],
            time_s: t,
        }
    }

    /// A ramp sampled by 90 Hz frames and read by 100 Hz ticks: the
    /// zero-order hold repeats a command every tenth tick, the first-order
    /// hold gives every tick the same increment.
    #[test]
    fn a_steady_motion_gives_steady_increments_at_the_control_rate() {
        let speed = 1.0f32;
        let frame = |k: usize| at(speed * k as f32 / 90.0, k as f64 / 90.0);
        let run = |mode| {
            (10..=70)
                .map(|n| {
                    let t = n as f64 / 100.0;
                    let k = (t * 90.0 + 1e-9).floor() as usize;
                    let prev = (k > 0).then(|| frame(k - 1));
                    let latest = frame(k);
                    sample(mode, prev.as_ref(), &latest, t - latest.time_s)[0]
                })
                .collect::<Vec<_>>()
        };
        let steps = |v: Vec<f32>| v.windows(2).map(|w| w[1] - w[0]).collect::<Vec<_>>();
        let zero = steps(run(HoldMode::Zero));
        assert!(
            zero.iter().any(|d| d.abs() < 1e-6),
            "zero-order hold repeats"
        );
        for d in steps(run(HoldMode::Linear)) {
            assert!((d - 0.01).abs() < 1e-4, "increment {d}");
        }
    }

    #[test]
    fn extrapolates_at_most_one_interval_and_never_across_gaps() {
        let (a, b) = (at(0.0, 1.0), at(1.0, 1.01));
        assert_eq!(sample(HoldMode::Linear, Some(&a), &b, 0.005)[3], 1.5);
        assert_eq!(sample(HoldMode::Linear, Some(&a), &b, 0.5)[3], 2.0);
        assert_eq!(sample(HoldMode::Linear, Some(&a), &b, -0.1)[3], 1.0);
        assert_eq!(sample(HoldMode::Linear, None, &b, 0.005)[3], 1.0);
        assert_eq!(sample(HoldMode::Zero, Some(&a), &b, 0.005)[3], 1.0);
        let gap = at(0.0, 0.5);
        assert_eq!(sample(HoldMode::Linear, Some(&gap), &b, 0.005)[3], 1.0);
        assert_eq!(sample(HoldMode::Linear, Some(&b), &b, 0.005)[3], 1.0);
        assert_eq!(sample(HoldMode::Linear, Some(&a), &b, f64::NAN)[3], 1.0);
    }
}
