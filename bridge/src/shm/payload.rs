//! The fixed-size `#[repr(C)]` messages of the teleop pipeline. Each carries
//! a sequence number and monotonic-clock stamps ([`crate::clock::now_ns`]) of
//! the moments that matter for latency, so any stage can measure them.

use iceoryx2::prelude::ZeroCopySend;
use nalgebra::Matrix4;

use super::check::{finite, finite_time, pose, session_time, Fault, MAX_TARGET_RAD};
pub use super::flags::{CommandFlags, FrameFlags, StepFlags, StepKind};
use crate::tracking::frame::FOREARM_JOINT_COUNT;
use crate::tracking::{Hand, HandStatus, HAND_JOINT_COUNT};
use dexbridge_robot::joints::{HAND_DOF, PANDA_ARM_DOF};

/// Capacity of a joint-target vector ([`Targets`]): the widest robot's
/// action, the Franka + Adapt Hand's 22 values.
pub const ACTION_CAPACITY: usize = PANDA_ARM_DOF + HAND_DOF;

/// Joint targets of any robot in the messages (rad; a gripper's jaw in m):
/// the robot's action values first, in its table's order, and zeros after
/// them. The session's robot ([`dexbridge_robot::joints::RobotTable`]) says
/// how many are used.
pub type Targets = [f32; ACTION_CAPACITY];

/// The [`Targets`] of a robot's action values `v` (extra values are dropped,
/// the rest is zero).
pub fn targets_from(v: &[f32]) -> Targets {
    let mut out = [0.0; ACTION_CAPACITY];
    for (o, x) in out.iter_mut().zip(v) {
        *o = *x;
    }
    out
}

/// Capacity of an observation vector in a [`StepMsg`] (the widest task's,
/// Franka reach's 80 values, fit).
pub const OBS_CAPACITY: usize = 80;
/// Capacity of a simulator state vector in a [`StepMsg`].
pub const STATE_CAPACITY: usize = 96;

/// One tracked hand, as received (native Y-up world, wrist-local joints).
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
pub struct HandMsg {
    /// 1 when the hand was in the frame.
    pub present: u8,
    /// 1 when the forearm joints were in the frame.
    pub has_forearm: u8,
    /// 0 absent, 1 live, 2 stale (frozen longer than the validator allows).
    pub status: u8,
    /// Padding.
    pub _pad: [u8; 5],
    /// How long the pose has been frozen, when stale (s).
    pub frozen_s: f64,
    /// Wrist pose, column-major.
    pub wrist: [f32; 16],
    /// The 24 finger joints (wrist-local), column-major.
    pub joints: [[f32; 16]; HAND_JOINT_COUNT - 1],
    /// The forearm joints (wrist-local), when `has_forearm`.
    pub forearm: [[f32; 16]; FOREARM_JOINT_COUNT],
}

fn cols(m: &Matrix4<f32>) -> [f32; 16] {
    std::array::from_fn(|i| m.as_slice()[i])
}

fn mat(a: &[f32; 16]) -> Matrix4<f32> {
    Matrix4::from_column_slice(a)
}

/// Values per hand in [`HandMsg::to_row`]: present, has_forearm, status,
/// frozen_s, wrist 16, joints 24 x 16, forearm 2 x 16.
pub const HAND_ROW_LEN: usize = 4 + 16 + 16 * (HAND_JOINT_COUNT - 1) + 16 * FOREARM_JOINT_COUNT;

impl HandMsg {
    /// No hand.
    pub const ABSENT: HandMsg = HandMsg {
        present: 0,
        has_forearm: 0,
        status: 0,
        _pad: [0; 5],
        frozen_s: 0.0,
        wrist: [0.0; 16],
        joints: [[0.0; 16]; HAND_JOINT_COUNT - 1],
        forearm: [[0.0; 16]; FOREARM_JOINT_COUNT],
    };

