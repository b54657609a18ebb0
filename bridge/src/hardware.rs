//! `--hardware ros2[:NAMESPACE]`: the joint targets the simulator applied,
//! to the real arm and hand, as ROS 2 messages over zenoh. Each step's
//! targets (after the safety gate, the joint limits and the rate limits:
//! the thesis drives the real hand from the simulated one) become two
//! `sensor_msgs/msg/JointState` messages, CDR-encoded, on the keys
//! `NAMESPACE/ur5/joint_commands` (the 6 arm joints) and
//! `NAMESPACE/adapt_hand/joint_commands` (the 15 hand joints), which
//! `zenoh-bridge-ros2dds` maps to the ROS 2 topics of the same names; a
//! `std_msgs/msg/Header` heartbeat goes out on `NAMESPACE/dexbridge/heartbeat`
//! at [`HEARTBEAT_HZ`], so the hardware side can stop when dexbridge does.
//!
//! Hand targets are further limited to a hardware speed
//! ([`HardwareConfig::hand_speed`]). Publications never block the control
//! loop: a congested link drops them.

use std::time::{Duration, Instant};

use dexbridge_robot::joints::{ACTION_DIM, ARM_DOF, ARM_JOINTS, HAND_JOINTS};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use crate::clock::unix_ns;
use crate::source::SourceError;

/// Heartbeats a second.
pub const HEARTBEAT_HZ: f64 = 10.0;

/// The default limit on the hand targets' speed sent to the hardware (rad/s).
pub const DEFAULT_HAND_SPEED: f32 = 2.0;

/// Where the output's session connects by default: a zenoh-bridge-ros2dds
/// on this machine (its default port).
pub const DEFAULT_CONNECT: &str = "tcp/127.0.0.1:7447";

/// What `--hardware` asks for.
#[derive(Debug, Clone, PartialEq)]
pub struct HardwareConfig {
    /// The ROS 2 namespace (no leading or trailing `/`; empty for none).
    pub namespace: String,
    /// The fastest a hand target may move on the hardware (rad/s).
    pub hand_speed: f32,
    /// The zenoh endpoint the output connects to (default [`DEFAULT_CONNECT`]).
    pub connect: String,
    /// A zenoh config file (JSON5) for the output's session instead.
    pub zenoh_config: Option<std::path::PathBuf>,
}

impl HardwareConfig {
    /// Parses `ros2` or `ros2:NAMESPACE`.
    pub fn parse(s: &str) -> Result<Self, String> {
        let (kind, ns) = match s.split_once(':') {
            Some((k, n)) => (k, n.trim_matches('/')),
            None => (s, ""),
        };
        if kind != "ros2" {
            return Err(format!(
                "--hardware `{s}`: the only output is ros2[:NAMESPACE]"
            ));
        }
        if ns.contains(|c: char| !(c.is_ascii_alphanumeric() || c == '_' || c == '/')) {
            return Err(format!(
                "--hardware `{s}`: a ROS 2 namespace has letters, digits, `_` and `/` only"
            ));
        }
        Ok(HardwareConfig {
            namespace: ns.to_string(),
            hand_speed: DEFAULT_HAND_SPEED,
            connect: DEFAULT_CONNECT.into(),
            zenoh_config: None,
        })
    }

    /// The output session's zenoh config: the file when given, else a peer
    /// that connects to [`HardwareConfig::connect`], listens nowhere and
    /// does not scout.
    pub fn session_config(&self) -> Result<zenoh::Config, SourceError> {
        if let Some(p) = &self.zenoh_config {
            return zenoh::Config::from_file(p)
                .map_err(|e| SourceError::Zenoh(format!("config {}: {e}", p.display())));
        }
        let mut c = zenoh::Config::default();
        let endpoints = serde_json::to_string(&[&self.connect]).unwrap_or_default();
        for (k, v) in [
            ("mode", "\"peer\"".to_string()),
            ("connect/endpoints", endpoints),
            ("listen/endpoints", "[]".to_string()),
            ("scouting/multicast/enabled", "false".to_string()),
        ] {
            c.insert_json5(k, &v)
                .map_err(|e| SourceError::Zenoh(format!("hardware output config `{k}`: {e}")))?;
        }
        Ok(c)
    }

