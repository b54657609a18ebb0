//! The retargeting map file (`assets/retarget/adapt_hand.toml`): which human
//! angle drives each actuated finger joint with what multiplier and offset,
//! the wrist settings and the filter settings.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use super::hand::{human_angle_index, HUMAN_ANGLES};
use super::RetargetError;
use dexbridge_robot::joints::HAND_JOINTS;

/// The map shipped with the binary.
pub const EMBEDDED_MAP: &str = include_str!("../../../assets/retarget/adapt_hand.toml");

/// Number of actuated finger joints (the hand joints without the two wrist joints).
pub const FINGER_DOF: usize = 13;

/// Index of the first finger joint in the 15 hand joints.
pub const FIRST_FINGER: usize = 2;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct JointEntry {
    human: String,
    multiplier: f32,
    offset: f32,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    joints: BTreeMap<String, JointEntry>,
    #[serde(default)]
    wrist: WristConfig,
    #[serde(default)]
    filter: FilterConfig,
}

/// Wrist settings.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WristConfig {
    /// Operator wrist translation to robot tool translation.
    pub position_scale: f32,
    /// Drive the hand's wrist joints from the forearm joints when present.
    pub use_forearm: bool,
}

impl Default for WristConfig {
    fn default() -> Self {
        WristConfig {
            position_scale: 1.0,
            use_forearm: true,
        }
    }
}

/// Filter and rate-limit settings.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilterConfig {
    /// First-order low-pass cut-off (Hz); 0 disables it.
    pub lowpass_hz: f32,
    /// Largest rate of an arm joint target (rad/s).
    pub arm_max_rate: f32,
    /// Largest rate of a hand joint target (rad/s).
    pub hand_max_rate: f32,
}

impl Default for FilterConfig {
    fn default() -> Self {
        FilterConfig {
            lowpass_hz: 0.0,
            arm_max_rate: 2.5,
            hand_max_rate: 8.0,
        }
    }
}

impl FilterConfig {
    /// The rate limit of action joint `i` of a robot whose first `arm_dof`
    /// action joints are its arm's (rad/s).
    pub fn max_rate(&self, i: usize, arm_dof: usize) -> f32 {
        if i < arm_dof {
            self.arm_max_rate
        } else {
            self.hand_max_rate
        }
    }
}

/// One finger joint's linear map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinearJoint {
    /// Index of the human angle in [`HUMAN_ANGLES`].
    pub human: usize,
    /// Multiplier.
    pub multiplier: f32,
    /// Offset (rad).
    pub offset: f32,
}

/// The parsed map file.
#[derive(Debug, Clone, PartialEq)]
pub struct RetargetConfig {
    /// Linear map of the 13 finger joints, in hand-joint order from
    /// [`FIRST_FINGER`] (thumb CMC1 .. little PIP).
    pub fingers: [LinearJoint; FINGER_DOF],
    /// Wrist settings.
    pub wrist: WristConfig,
    /// Filter settings.
    pub filter: FilterConfig,
}

impl RetargetConfig {
    /// The embedded map.
    pub fn embedded() -> Result<Self, RetargetError> {
        Self::parse(EMBEDDED_MAP, "assets/retarget/adapt_hand.toml (embedded)")
    }

    /// Reads a map file.
    pub fn load(path: &Path) -> Result<Self, RetargetError> {
        let text = std::fs::read_to_string(path).map_err(|e| RetargetError::Config {
            source_name: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses map text; `source_name` names it in errors.
    pub fn parse(text: &str, source_name: &str) -> Result<Self, RetargetError> {
        let err = |message: String| RetargetError::Config {
            source_name: source_name.to_string(),
            message,
        };
        let file: File = toml::from_str(text).map_err(|e| err(e.message().to_string()))?;
        for name in file.joints.keys() {
            let i = HAND_JOINTS.iter().position(|j| j == name);
            if !matches!(i, Some(i) if i >= FIRST_FINGER) {
                return Err(err(format!(
                    "`{name}` is not an actuated finger joint (one of {})",
                    HAND_JOINTS[FIRST_FINGER..].join(", ")
                )));
            }
        }
        let mut fingers = [LinearJoint {
            human: 0,
            multiplier: 0.0,
            offset: 0.0,
        }; FINGER_DOF];
        for (k, slot) in fingers.iter_mut().enumerate() {
            let name = HAND_JOINTS[FIRST_FINGER + k];
            let e = file
                .joints
                .get(name)
                .ok_or_else(|| err(format!("no entry for finger joint `{name}`")))?;
            let human = human_angle_index(&e.human).ok_or_else(|| {
                err(format!(
                    "`{name}`: unknown human angle `{}` (one of {})",
                    e.human,
                    HUMAN_ANGLES.join(", ")
                ))
            })?;
            if !e.multiplier.is_finite() || !e.offset.is_finite() {
                return Err(err(format!(
                    "`{name}`: multiplier and offset must be finite"
                )));
            }
            *slot = LinearJoint {
                human,
                multiplier: e.multiplier,
                offset: e.offset,
            };
        }
        let f = file.filter;
        let rates_ok = f.arm_max_rate > 0.0 && f.hand_max_rate > 0.0;
        if !(f.lowpass_hz >= 0.0 && f.lowpass_hz.is_finite() && rates_ok) {
            return Err(err(
                "filter: lowpass_hz must be >= 0 and the rate limits > 0".into(),
            ));
        }
        if !(file.wrist.position_scale > 0.0 && file.wrist.position_scale.is_finite()) {
            return Err(err("wrist: position_scale must be > 0".into()));
        }
        Ok(RetargetConfig {
            fingers,
            wrist: file.wrist,
            filter: f,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_map_covers_every_finger_joint() {
        let c = RetargetConfig::embedded().expect("embedded map");
        assert_eq!(HUMAN_ANGLES[c.fingers[0].human], "thumb_cmc_flex");
        assert_eq!(HUMAN_ANGLES[c.fingers[12].human], "little_pip");
    }

    #[test]
    fn bad_maps_name_the_problem() {
        let missing = EMBEDDED_MAP.replace("[joints.ring_pip_joint]", "[joints.ring_pip_x]");
        let e = RetargetConfig::parse(&missing, "m.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("ring_pip_x") && e.contains("m.toml"), "{e}");
        let unknown = EMBEDDED_MAP.replacen("\"thumb_ip\"", "\"thumb_tip\"", 1);
        let e = RetargetConfig::parse(&unknown, "m.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown human angle `thumb_tip`"), "{e}");
        let wrist = EMBEDDED_MAP.replace("[joints.index_pip_joint]", "[joints.wrist_pitch_joint]");
        let e = RetargetConfig::parse(&wrist, "m.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("not an actuated finger joint"), "{e}");
        let rate = EMBEDDED_MAP.replace("arm_max_rate = 2.5", "arm_max_rate = -1.0");
        assert!(RetargetConfig::parse(&rate, "m.toml").is_err());
        assert!(RetargetConfig::parse("joints = 3", "m.toml").is_err());
    }
}
