//! Typed views over the control signals the pipeline messages carry as plain
//! `u32` fields: the [`StepKind`] of a [`StepMsg`](super::StepMsg) and the
//! flag sets [`FrameFlags`], [`CommandFlags`] and [`StepFlags`].
//!
//! The bit values are the wire format (shared memory between processes, and
//! the `flag_bits` of the MCAP log), so they never change; each flag set's
//! `NAMES` table is the one place that names its bits (the MCAP log's
//! `flags` arrays and schemas read it).

use std::ops::{BitOr, BitOrAssign};

/// What a [`StepMsg`](super::StepMsg) reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StepKind {
    /// An episode was reset; the message's `obs` is its first observation.
    Reset,
    /// One control step.
    Step,
    /// The session ends; no more messages follow.
    End,
}

impl StepKind {
    /// Every kind, in wire order.
    pub const ALL: [StepKind; 3] = [StepKind::Reset, StepKind::Step, StepKind::End];

    /// The kind's value on the wire.
    pub const fn wire(self) -> u32 {
        match self {
            StepKind::Reset => 0,
            StepKind::Step => 1,
            StepKind::End => 2,
        }
    }

    /// The kind with wire value `value`, if it is one.
    pub const fn from_wire(value: u32) -> Option<StepKind> {
        match value {
            0 => Some(StepKind::Reset),
            1 => Some(StepKind::Step),
            2 => Some(StepKind::End),
            _ => None,
        }
    }

    /// The kind's name in logs: `reset`, `step` or `end`.
    pub const fn name(self) -> &'static str {
        match self {
            StepKind::Reset => "reset",
            StepKind::Step => "step",
            StepKind::End => "end",
        }
    }
}

