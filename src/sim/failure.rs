//! Why an episode failed: [`FailureMode`], classified from a task's
//! [`Progress`] at the end of an unsuccessful episode. Evaluation, the
//! expert and teleop tag recorded episodes with it (`failure:NAME`).

use serde::Serialize;

use super::task::{Progress, TaskKind};

/// Why an episode failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureMode {
    /// The cube was never lifted above the threshold.
    NeverGrasped,
    /// Lifted, then dropped (or knocked off) before the goal.
    DroppedInTransport,
    /// Pick-and-place: carried into the target area but not set down there.
    NotReleased,
    /// Lifted and not dropped, but the time ran out (e.g. not held long enough).
    TimedOut,
    /// The physics diverged under the policy's commands.
    Diverged,
}

impl FailureMode {
    /// How an episode of task `kind` that ended without success with
    /// progress `p` failed (never [`FailureMode::Diverged`], which the
    /// simulator reports as an error instead of an episode's end).
    pub fn classify(kind: TaskKind, p: &Progress) -> FailureMode {
        if !kind.has_object() {
            // Hand-pose has nothing to grasp: it only runs out of time.
            FailureMode::TimedOut
        } else if !p.ever_lifted {
            FailureMode::NeverGrasped
        } else if kind == TaskKind::PickPlace && p.reached_target {
            FailureMode::NotReleased
        } else if p.dropped || p.fell {
            FailureMode::DroppedInTransport
        } else {
            FailureMode::TimedOut
        }
    }

    /// The snake_case name (as in JSON reports and rollout tags).
    pub fn name(self) -> &'static str {
        match self {
            FailureMode::NeverGrasped => "never_grasped",
            FailureMode::DroppedInTransport => "dropped_in_transport",
            FailureMode::NotReleased => "not_released",
            FailureMode::TimedOut => "timed_out",
            FailureMode::Diverged => "diverged",
        }
    }

    /// The dataset tag of an episode that failed this way: `failure:NAME`.
    pub fn tag(self) -> String {
        format!("failure:{}", self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failure_names_are_their_json_names() {
        use FailureMode::*;
        for f in [
            NeverGrasped,
            DroppedInTransport,
            NotReleased,
            TimedOut,
            Diverged,
        ] {
            let json = serde_json::to_string(&f).unwrap();
            assert_eq!(json, format!("\"{}\"", f.name()));
        }
    }

    #[test]
    fn a_failed_episode_is_classified_by_how_far_it_got() {
        let p = |ever_lifted, dropped, reached_target| Progress {
            ever_lifted,
            dropped,
            reached_target,
            ..Progress::default()
        };
        let c = FailureMode::classify;
        assert_eq!(
            c(TaskKind::Lift, &p(false, false, false)),
            FailureMode::NeverGrasped
        );
        assert_eq!(
            c(TaskKind::Lift, &p(true, true, false)),
            FailureMode::DroppedInTransport
        );
        assert_eq!(
            c(TaskKind::Lift, &p(true, false, true)),
            FailureMode::TimedOut
        );
        assert_eq!(
            c(TaskKind::PickPlace, &p(true, true, true)),
            FailureMode::NotReleased
        );
        assert_eq!(
            c(TaskKind::PickPlace, &p(true, false, false)),
            FailureMode::TimedOut
        );
    }
}