    /// The key of `topic` under the namespace.
    pub fn key(&self, topic: &str) -> String {
        match self.namespace.as_str() {
            "" => topic.to_string(),
            ns => format!("{ns}/{topic}"),
        }
    }
}

/// A CDR (XCDR1, little-endian) writer for the few ROS 2 types sent here.
#[derive(Debug, Default)]
pub struct Cdr {
    buf: Vec<u8>,
}

impl Cdr {
    /// A message, its encapsulation header written.
    pub fn new() -> Self {
        Cdr {
            buf: vec![0x00, 0x01, 0x00, 0x00],
        }
    }

    fn align(&mut self, n: usize) {
        // Alignment counts from after the 4-byte encapsulation header.
        while !(self.buf.len() - 4).is_multiple_of(n) {
            self.buf.push(0);
        }
    }

    /// A `uint32`.
    pub fn u32(&mut self, v: u32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    /// An `int32`.
    pub fn i32(&mut self, v: i32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    /// A `string` (length with its NUL, bytes, NUL).
    pub fn string(&mut self, s: &str) -> &mut Self {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
        self
    }

    /// A `sequence<string>`.
    pub fn strings(&mut self, v: &[&str]) -> &mut Self {
        self.u32(v.len() as u32);
        for s in v {
            self.string(s);
        }
        self
    }

    /// A `sequence<double>`.
    pub fn doubles(&mut self, v: &[f64]) -> &mut Self {
        self.u32(v.len() as u32);
        if !v.is_empty() {
            self.align(8);
        }
        for x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
        self
    }

    /// A `std_msgs/msg/Header` stamped `unix_ns`.
    pub fn header(&mut self, unix_ns: u64, frame_id: &str) -> &mut Self {
        self.i32((unix_ns / 1_000_000_000) as i32)
            .u32((unix_ns % 1_000_000_000) as u32)
            .string(frame_id)
    }

    /// The encoded message.
    pub fn finish(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.buf)
    }
}

/// A `sensor_msgs/msg/JointState` of positions only.
pub fn joint_state(unix_ns: u64, names: &[&str], positions: &[f64]) -> Vec<u8> {
    Cdr::new()
        .header(unix_ns, "")
        .strings(names)
        .doubles(positions)
        .doubles(&[])
        .doubles(&[])
        .finish()
}

/// The hardware output of a session.
pub struct HardwareOut {
    config: HardwareConfig,
    arm: zenoh::pubsub::Publisher<'static>,
    hand: zenoh::pubsub::Publisher<'static>,
    heartbeat: zenoh::pubsub::Publisher<'static>,
    last_beat: Option<Instant>,
    /// The hand targets sent last, and when.
    last_hand: Option<([f32; ACTION_DIM - ARM_DOF], Instant)>,
    sent: u64,
    _session: zenoh::Session,
}

impl HardwareOut {
    /// Opens a zenoh session with `zenoh_config` and declares the publishers.
    pub fn open(config: HardwareConfig, zenoh_config: zenoh::Config) -> Result<Self, SourceError> {
        let zerr = |what: &str| {
            let what = what.to_string();
            move |e: zenoh::Error| SourceError::Zenoh(format!("hardware output: {what}: {e}"))
        };
        let session = zenoh::open(zenoh_config)
            .wait()
            .map_err(zerr("opening session"))?;
        let publisher = |topic: &str| {
            session
                .declare_publisher(config.key(topic))
                .congestion_control(CongestionControl::Drop)
                .wait()
                .map_err(zerr(topic))
        };
        let arm = publisher("ur5/joint_commands")?;
        let hand = publisher("adapt_hand/joint_commands")?;
        let heartbeat = publisher("dexbridge/heartbeat")?;
        tracing::info!(
            "hardware: joint targets on `{}` and `{}` (zenoh session {})",
            config.key("ur5/joint_commands"),
            config.key("adapt_hand/joint_commands"),
            session.zid()
        );
        Ok(HardwareOut {
            config,
            arm,
            hand,
            heartbeat,
            last_beat: None,
            last_hand: None,
            sent: 0,
            _session: session,
        })
    }