    /// The message of `hand` with its validator status.
    pub fn new(hand: Option<&Hand>, status: HandStatus) -> Self {
        let Some(h) = hand else {
            return Self::ABSENT;
        };
        let (status, frozen_s) = match status {
            HandStatus::Absent => (0, 0.0),
            HandStatus::Live => (1, 0.0),
            HandStatus::Stale { frozen_s } => (2, frozen_s),
        };
        HandMsg {
            present: 1,
            has_forearm: h.forearm.is_some() as u8,
            status,
            _pad: [0; 5],
            frozen_s,
            wrist: cols(&h.wrist),
            joints: std::array::from_fn(|i| cols(&h.joints[i + 1])),
            forearm: h
                .forearm
                .map(|f| f.map(|m| cols(&m)))
                .unwrap_or([[0.0; 16]; FOREARM_JOINT_COUNT]),
        }
    }

    /// The hand, if present.
    pub fn hand(&self) -> Option<Hand> {
        if self.present == 0 {
            return None;
        }
        let mut h = Hand::new(
            mat(&self.wrist),
            std::array::from_fn(|i| mat(&self.joints[i])),
        );
        if self.has_forearm != 0 {
            h.forearm = Some(self.forearm.map(|m| mat(&m)));
        }
        Some(h)
    }

    /// Whether the validator flagged the hand as frozen.
    pub fn is_stale(&self) -> bool {
        self.status == 2
    }

    /// The hand as one flat row of [`HAND_ROW_LEN`] values (dataset `tracking`).
    pub fn to_row(&self) -> Vec<f32> {
        let mut r = Vec::with_capacity(HAND_ROW_LEN);
        r.extend([
            self.present as f32,
            self.has_forearm as f32,
            self.status as f32,
            self.frozen_s as f32,
        ]);
        r.extend(self.wrist);
        self.joints.iter().for_each(|j| r.extend(j));
        self.forearm.iter().for_each(|j| r.extend(j));
        r
    }
}

/// A validated tracking frame: the operator's retargeted hand.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
pub struct FrameMsg {
    /// Sequence number given by the source stage (1, 2, ...).
    pub seq: u64,
    /// Sequence number the frame had at its source.
    pub source_seq: u64,
    /// Capture time on the source's clock (s).
    pub capture_time_s: f64,
    /// Session time of the frame (s): simulated time in paced replay, wall
    /// time since the session started otherwise. Staleness is measured on it.
    pub session_time_s: f64,
    /// When the frame's bytes arrived (monotonic ns).
    pub received_ns: u64,
    /// When the source stage published it (monotonic ns).
    pub published_ns: u64,
    /// [`FrameFlags`] bits (read them with [`FrameMsg::flags`]).
    pub flags: u32,
    /// Padding.
    pub _pad: u32,
    /// Head pose, column-major.
    pub head: [f32; 16],
    /// The operator hand being retargeted.
    pub hand: HandMsg,
}

/// Joint targets retargeted from one frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
pub struct CommandMsg {
    /// Sequence number of the retarget stage.
    pub seq: u64,
    /// The episode the retargeter was calibrated for.
    pub episode: u64,
    /// When the retarget stage published it (monotonic ns).
    pub published_ns: u64,
    /// [`CommandFlags`] bits (read them with [`CommandMsg::flags`]).
    pub flags: u32,
    /// Padding.
    pub _pad: u32,
    /// The joint targets.
    pub targets: Targets,
    /// Padding.
    pub _pad2: [f32; 2],
    /// The frame the targets came from.
    pub frame: FrameMsg,
}

/// One simulator step (or an episode reset), with everything the recorder needs.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
pub struct StepMsg {
    /// Sequence number of the sim stage.
    pub seq: u64,
    /// Episode index in the session (0, 1, ...).
    pub episode: u64,
    /// Seed of the episode.
    pub episode_seed: u64,
    /// Step index in the episode (0 for a reset).
    pub step: u64,
    /// The [`StepKind`] on the wire (read it with [`StepMsg::kind`]).
    pub kind: u32,
    /// [`StepFlags`] bits (read them with [`StepMsg::flags`]).
    pub flags: u32,
    /// The step's deadline on the 100 Hz grid (monotonic ns).
    pub deadline_ns: u64,
    /// When the command was applied in the simulator (monotonic ns).
    pub applied_ns: u64,
    /// When this message was published (monotonic ns).
    pub published_ns: u64,
    /// Simulated time at the end of the step (s), counted over the session.
    pub sim_time_s: f64,
    /// Session time of the message (s): `sim_time_s` in paced replay, the
    /// monotonic clock otherwise (see [`FrameMsg::session_time_s`]).
    pub session_time_s: f64,
    /// Reward of the step.
    pub reward: f32,
    /// Cube height above its rest height (m).
    pub cube_height: f32,
    /// Used lengths of `obs`/`next_obs` and `state`.
    pub obs_len: u32,
    /// Used length of `state`.
    pub state_len: u32,
    /// Observation the step started from (the reset observation for a reset).
    pub obs: [f32; OBS_CAPACITY],
    /// Observation after the step.
    pub next_obs: [f32; OBS_CAPACITY],
    /// Simulator state the step started from.
    pub state: [f32; STATE_CAPACITY],
    /// The joint targets applied (after safety and clamping).
    pub action: Targets,
    /// Padding.
    pub _pad: [f32; 2],
    /// The command the step used (its `seq` is 0 when none had arrived).
    pub command: CommandMsg,
}

