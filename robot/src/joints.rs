//! The robot's joint table: which joints a policy or operator commands (the
//! 21-dimensional action) and how the 7 coupled hand joints follow them.
//!
//! This is the one place that names the action layout; the URDF
//! (`assets/ur5_adapt_hand.urdf`) carries the same couplings as `mimic` tags
//! and the joint limits, and tests check the two agree.

/// Number of UR5 arm joints.
pub const ARM_DOF: usize = 6;
/// Number of actuated hand joints (2 wrist + 13 finger).
pub const HAND_DOF: usize = 15;
/// Length of an action: 6 arm joint targets then 15 hand joint targets.
pub const ACTION_DIM: usize = ARM_DOF + HAND_DOF;

/// The UR5 joints, base to flange.
pub const ARM_JOINTS: [&str; ARM_DOF] = [
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
];

/// The actuated Adapt Hand joints, in action order.
pub const HAND_JOINTS: [&str; HAND_DOF] = [
    "wrist_pitch_joint",
    "wrist_yaw_joint",
    "thumb_cmc1_joint",
    "thumb_cmc2_joint",
    "thumb_mcp_joint",
    "thumb_ip_joint",
    "index_spread_joint",
    "index_mcp_joint",
    "index_pip_joint",
    "middle_mcp_joint",
    "middle_pip_joint",
    "ring_mcp_joint",
    "ring_pip_joint",
    "little_mcp_joint",
    "little_pip_joint",
];

/// A joint that is not commanded but follows a leader: `q = ratio * q_leader`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Coupling {
    /// The following joint.
    pub follower: &'static str,
    /// The action joint it follows.
    pub leader: &'static str,
    /// `q_follower = ratio * q_leader`.
    pub ratio: f64,
}

/// The 7 coupled joints: one spread motor drives all four spreads (index 1,
/// middle 0, ring -1, little -1.5) and each DIP equals its PIP.
pub const COUPLINGS: [Coupling; 7] = [
    Coupling {
        follower: "middle_spread_joint",
        leader: "index_spread_joint",
        ratio: 0.0,
    },
    Coupling {
        follower: "ring_spread_joint",
        leader: "index_spread_joint",
        ratio: -1.0,
    },
    Coupling {
        follower: "little_spread_joint",
        leader: "index_spread_joint",
        ratio: -1.5,
    },
    Coupling {
        follower: "index_dip_joint",
        leader: "index_pip_joint",
        ratio: 1.0,
    },
    Coupling {
        follower: "middle_dip_joint",
        leader: "middle_pip_joint",
        ratio: 1.0,
    },
    Coupling {
        follower: "ring_dip_joint",
        leader: "ring_pip_joint",
        ratio: 1.0,
    },
    Coupling {
        follower: "little_dip_joint",
        leader: "little_pip_joint",
        ratio: 1.0,
    },
];

/// Fingertip frames (fixed links at the end of each distal segment).
pub const FINGERTIPS: [&str; 5] = [
    "thumb_tip",
    "index_tip",
    "middle_tip",
    "ring_tip",
    "little_tip",
];

/// The 21 action joint names in order: arm then hand.
pub fn action_joints() -> impl Iterator<Item = &'static str> {
    ARM_JOINTS.iter().chain(HAND_JOINTS.iter()).copied()
}

/// Index of a joint in the action vector, if it is an action joint.
pub fn action_index(name: &str) -> Option<usize> {
    action_joints().position(|j| j == name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_coupling_follows_an_action_joint() {
        for c in COUPLINGS {
            assert!(
                action_index(c.leader).is_some(),
                "{} leads nothing",
                c.leader
            );
            assert!(
                action_index(c.follower).is_none(),
                "{} is commanded",
                c.follower
            );
        }
        assert_eq!(action_joints().count(), ACTION_DIM);
    }
}