    /// Step targets sent so far.
    pub fn sent(&self) -> u64 {
        self.sent
    }

    /// Sends `applied`, the UR5 + Adapt Hand's targets the simulator applied
    /// this step (21 values; missing ones are sent as 0), the hand's limited
    /// to the hardware speed; and the heartbeat when due.
    pub fn send(&mut self, applied: &[f32]) {
        let now = Instant::now();
        let at = |i: usize| applied.get(i).copied().unwrap_or(0.0);
        let mut hand: [f32; ACTION_DIM - ARM_DOF] = std::array::from_fn(|i| at(ARM_DOF + i));
        if let Some((prev, at)) = self.last_hand {
            let step = self.config.hand_speed * now.duration_since(at).as_secs_f32();
            for (h, p) in hand.iter_mut().zip(prev) {
                *h = p + (*h - p).clamp(-step, step);
            }
        }
        self.last_hand = Some((hand, now));
        let stamp = unix_ns();
        let arm: Vec<f64> = (0..ARM_DOF).map(|i| f64::from(at(i))).collect();
        let hand64: Vec<f64> = hand.iter().map(|v| f64::from(*v)).collect();
        // A dropped publication is the hardware's to notice (the heartbeat).
        let _ = self.arm.put(joint_state(stamp, &ARM_JOINTS, &arm)).wait();
        let _ = self
            .hand
            .put(joint_state(stamp, &HAND_JOINTS, &hand64))
            .wait();
        self.sent += 1;
        self.beat(now);
    }

    /// Sends the heartbeat when one is due (also while the robot holds).
    pub fn beat(&mut self, now: Instant) {
        let period = Duration::from_secs_f64(1.0 / HEARTBEAT_HZ);
        if self
            .last_beat
            .is_none_or(|t| now.duration_since(t) >= period)
        {
            self.last_beat = Some(now);
            let _ = self
                .heartbeat
                .put(Cdr::new().header(unix_ns(), "dexbridge").finish())
                .wait();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joint_states_are_cdr_with_aligned_doubles() {
        let b = joint_state(1_500_000_000_250, &["a", "bc"], &[1.0, -2.5]);
        assert_eq!(&b[..4], &[0, 1, 0, 0]);
        let body = &b[4..];
        assert_eq!(i32::from_le_bytes(body[0..4].try_into().unwrap()), 1500);
        assert_eq!(u32::from_le_bytes(body[4..8].try_into().unwrap()), 250);
        // frame_id "": length 1, a NUL; then the name sequence.
        assert_eq!(u32::from_le_bytes(body[8..12].try_into().unwrap()), 1);
        assert_eq!(u32::from_le_bytes(body[16..20].try_into().unwrap()), 2);
        // Positions: count at 36, padded to 8, the doubles at 40; then the
        // empty velocity and effort sequences.
        assert_eq!(u32::from_le_bytes(body[36..40].try_into().unwrap()), 2);
        let pos = body.len() - 8 - 16;
        assert_eq!(pos, 40);
        assert_eq!(
            f64::from_le_bytes(body[pos..pos + 8].try_into().unwrap()),
            1.0
        );
        assert_eq!(
            f64::from_le_bytes(body[pos + 8..pos + 16].try_into().unwrap()),
            -2.5
        );
    }

    #[test]
    fn the_output_parses_and_names_its_keys() {
        let c = HardwareConfig::parse("ros2:/lab/robot1/").unwrap();
        assert_eq!(c.key("ur5/joint_commands"), "lab/robot1/ur5/joint_commands");
        assert_eq!(HardwareConfig::parse("ros2").unwrap().key("x"), "x");
        assert!(HardwareConfig::parse("can").is_err());
        assert!(HardwareConfig::parse("ros2:a b").is_err());
    }
}