/// A message of the pipeline's topics: numbered by the stage that publishes
/// it and stamped with the moment it was published.
pub trait PipelineMsg: std::fmt::Debug + ZeroCopySend + Copy + 'static {
    /// When it was published (monotonic ns; 0 before).
    fn published_ns(&self) -> u64;
    /// Sets its sequence number and publication time (monotonic ns).
    fn stamp(&mut self, seq: u64, published_ns: u64);
    /// Whether every field is finite, in range and known ([`super::check`]).
    fn check(&self) -> Result<(), Fault>;
}

macro_rules! pipeline_msg {
    ($($t:ty),*) => {$(
        impl PipelineMsg for $t {
            fn published_ns(&self) -> u64 {
                self.published_ns
            }
            fn stamp(&mut self, seq: u64, published_ns: u64) {
                self.seq = seq;
                self.published_ns = published_ns;
            }
            fn check(&self) -> Result<(), Fault> {
                <$t>::check(self)
            }
        }
    )*};
}

pipeline_msg!(FrameMsg, CommandMsg, StepMsg);

impl FrameMsg {
    /// An all-zero frame (no hand).
    pub const EMPTY: FrameMsg = FrameMsg {
        seq: 0,
        source_seq: 0,
        capture_time_s: 0.0,
        session_time_s: 0.0,
        received_ns: 0,
        published_ns: 0,
        flags: 0,
        _pad: 0,
        head: [0.0; 16],
        hand: HandMsg::ABSENT,
    };

    /// The frame's flags.
    pub fn flags(&self) -> FrameFlags {
        FrameFlags::from_bits(self.flags)
    }
}

impl CommandMsg {
    /// No command.
    pub const EMPTY: CommandMsg = CommandMsg {
        seq: 0,
        episode: 0,
        published_ns: 0,
        flags: 0,
        _pad: 0,
        targets: [0.0; ACTION_CAPACITY],
        _pad2: [0.0; 2],
        frame: FrameMsg::EMPTY,
    };

    /// The command's flags.
    pub fn flags(&self) -> CommandFlags {
        CommandFlags::from_bits(self.flags)
    }
}

impl StepMsg {
    /// An all-zero message.
    pub const EMPTY: StepMsg = StepMsg {
        seq: 0,
        episode: 0,
        episode_seed: 0,
        step: 0,
        kind: StepKind::Step.wire(),
        flags: 0,
        deadline_ns: 0,
        applied_ns: 0,
        published_ns: 0,
        sim_time_s: 0.0,
        session_time_s: 0.0,
        reward: 0.0,
        cube_height: 0.0,
        obs_len: 0,
        state_len: 0,
        obs: [0.0; OBS_CAPACITY],
        next_obs: [0.0; OBS_CAPACITY],
        state: [0.0; STATE_CAPACITY],
        action: [0.0; ACTION_CAPACITY],
        _pad: [0.0; 2],
        command: CommandMsg::EMPTY,
    };

    /// The message's kind, if its wire value is one.
    pub fn kind(&self) -> Option<StepKind> {
        StepKind::from_wire(self.kind)
    }

    /// The step's flags.
    pub fn flags(&self) -> StepFlags {
        StepFlags::from_bits(self.flags)
    }