/// Defines a flag set: a `u32` newtype with one associated constant per
/// flag, the `NAMES` table, set operations and `|`.
macro_rules! wire_flags {
    (
        $(#[$meta:meta])*
        $set:ident {
            $( $(#[$flag_meta:meta])* $flag:ident = $bit:expr, $label:literal; )*
        }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
        pub struct $set(u32);

        impl $set {
            $( $(#[$flag_meta])* pub const $flag: $set = $set($bit); )*

            /// No flag set.
            pub const EMPTY: $set = $set(0);

            /// The bits of every named flag.
            const KNOWN_BITS: u32 = 0 $(| $bit)*;

            /// Every flag with its name in logs, in bit order.
            pub const NAMES: &'static [($set, &'static str)] = &[$( ($set::$flag, $label) ),*];

            /// The set with wire bits `bits` (unknown bits are kept).
            pub const fn from_bits(bits: u32) -> $set {
                $set(bits)
            }

            /// The set's wire bits.
            pub const fn bits(self) -> u32 {
                self.0
            }

            /// Whether every set bit is a named flag.
            pub const fn is_known(self) -> bool {
                self.0 & !Self::KNOWN_BITS == 0
            }

            /// Whether every flag of `other` is set.
            pub const fn contains(self, other: $set) -> bool {
                self.0 & other.0 == other.0
            }

            /// Whether any flag of `other` is set.
            pub const fn intersects(self, other: $set) -> bool {
                self.0 & other.0 != 0
            }

            /// The flags of both sets.
            pub const fn union(self, other: $set) -> $set {
                $set(self.0 | other.0)
            }

            /// Sets `flag` when `on`.
            pub fn set_if(&mut self, flag: $set, on: bool) {
                if on {
                    self.0 |= flag.0;
                }
            }

            /// The names of the set flags in bit order, then `bit_N` for each
            /// set bit without a name.
            pub fn names(self) -> Vec<String> {
                let mut out: Vec<String> = Self::NAMES
                    .iter()
                    .filter(|(f, _)| self.contains(*f))
                    .map(|(_, n)| n.to_string())
                    .collect();
                out.extend(
                    (0..32)
                        .filter(|i| self.0 & !Self::KNOWN_BITS & (1 << i) != 0)
                        .map(|i| format!("bit_{i}")),
                );
                out
            }
        }

        impl BitOr for $set {
            type Output = $set;
            fn bitor(self, other: $set) -> $set {
                self.union(other)
            }
        }

        impl BitOrAssign for $set {
            fn bitor_assign(&mut self, other: $set) {
                self.0 |= other.0;
            }
        }
    };
}

wire_flags! {
    /// Flags of a [`FrameMsg`](super::FrameMsg): set on the pipeline's clock
    /// signals, clear on a tracking frame.
    FrameFlags {
        /// Not a frame but a clock tick: the source has delivered every frame
        /// due by the message's `session_time_s` (paced replay keeps the
        /// stages in lock-step).
        TICK = 1, "tick";
        /// The source is exhausted; nothing follows.
        END = 2, "end";
    }
}

wire_flags! {
    /// Flags of a [`CommandMsg`](super::CommandMsg).
    CommandFlags {
        /// The retargeter was calibrated (the targets are meaningful).
        CALIBRATED = 1, "calibrated";
        /// The frame's hand was stale (frozen).
        HAND_STALE = 2, "hand_stale";
        /// The frame had no operator hand.
        HAND_LOST = 4, "hand_lost";
        /// A forwarded clock tick ([`FrameFlags::TICK`]); no targets.
        TICK = 8, "tick";
        /// The source ended ([`FrameFlags::END`]).
        END = 16, "end";
    }
}

wire_flags! {
    /// Flags of a [`StepMsg`](super::StepMsg).
    StepFlags {
        /// The robot held its last safe command (tracking stale or missing).
        HOLD = 1, "hold";
        /// The robot was moving back to tracking, rate-limited.
        RECOVERING = 2, "recovering";
        /// The episode ended with this step.
        DONE = 4, "done";
        /// The task counts as solved.
        SUCCESS = 8, "success";
        /// The episode ended on its step limit.
        TIMED_OUT = 16, "timed_out";
        /// The step missed its deadline by more than a period.
        OVERRUN = 32, "overrun";
        /// The physics diverged on this step, which ends the episode (with
        /// [`StepFlags::DONE`]) as a failure; its observation is the step's start.
        DIVERGED = 64, "diverged";
        /// The operator paused the session (the robot holds, [`StepFlags::HOLD`]).
        PAUSED = 128, "paused";
    }
}

impl FrameFlags {
    /// The command flag that forwards this clock signal ([`CommandFlags::END`]
    /// for an end, [`CommandFlags::TICK`] for a tick), or `None` for a frame.
    pub const fn forwarded(self) -> Option<CommandFlags> {
        if self.contains(FrameFlags::END) {
            Some(CommandFlags::END)
        } else if self.contains(FrameFlags::TICK) {
            Some(CommandFlags::TICK)
        } else {
            None
        }
    }
}

impl CommandFlags {
    /// Whether the command carries targets: it is neither a tick nor an end.
    pub const fn has_targets(self) -> bool {
        !self.intersects(CommandFlags::TICK.union(CommandFlags::END))
    }

    /// Whether the command's hand was tracked live (neither stale nor lost).
    pub const fn hand_live(self) -> bool {
        !self.intersects(CommandFlags::HAND_STALE.union(CommandFlags::HAND_LOST))
    }
}

impl StepFlags {
    /// Whether the safety gate overrode tracking (holding or recovering).
    pub const fn safety_engaged(self) -> bool {
        self.intersects(StepFlags::HOLD.union(StepFlags::RECOVERING))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_values_are_fixed() {
        let steps: Vec<(u32, &str)> = StepFlags::NAMES
            .iter()
            .map(|(f, n)| (f.bits(), *n))
            .collect();
        assert_eq!(
            steps,
            [
                (1, "hold"),
                (2, "recovering"),
                (4, "done"),
                (8, "success"),
                (16, "timed_out"),
                (32, "overrun"),
                (64, "diverged"),
                (128, "paused"),
            ]
        );
        let commands: Vec<(u32, &str)> = CommandFlags::NAMES
            .iter()
            .map(|(f, n)| (f.bits(), *n))
            .collect();
        assert_eq!(
            commands,
            [
                (1, "calibrated"),
                (2, "hand_stale"),
                (4, "hand_lost"),
                (8, "tick"),
                (16, "end"),
            ]
        );
        assert_eq!(FrameFlags::TICK.bits(), 1);
        assert_eq!(FrameFlags::END.bits(), 2);
        for k in StepKind::ALL {
            assert_eq!(StepKind::from_wire(k.wire()), Some(k));
        }
        assert_eq!(StepKind::Step.wire(), 1);
        assert_eq!(StepKind::from_wire(3), None);
    }

    #[test]
    fn names_list_known_flags_then_unknown_bits() {
        let f = StepFlags::DONE | StepFlags::from_bits(1 << 9) | StepFlags::HOLD;
        assert_eq!(f.names(), ["hold", "done", "bit_9"]);
        assert!(f.contains(StepFlags::HOLD | StepFlags::DONE));
        assert!(!f.contains(StepFlags::HOLD | StepFlags::SUCCESS));
        assert!(f.safety_engaged());
        assert_eq!(FrameFlags::END.forwarded(), Some(CommandFlags::END));
        assert_eq!(
            (FrameFlags::END | FrameFlags::TICK).forwarded(),
            Some(CommandFlags::END)
        );
        assert_eq!(FrameFlags::EMPTY.forwarded(), None);
        assert!(!CommandFlags::TICK.has_targets());
        assert!(!(CommandFlags::CALIBRATED | CommandFlags::HAND_LOST).hand_live());
    }
}