    /// Copies the observations and the simulator state into the message,
    /// each cut to its capacity, and sets their used lengths (`next_obs`
    /// shares `obs`'s length).
    pub fn set_vectors(&mut self, obs: &[f32], next_obs: &[f32], state: &[f32]) {
        let n = obs.len().min(OBS_CAPACITY);
        self.obs[..n].copy_from_slice(&obs[..n]);
        self.next_obs[..n].copy_from_slice(&next_obs[..n.min(next_obs.len())]);
        self.obs_len = n as u32;
        let m = state.len().min(STATE_CAPACITY);
        self.state[..m].copy_from_slice(&state[..m]);
        self.state_len = m as u32;
    }

    /// The used part of `obs`.
    pub fn obs(&self) -> &[f32] {
        &self.obs[..(self.obs_len as usize).min(OBS_CAPACITY)]
    }

    /// The used part of `next_obs`.
    pub fn next_obs(&self) -> &[f32] {
        &self.next_obs[..(self.obs_len as usize).min(OBS_CAPACITY)]
    }

    /// The used part of `state`.
    pub fn state(&self) -> &[f32] {
        &self.state[..(self.state_len as usize).min(STATE_CAPACITY)]
    }
}

impl HandMsg {
    /// Checks the hand's markers and poses ([`super::check`]).
    pub fn check(&self) -> Result<(), Fault> {
        if self.present > 1 || self.has_forearm > 1 || self.status > 2 {
            return Err(Fault::Unknown("hand status"));
        }
        if self.present == 0 {
            return Ok(());
        }
        if !self.frozen_s.is_finite() {
            return Err(Fault::NonFinite("frozen time"));
        }
        if self.frozen_s < 0.0 {
            return Err(Fault::OutOfRange("frozen time"));
        }
        pose("wrist", &self.wrist)?;
        self.joints
            .iter()
            .try_for_each(|j| pose("finger joint", j))?;
        if self.has_forearm == 1 {
            self.forearm
                .iter()
                .try_for_each(|j| pose("forearm joint", j))?;
        }
        Ok(())
    }
}

impl FrameMsg {
    /// Checks the frame's flags, times, head pose and hand.
    pub fn check(&self) -> Result<(), Fault> {
        if !self.flags().is_known() {
            return Err(Fault::Unknown("frame flags"));
        }
        finite_time("capture time", self.capture_time_s)?;
        session_time("frame session time", self.session_time_s)?;
        finite("head pose", &self.head)?;
        self.hand.check()
    }
}

impl CommandMsg {
    /// Checks the command's flags and targets, and the frame it came from.
    pub fn check(&self) -> Result<(), Fault> {
        if !self.flags().is_known() {
            return Err(Fault::Unknown("command flags"));
        }
        finite("joint targets", &self.targets)?;
        if self.targets.iter().any(|t| t.abs() > MAX_TARGET_RAD) {
            return Err(Fault::OutOfRange("joint targets"));
        }
        self.frame.check()
    }
}

impl StepMsg {
    /// Checks the step's kind, flags, lengths, times and vectors (the
    /// command it carries included).
    pub fn check(&self) -> Result<(), Fault> {
        if self.kind().is_none() {
            return Err(Fault::Unknown("step kind"));
        }
        if !self.flags().is_known() {
            return Err(Fault::Unknown("step flags"));
        }
        if self.obs_len as usize > OBS_CAPACITY || self.state_len as usize > STATE_CAPACITY {
            return Err(Fault::OutOfRange("vector length"));
        }
        session_time("simulated time", self.sim_time_s)?;
        session_time("step session time", self.session_time_s)?;
        finite("reward", &[self.reward, self.cube_height])?;
        finite("observation", self.obs())?;
        finite("observation", self.next_obs())?;
        finite("simulator state", self.state())?;
        finite("action", &self.action)?;
        self.command.check()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn live_hand() -> HandMsg {
        let eye: [f32; 16] = std::array::from_fn(|i| if i % 5 == 0 { 1.0 } else { 0.0 });
        HandMsg {
            present: 1,
            status: 1,
            wrist: eye,
            joints: [eye; 24],
            ..HandMsg::ABSENT
        }
    }

    fn frame() -> FrameMsg {
        FrameMsg {
            capture_time_s: 1.7e9,
            session_time_s: 3.0,
            hand: live_hand(),
            ..FrameMsg::EMPTY
        }
    }

    #[test]
    fn clean_messages_pass() {
        assert_eq!(frame().check(), Ok(()));
        assert_eq!(FrameMsg::EMPTY.check(), Ok(()));
        let c = CommandMsg {
            flags: (CommandFlags::CALIBRATED | CommandFlags::HAND_STALE).bits(),
            frame: frame(),
            ..CommandMsg::EMPTY
        };
        assert_eq!(c.check(), Ok(()));
        let mut s = StepMsg {
            flags: (StepFlags::DONE | StepFlags::DIVERGED).bits(),
            command: c,
            ..StepMsg::EMPTY
        };
        s.set_vectors(&[0.1; 40], &[0.2; 40], &[0.3; 90]);
        assert_eq!(s.check(), Ok(()));
    }

    #[test]
    fn each_corruption_is_named() {
        let mut f = frame();
        f.capture_time_s = f64::NAN;
        assert_eq!(f.check(), Err(Fault::NonFinite("capture time")));
        let mut f = frame();
        f.session_time_s = -1.0;
        assert_eq!(f.check(), Err(Fault::OutOfRange("frame session time")));
        let mut f = frame();
        f.flags = FrameFlags::TICK.bits() | 1 << 9;
        assert_eq!(f.check(), Err(Fault::Unknown("frame flags")));
        let mut f = frame();
        f.hand.joints[3][13] = f32::INFINITY;
        assert_eq!(f.check(), Err(Fault::NonFinite("finger joint")));
        let mut f = frame();
        f.hand.wrist[12] = 1e6;
        assert_eq!(f.check(), Err(Fault::OutOfRange("wrist")));
        let mut f = frame();
        f.hand.wrist[0] = 3.0;
        assert_eq!(f.check(), Err(Fault::OutOfRange("wrist")));
        let mut f = frame();
        f.hand.status = 7;
        assert_eq!(f.check(), Err(Fault::Unknown("hand status")));
        let mut f = frame();
        f.hand.frozen_s = f64::NAN;
        assert_eq!(f.check(), Err(Fault::NonFinite("frozen time")));

        let mut c = CommandMsg {
            frame: frame(),
            ..CommandMsg::EMPTY
        };
        c.targets[4] = f32::NAN;
        assert_eq!(c.check(), Err(Fault::NonFinite("joint targets")));
        c.targets[4] = 100.0;
        assert_eq!(c.check(), Err(Fault::OutOfRange("joint targets")));
        c.targets[4] = 0.0;
        c.frame.capture_time_s = f64::INFINITY;
        assert_eq!(c.check(), Err(Fault::NonFinite("capture time")));

        let mut s = StepMsg {
            kind: 9,
            ..StepMsg::EMPTY
        };
        assert_eq!(s.check(), Err(Fault::Unknown("step kind")));
        s.kind = StepMsg::EMPTY.kind;
        s.obs_len = OBS_CAPACITY as u32 + 1;
        assert_eq!(s.check(), Err(Fault::OutOfRange("vector length")));
        s.obs_len = 2;
        s.next_obs[1] = f32::NAN;
        assert_eq!(s.check(), Err(Fault::NonFinite("observation")));
        s.next_obs[1] = 0.0;
        s.sim_time_s = f64::NAN;
        assert_eq!(s.check(), Err(Fault::NonFinite("simulated time")));
    }

    #[test]
    fn hand_message_round_trips() {
        let mut h = Hand::new(
            Matrix4::new_translation(&nalgebra::Vector3::new(0.1, 1.2, -0.3)),
            std::array::from_fn(|i| {
                Matrix4::new_translation(&nalgebra::Vector3::new(i as f32, 0.0, 1.0))
            }),
        );
        h.forearm = Some([Matrix4::identity() * 2.0, Matrix4::identity()]);
        let m = HandMsg::new(Some(&h), HandStatus::Stale { frozen_s: 0.25 });
        assert_eq!(m.hand(), Some(h));
        assert!(m.is_stale());
        assert_eq!(m.to_row().len(), HAND_ROW_LEN);
        assert_eq!(HandMsg::new(None, HandStatus::Absent).hand(), None);
    }
}
